"""Does retrieval pick a memory entry of the right CATEGORY on real single views?

Every real mug, pan and spatula view of ``benchmarks/real_views.py`` (the views
``bench_real.py`` uses), each with the tasks of ``bench_real.TASKS`` ("hand the mug over to a
person", "cook with the pan", ...). For each (view, task) pair and each method the best entry
of ``S_joint = 0.5 cos(visual) + 0.5 cos(task)`` over the memory is printed, and whether the
category of its object (:mod:`grim.parts`) is the view's (mug, pan, spatula).

Methods, side by side on the same descriptors (the memory's stored visual rows are used as they
are; only the entries' task embeddings are recomputed from their task and object name):

* ``old``: an entry's task embedded as its plain task text (``encode([task])``), as the
  shipped memory was built before :func:`grim.retrieve.entry_task_embedding`;
* ``new``: :func:`grim.retrieve.entry_task_embedding` (the task and "<task> the <object>");
* ``new+centre`` / ``old+centre``: the same with ``retrieve(..., centre_visual=True)``;
* ``new/renders`` / ``old/renders``: the scene descriptor from rendered views of the cloud
  instead of the real image (views without an image always use renders);
* ``task only``: ``alpha = 0`` with the new embedding (what the text alone decides);
* ``visual only`` / ``visual only/renders``: ``alpha = 1`` (what the descriptor alone decides,
  from the real image or from renders).

Each view's cloud is subsampled to 10,000 points (seeded, as ``bench_real.py`` does) and
featurized with EfficientNet-Lite0. ``--memory NAME=DIR`` adds a further memory (e.g. a partial
one built by ``examples/build_default_memory.py --views 3 --partial --out DIR``) on which
``old`` and ``new`` are run too.

Usage: ``python benchmarks/bench_retrieval.py [--memory NAME=DIR ...] [--write-doc]``;
``--write-doc`` writes ``docs/benchmarks/retrieval.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_views  # noqa: E402

from grim.features import featurize_cloud, get_backbone  # noqa: E402
from grim.features.text import get_text_encoder  # noqa: E402
from grim.memory import MemoryStore  # noqa: E402
from grim.parts import PARTS  # noqa: E402
from grim.retrieve import entry_task_embedding, retrieve  # noqa: E402
from grim.types import FeatureCloud, MemoryIndex  # noqa: E402

DOC = ROOT / "docs" / "benchmarks" / "retrieval.md"
N_POINTS = 10_000

TASKS: dict[str, tuple[str, ...]] = {
    # the task texts of bench_real.TASKS (copied so that this script does not load the pipeline)
    "mug": ("drink from the mug", "hand the mug over to a person"),
    "pan": ("cook with the pan", "hand over the pan"),
    "spatula": ("flip the pancake with the spatula", "hand over the spatula"),
}


EXPECTED = {
    # the entry a person would pick for each task (category AND task right), for the second
    # total; entry ids of examples/build_default_memory.py
    "drink from the mug": "mug-drink",
    "hand the mug over to a person": "mug-handover",
    "cook with the pan": "frying-pan-saute",
    "hand over the pan": "frying-pan-handover",
    "flip the pancake with the spatula": "spatula-flip",
    "hand over the spatula": "spatula-handover",
}


@dataclass(frozen=True)
class Method:
    name: str
    embedding: str  # "old" or "new"
    descriptor: str  # "image" (the real image where there is one) or "renders"
    centre: bool = False
    alpha: float = 0.5


METHODS = (
    Method("old", "old", "image"),
    Method("new", "new", "image"),
    Method("old+centre", "old", "image", centre=True),
    Method("new+centre", "new", "image", centre=True),
    Method("old/renders", "old", "renders"),
    Method("new/renders", "new", "renders"),
    Method("task only", "new", "image", alpha=0.0),
    Method("visual only", "new", "image", alpha=1.0),
    Method("visual only/renders", "new", "renders", alpha=1.0),
)


def category_of(object_name: str) -> str:
    """The category of an entry's object (by its name in :mod:`grim.parts`; else the name)."""
    by_name = {p.name: p.category for p in PARTS.values()}
    return by_name.get(object_name, object_name)


@dataclass(frozen=True, eq=False)
class Scene:
    name: str
    group: str
    descriptors: dict[str, np.ndarray]  # "image" / "renders" -> (D,)


