"""Mutation check: does the test suite catch small, plausible bugs in GRIM's core?

Each mutation replaces one exact snippet of library code with a broken version (a term of the
coarse cost dropped, a tie-break removed, a write made non-atomic ...) and runs the tests that
should notice. A mutation the tests do not notice is a hole in the suite.

The working tree is never touched: the repository (the files git knows, plus untracked ones it
does not ignore) is copied once to a temporary folder; each mutation edits that copy, runs
pytest there with ``PYTHONPATH`` pointing at the copy, and restores the file. The snippet is
looked up in every ``.py`` file under ``grim/`` (so the list survives modules moving into
packages); a snippet found in no file, or more than once, is an error.

Usage::

    python tools/mutate.py                 # every mutation; exit 1 if any survived
    python tools/mutate.py --list          # names only
    python tools/mutate.py --only rerank   # mutations whose name contains "rerank"

A baseline run of all the named tests on the unmutated copy comes first: a "caught" only
means something if those tests pass without the mutation.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """``snippet`` (exact text, found in exactly one file under grim/) becomes ``replacement``;
    ``tests`` are pytest node ids (or files) that must catch it."""

    name: str
    snippet: str
    replacement: str
    tests: tuple[str, ...]


_COST = (
    "tests/test_align.py::test_the_coarse_cost_of_every_rotation_matches_a_brute_force_computation"
)
_SYMMETRIC = (
    "tests/test_align.py::"
    "test_features_pick_the_pose_among_geometrically_identical_ones_geometry_alone_cannot"
)

# ---- ALIGN MUTATIONS ---------------------------------------------------------------------------
# Snippets of grim/align/coarse.py (the joint cost and the batched K-NN scoring). A refactor
# that renames them makes the tool fail loudly on the snippet it cannot find: update them then.
ALIGN_MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "align: feature weight x0 in the joint cost (coarse and translation search)",
        "w_feat = config.w_feat if config.use_features else 0.0",
        "w_feat = 0.0 * config.w_feat",
        (_SYMMETRIC,),  # behavioural: the pose only features can find
    ),
    Mutation(
        "align: coarse cost without its feature term",
        "return config.w_geo * geo + w_feat * feat",
        "return config.w_geo * geo + 0.0 * w_feat * feat",
        (f"{_COST}[cosine-scene_to_memory]",),
    ),
    Mutation(
        "align: geometry cost from 1 of the K=3 neighbours",
        "geo = (dist * dist).mean(axis=(1, 2))",
        "geo = (dist[:, :, :1] * dist[:, :, :1]).mean(axis=(1, 2))",
        (f"{_COST}[cosine-scene_to_memory]",),
    ),
    Mutation(
        "align: features from the nearest neighbour only",
        "neighbours = self.target_features[idx.reshape(n_poses, n_query, self.k)]",
        "neighbours = self.target_features[idx.reshape(n_poses, n_query, self.k)[:, :, :1]]",
        (f"{_COST}[cosine-scene_to_memory]",),
    ),
    Mutation(
        "align: sqeuclidean without its normalisation",
        'dis = np.einsum("snkd,snkd->snk", diff, diff) / self.feature_norm',
        'dis = np.einsum("snkd,snkd->snk", diff, diff)',
        (f"{_COST}[sqeuclidean-scene_to_memory]",),
    ),
)
# ---- end of ALIGN MUTATIONS --------------------------------------------------------------------

OTHER_MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "rerank: s_task tie-break removed",
        "order = np.lexsort((*content, -s_task, -s_final))",
        "order = np.lexsort((*content, -s_final))",
        ("tests/test_transfer.py::test_equal_final_scores_are_ordered_by_the_task_score_first",),
    ),
    Mutation(
        "rerank: w_task and w_geo swapped",
        "s_final = wt * s_task + (wg * geo if geo is not None else 0.0)",
        "s_final = wg * s_task + (wt * geo if geo is not None else 0.0)",
        ("tests/test_transfer.py::test_s_geo_is_weighted_in_when_present",),
    ),
    Mutation(
        "store: a batch commits without its COMMITTED marker",
        '_write_synced(stage / _COMMITTED, b"")',
        "pass",
        (
            "tests/test_memory_store.py::"
            "test_a_writer_killed_mid_write_leaves_a_store_that_verifies[add_many/mid-commit]",
        ),
    ),
    Mutation(
        "store: a correction writes HEAD in place",
        'atomic_write(d / "HEAD", f"{rev}\\n".encode())',
        '(d / "HEAD").write_bytes(f"{rev}\\n".encode())',
        (
            "tests/test_atomic.py::"
            "test_a_store_correction_whose_head_write_fails_keeps_the_old_revision",
        ),
    ),
    Mutation(
        "bundle: checksum not checked",
        "if len(blob) != rec.size or sha256_hex(blob) != rec.sha256:",
        "if len(blob) != rec.size:",
        (
            "tests/test_bundle.py::"
            "test_a_bad_bundle_is_refused_with_a_clear_message_and_the_store_unchanged"
            "[tampered checksum]",
        ),
    ),
    Mutation(
        "bundle: '..' member paths allowed",
        'if ".." in parts:',
        'if False and ".." in parts:',
        (
            "tests/test_bundle.py::"
            "test_a_bad_bundle_is_refused_with_a_clear_message_and_the_store_unchanged"
            "[zip-slip member]",
        ),
    ),
    Mutation(
        "atomic_write: writes in place",
        "tmp = _tmp_name(path)",
        "tmp = path",
        ("tests/test_atomic.py",),
    ),
    Mutation(
        "atomic_target: writes in place",
        'tmp = _tmp_name(final).with_suffix(f".tmp{final.suffix}")',
        "tmp = final",
        ("tests/test_atomic.py",),
    ),
)

MUTATIONS: tuple[Mutation, ...] = ALIGN_MUTATIONS + OTHER_MUTATIONS


def say(line: str = "") -> None:
    """One line to stdout, at once (the runs are long)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def locate(root: Path, snippet: str) -> Path:
    """The one file under ``root/grim`` holding ``snippet`` exactly once; else SystemExit."""
    hits = [
        (p, p.read_text().count(snippet))
        for p in sorted((root / "grim").rglob("*.py"))
        if snippet in p.read_text()
    ]
    if len(hits) != 1 or hits[0][1] != 1:
        where = ", ".join(f"{p.relative_to(root)} ({n}x)" for p, n in hits) or "no file"
        raise SystemExit(
            f"mutate: snippet {snippet!r} must occur exactly once under grim/, found in {where}"
        )
    return hits[0][0]


def copy_repo(dest: Path) -> None:
    """Copy the files git knows (tracked, and untracked but not ignored) into ``dest``."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout
    for rel in filter(None, out.decode().split("\0")):
        src = ROOT / rel
        if not src.is_file():  # deleted in the working tree but still in the index
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)


def run_pytest(copy: Path, tests: tuple[str, ...]) -> tuple[int, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(copy), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
        cwd=copy,
        env=env,
        capture_output=True,
        text=True,
    )
    return proc.returncode, proc.stdout + proc.stderr


def first_failure(output: str) -> str:
    m = re.search(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", output, re.M)
    return m.group(1) if m else "(a failure pytest did not name)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        help="run mutations whose name contains this (repeatable)",
    )
    args = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.only or any(o in m.name for o in args.only)]
    if args.list:
        for m in chosen:
            say(m.name)
        return 0
    if not chosen:
        raise SystemExit(f"mutate: no mutation matches {args.only}")
    for m in chosen:  # fail before copying anything if a snippet is stale
        locate(ROOT, m.snippet)

    with tempfile.TemporaryDirectory(prefix="grim-mutate-") as tmp:
        copy = Path(tmp)
        copy_repo(copy)
        probe = subprocess.run(
            [sys.executable, "-c", "import grim; print(grim.__file__)"],
            cwd=copy,
            env={**os.environ, "PYTHONPATH": str(copy)},
            capture_output=True,
            text=True,
        )
        if not probe.stdout.strip().startswith(str(copy)):
            raise SystemExit(
                f"mutate: the copy's grim is not the one imported: {probe.stdout}{probe.stderr}"
            )
        all_tests = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
        say(f"baseline: {len(all_tests)} test selections on the unmutated copy ...")
        code, out = run_pytest(copy, all_tests)
        if code != 0:
            say(out[-4000:])
            raise SystemExit("mutate: the named tests fail WITHOUT any mutation; fix them first")

        rows: list[tuple[str, str, str]] = []
        for m in chosen:
            target = locate(copy, m.snippet)
            original = target.read_text()
            target.write_text(original.replace(m.snippet, m.replacement))
            try:
                code, out = run_pytest(copy, m.tests)
            finally:
                target.write_text(original)
            if code == 0:
                verdict = "SURVIVED"
            elif code == 1:
                verdict = f"caught by {first_failure(out)}"
            else:
                verdict = f"ERROR (pytest exit {code}): {first_failure(out)}"
            rows.append((m.name, str(target.relative_to(copy)), verdict))
            say(f"  {m.name}: {verdict}")

    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    say()
    say(f"{'mutation':<{w0}}  {'file':<{w1}}  result")
    say(f"{'-' * w0}  {'-' * w1}  {'-' * 6}")
    for name, file, verdict in rows:
        say(f"{name:<{w0}}  {file:<{w1}}  {verdict}")
    bad = [r for r in rows if not r[2].startswith("caught")]
    say(f"\n{len(rows) - len(bad)}/{len(rows)} caught")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