def subsample(cloud: FeatureCloud, n: int, seed: int = 0) -> FeatureCloud:
    if len(cloud) <= n:
        return cloud
    return cloud.subset(np.sort(np.random.default_rng(seed).choice(len(cloud), n, replace=False)))


def prepare(view: real_views.RealView, backbone: Any) -> Scene:
    cloud = subsample(view.cloud, N_POINTS)
    renders = featurize_cloud(cloud, backbone).mean_feature()
    image = renders
    if view.view is not None:
        image = featurize_cloud(cloud, backbone, views=[view.view]).mean_feature()
    return Scene(view.name, view.group, {"image": image, "renders": renders})


def with_embeddings(index: MemoryIndex, encoder: Any) -> dict[str, MemoryIndex]:
    """The index with the entries' task embeddings of each kind ("old", "new")."""
    old = np.asarray(encoder.encode(list(index.tasks)), np.float32)
    new = np.stack(
        [
            entry_task_embedding(t, o, encoder)
            for t, o in zip(index.tasks, index.object_names, strict=True)
        ]
    )
    return {
        "old": dataclasses.replace(index, task_embeddings=old),
        "new": dataclasses.replace(index, task_embeddings=new),
    }


def run(
    scenes: Sequence[Scene], memories: dict[str, Path], encoder: Any
) -> tuple[list[str], list[dict[str, Any]]]:
    """Every (scene, task) x method: the retrieved entry and whether its category is right."""
    records: list[dict[str, Any]] = []
    columns: list[str] = []
    first = True
    for mem_name, folder in memories.items():
        indexes = with_embeddings(MemoryStore(folder, create=False).index(), encoder)
        methods = METHODS if first else tuple(m for m in METHODS if m.name in ("old", "new"))
        for m in methods:
            col = m.name if first else f"{m.name} @ {mem_name}"
            columns.append(col)
            for s in scenes:
                for task in TASKS[s.group]:
                    emb = encoder.encode([task])[0]
                    res = retrieve(
                        indexes[m.embedding],
                        s.descriptors[m.descriptor],
                        emb,
                        alpha=m.alpha,
                        centre_visual=m.centre,
                    )
                    best = res.best
                    records.append(
                        {
                            "scene": s.name,
                            "group": s.group,
                            "task": task,
                            "method": col,
                            "entry": best.entry_id,
                            "ok": category_of(best.object_name) == s.group,
                            "exact": best.entry_id == EXPECTED[task],
                        }
                    )
        first = False
    return columns, records


def case_table(columns: list[str], records: list[dict[str, Any]]) -> tuple[list[str], list]:
    by = {(r["scene"], r["task"], r["method"]): r for r in records}
    pairs = list(dict.fromkeys((r["scene"], r["task"]) for r in records))
    rows = []
    for scene, task in pairs:
        cells = []
        for c in columns:
            r = by[(scene, task, c)]
            cells.append(f"{'ok' if r['ok'] else 'WRONG'} {r['entry']}")
        rows.append([scene, task, *cells])
    return ["view", "task", *columns], rows


def totals_table(
    columns: list[str], records: list[dict[str, Any]], key: str = "ok"
) -> tuple[list[str], list]:
    groups = list(dict.fromkeys(r["group"] for r in records)) + ["all"]
    rows = []
    for c in columns:
        cells = []
        for g in groups:
            rs = [r for r in records if r["method"] == c and (g == "all" or r["group"] == g)]
            k = sum(r[key] for r in rs)
            cells.append(f"{k}/{len(rs)} ({k / len(rs):.0%})")
        rows.append([c, *cells])
    return ["method", *groups], rows


def text_table(head: list[str], rows: list[list[str]]) -> str:
    w = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    line = lambda r: "  ".join(str(x).ljust(n) for x, n in zip(r, w, strict=True))  # noqa: E731
    return "\n".join([line(head), line(["-" * n for n in w]), *(line(r) for r in rows)])


def md_table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


def provenance(argv: Sequence[str]) -> str:
    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
        return out.stdout.strip() if out.returncode == 0 else "unknown"

    dirty = git("status", "--porcelain", "--", "grim", "benchmarks", "memory_store")
    command = shlex.join(["python", "benchmarks/bench_retrieval.py", *argv])
    return (
        f"Measured by `{command}` at commit `{git('rev-parse', '--short', 'HEAD')}`"
        + (" (with uncommitted changes)" if dirty else "")
        + f" on {datetime.date.today().isoformat()}."
    )


PAGE = """# Retrieval on real single views: is the retrieved entry's category right?

Written by `benchmarks/bench_retrieval.py --write-doc` (its docstring has the protocol); do not
edit by hand. {provenance}

Memories: {memories}. {n_pairs} (view, task) pairs: every real mug, pan and spatula view of
`benchmarks/real_views.py` with the tasks of `bench_real.py`. The run took {wall:.0f} s wall.

## Totals (category right / pairs)

{totals}

## Totals (entry right: category and task, e.g. `mug-handover` for the mug's hand-over)

{exact}

## What is measured and why

An entry's stored task embedding decides the task half of `S_joint`. Embedded as the bare task
verb (`old`), every entry with that verb ("handover" is on every one of the 17 objects) gets the same task
score for a query, so only the visual half can separate a mug's hand-over from a bowl's -- and
the `visual only` rows show how weak the visual descriptor is on real scans (features lifted
from a real image, or rendered from a real cloud, against features of the memory's rendered
frames). `new` embeds each entry's task as the mean of the embeddings of the task and "<task>
the <object>" (`grim.retrieve.entry_task_embedding`), so the task score also says which object
the entry was taught on. `+centre` subtracts the memory's mean visual descriptor from both sides
before the cosine (`retrieve(..., centre_visual=True)`); `/renders` takes the scene descriptor
from rendered views of the real cloud instead of its real image.

Memories other than `shipped` were built for the comparison with `python
examples/build_default_memory.py --views 3 --partial --out DIR` (`partial`: the first memory's
three frames at 40-62 deg elevation, with the pan and spatula entries) or are the store as
first shipped (`first-shipped`: commit 35aa5ba's `memory_store`, partial and without pan or
spatula entries).

Pairs `new` still gets wrong on `shipped`: {still_wrong}.

## Every pair (the retrieved entry per method)

{cases}
"""


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--memory",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a further memory to compare (old and new only)",
    )
    ap.add_argument("--write-doc", action="store_true", help=f"write {DOC.relative_to(ROOT)}")
    given = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(given)
    if not real_views.available():
        print(f"real data not found at {real_views.DATA}", file=sys.stderr)
        return 2
    memories = {"shipped": ROOT / "memory_store"}
    for spec in args.memory:
        name, _, folder = spec.partition("=")
        if not folder or not (Path(folder) / "store.json").is_file():
            print(f"--memory {spec}: expected NAME=DIR of a memory folder", file=sys.stderr)
            return 2
        memories[name] = Path(folder)
    t0 = time.perf_counter()
    backbone = get_backbone("efficientnet-lite0")
    encoder = get_text_encoder()
    views = [v for v in real_views.single_views(graspnet=False) if v.group in TASKS]
    print(f"featurizing {len(views)} views ...")
    scenes = [prepare(v, backbone) for v in views]
    columns, records = run(scenes, memories, encoder)
    cases = case_table(columns, records)
    totals = totals_table(columns, records)
    exact = totals_table(columns, records, "exact")
    print(text_table(*cases))
    print("\ncategory right:")
    print(text_table(*totals))
    print("\nentry right (category and task, the ids of EXPECTED):")
    print(text_table(*exact))
    wall = time.perf_counter() - t0
    print(f"\nwall time {wall:.0f} s")
    if args.write_doc:
        shown = []
        for name, folder in memories.items():
            try:
                where = str(folder.resolve().relative_to(ROOT))
            except ValueError:
                where = str(folder)
            n = len(MemoryStore(folder, create=False).index())
            shown.append(f"`{name}` = `{where}` ({n} entries)")
        DOC.parent.mkdir(parents=True, exist_ok=True)
        DOC.write_text(
            PAGE.format(
                provenance=provenance(given),
                memories="; ".join(shown),
                n_pairs=len(cases[1]),
                wall=wall,
                totals=md_table(*totals),
                exact=md_table(*exact),
                still_wrong=", ".join(
                    f"{r['scene']} / {r['task']} -> `{r['entry']}`"
                    for r in records
                    if r["method"] == "new" and not r["ok"]
                )
                or "none",
                cases=md_table(*cases),
            ),
            encoding="utf-8",
        )
        print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
