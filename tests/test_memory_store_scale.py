"""grim.memory.store at scale (issue 15): the append-only index delta and its compaction, a
batch killed by SIGKILL, a resumable bulk add, ``memory migrate``, and the ``list`` filter and
``verify`` progress of the CLI. Stores here hold a few thousand small entries, enough to cross
:data:`~grim.memory.store.APPEND_MIN_ROWS`; speed is measured by
``benchmarks/bench_memory_store.py``, not here."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import pty
import shutil
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixtures.memory import make_entry, tree_hash

from grim.memory import MemoryStore, content_id, index_from_entries
from grim.memory.store import APPEND_MIN_ROWS, PAUSE_ENV
from grim_studio.commands.memory import memory as memory_cli

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
N_BIG = APPEND_MIN_ROWS + 400


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(ROOT), env.get("PYTHONPATH", "")])
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", **extra)
    return env


def small(i: int) -> object:
    return make_entry(i, n_points=8)


def assert_index_matches_entries(root: Path) -> None:
    """A fresh store object's index equals the index rebuilt from the entries themselves."""
    store = MemoryStore(root, create=False)
    idx = store.index()
    expect = index_from_entries(store.entries())
    assert sorted(idx.ids) == list(expect.ids) == store.ids()
    pos = {eid: i for i, eid in enumerate(idx.ids)}
    rows = [pos[eid] for eid in expect.ids]
    assert [idx.object_names[r] for r in rows] == list(expect.object_names)
    assert [idx.tasks[r] for r in rows] == list(expect.tasks)
    assert [idx.sources[r] for r in rows] == list(expect.sources)
    assert (idx.feature_model, idx.text_model) == (expect.feature_model, expect.text_model)
    np.testing.assert_allclose(idx.visual[rows], expect.visual, atol=1e-6)
    np.testing.assert_allclose(idx.task_embeddings[rows], expect.task_embeddings, atol=1e-6)


@pytest.fixture(scope="module")
def big_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("big") / "mem"
    report = MemoryStore(root).add_batches((small(i) for i in range(N_BIG)), batch_size=500)
    assert len(report.added) == N_BIG and report.skipped == () and report.batches == 5
    return root


@pytest.fixture
def big(big_store: Path, tmp_path: Path) -> Path:
    root = tmp_path / "mem"
    shutil.copytree(big_store, root)
    return root


def _base_generation(root: Path) -> int:
    with np.load(root / "index.npz", allow_pickle=False) as npz:
        return int(npz["generation"])


# ---- the index: appends, deletes, compaction ---------------------------------------------------


def test_a_large_index_appends_a_delta_and_stays_equal_to_a_rebuild(big):
    store = MemoryStore(big, create=False)
    base_gen = _base_generation(big)
    assert (big / "index.d").is_dir()  # a large base keeps its vectors beside it
    store.add_many([small(i) for i in range(N_BIG, N_BIG + 60)])
    assert (big / "index-delta.npz").is_file() and _base_generation(big) == base_gen
    assert_index_matches_entries(big)
    # deletes from the base and from the delta, corrections, a restore: still appended
    for eid in [small(3).id, small(700).id, small(N_BIG + 5).id, small(N_BIG + 6).id]:
        store.delete(eid)
    store.correct(small(10).id, task="wipe")  # drops its task embedding
    store.correct(small(N_BIG + 7).id, object_name="cup")
    store.restore(small(700).id)
    store.purge(small(3).id)  # the trash is not indexed: the delta is only re-stamped
    with np.load(big / "index-delta.npz", allow_pickle=False) as npz:
        assert int(npz["generation"]) == store.generation()
    assert _base_generation(big) == base_gen
    assert_index_matches_entries(big)
    assert store.verify() == []
    # enough changes fold the delta into a new base
    store.add_batches((small(i) for i in range(N_BIG + 60, N_BIG + 700)), batch_size=100)
    assert _base_generation(big) != base_gen
    assert_index_matches_entries(big)
    assert store.verify() == []
    with np.load(big / "index.npz", allow_pickle=False) as npz:
        assert int(npz["generation"]) == store.generation() or (big / "index-delta.npz").is_file()
    assert len(list((big / "index.d").iterdir())) == 2  # only the current base's vectors


def test_a_row_of_another_backbone_compacts_and_keeps_the_majority_rule(big):
    store = MemoryStore(big, create=False)
    odd = make_entry(10**6, n_points=8, feature_model="dinov2-s", feature_dim=12)
    store.add(odd)
    idx = store.index()
    assert idx.feature_model == "test-backbone"
    assert not idx.visual[idx.ids.index(odd.id)].any()
    assert "dinov2-s" in store.index_gaps()["visual"][odd.id]
    assert not (big / "index-delta.npz").exists()  # re-decided by a compaction
    assert_index_matches_entries(big)


def test_a_damaged_delta_is_rebuilt_not_trusted(big):
    store = MemoryStore(big, create=False)
    store.add_many([small(i) for i in range(N_BIG, N_BIG + 3)])
    (big / "index-delta.npz").write_bytes(b"garbage")
    assert_index_matches_entries(big)


# ---- a batch killed by SIGKILL ------------------------------------------------------------------

_WRITER = r"""
import json, sys
from fixtures.memory import make_entry
from grim.memory import MemoryStore
root, start, count, batch = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
store = MemoryStore(root, create=False)
entries = (make_entry(i, n_points=8) for i in range(start, start + count))
if batch == 0:
    store.add_many(list(entries))
    print(json.dumps({}))
else:
    r = store.add_batches(entries, batch_size=batch)
    print(json.dumps({"added": len(r.added), "skipped": len(r.skipped), "batches": r.batches}))
"""


def _writer(root: Path, start: int, count: int, batch: int, pause: str | None = None):
    env = _env(**({PAUSE_ENV: pause} if pause else {}))
    args = [sys.executable, "-c", _WRITER, str(root), str(start), str(count), str(batch)]
    return subprocess.Popen(
        args, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _kill_at(proc: subprocess.Popen, marker: Path) -> None:
    """Wait until the writer has reached its pause point (its marker file), then SIGKILL it;
    a writer that ends first fails the test with its stderr."""
    deadline = time.monotonic() + 120
    while not marker.exists():
        try:
            proc.wait(timeout=0.02)
        except subprocess.TimeoutExpired:
            pass
        else:
            pytest.fail(f"the writer ended before its pause point: {proc.stderr.read()}")
        assert time.monotonic() < deadline, "the writer never reached its pause point"
    assert int(marker.read_text()) == proc.pid
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL


@pytest.mark.parametrize(
    ("point", "committed"),
    [
        ("after-arrays#120", False),
        ("before-commit", False),
        ("mid-commit", True),
        ("after-commit", True),
    ],
)
def test_a_batch_killed_by_sigkill_is_all_or_nothing_for_readers(big, tmp_path, point, committed):
    before = MemoryStore(big, create=False).ids()
    batch = [small(i).id for i in range(N_BIG, N_BIG + 200)]
    marker = tmp_path / "paused"
    _kill_at(_writer(big, N_BIG, 200, 0, pause=f"{point}:{marker}"), marker)
    reader = MemoryStore(big, create=False)
    expect = sorted(before + batch) if committed else before
    assert reader.ids() == expect
    assert sorted(reader.index().ids) == expect
    assert [s.id for s in reader.summaries(ids=batch)] == (batch if committed else [])
    assert reader.verify() == []
    assert_index_matches_entries(big)


# ---- resumable bulk add ------------------------------------------------------------------------


def test_a_killed_bulk_add_rerun_does_only_the_missing_work(tmp_path):
    root = tmp_path / "mem"
    MemoryStore(root)
    marker = tmp_path / "paused"
    # killed inside its third batch of 100: two batches are committed, the third is not
    _kill_at(_writer(root, 0, 600, 100, pause=f"after-arrays#250:{marker}"), marker)
    store = MemoryStore(root, create=False)
    done = store.ids()
    assert done == sorted(small(i).id for i in range(200))
    first = root / "entries" / done[0] / "rev-1.npz"
    stamp = (first.stat().st_ino, first.stat().st_mtime_ns)
    rerun = _writer(root, 0, 600, 100)
    out, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    assert json.loads(out) == {"added": 400, "skipped": 200, "batches": 6}
    assert store.ids() == sorted(small(i).id for i in range(600))
    assert (first.stat().st_ino, first.stat().st_mtime_ns) == stamp  # not written again
    assert store.verify() == []
    again = _writer(root, 0, 600, 100)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert json.loads(out) == {"added": 0, "skipped": 600, "batches": 6}


def test_content_ids_are_stable_and_differ_with_the_content():
    e = make_entry(1)
    assert content_id(e) == content_id(dataclasses.replace(e, id="other-1", provenance="x"))
    assert content_id(e) != content_id(dataclasses.replace(e, task="stir"))
    assert content_id(e) != content_id(make_entry(5, object_name=e.object_name, task=e.task))
    assert content_id(e).startswith(f"{e.object_name}-")


def test_add_batches_refuses_a_bad_batch_size_and_changes_nothing(tmp_path):
    store = MemoryStore(tmp_path)
    with pytest.raises(Exception, match="batch_size: must be a positive integer, got 0"):
        store.add_batches([make_entry(0)], batch_size=0)
    assert store.ids() == [] and store.generation() == 0


# ---- migrate -----------------------------------------------------------------------------------


def _old_layout_index(root: Path) -> None:
    """Rewrite ``index.npz`` as grim wrote it before issue 12 (fixed-width string columns)."""
    with np.load(root / "index.npz", allow_pickle=False) as npz:
        raw = {k: npz[k] for k in npz.files}
    old = {k: v for k, v in raw.items() if not k.endswith(("_utf8", "_ends"))}
    for key in ("ids", "object_names", "tasks", "sources", "visual_row_models", "text_row_models"):
        blob, ends = raw[f"{key}_utf8"].tobytes(), raw[f"{key}_ends"]
        starts = [0, *ends[:-1].tolist()]
        old[key] = np.array(
            [blob[a:b].decode() for a, b in zip(starts, ends.tolist(), strict=True)], dtype=str
        )
    np.savez(root / "index.npz", **old)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "grim_studio.cli", *args],
        env=_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_migrate_brings_a_copy_of_the_shipped_memory_to_the_current_layout(tmp_path):
    root = tmp_path / "memory_store"
    shutil.copytree(ROOT / "memory_store", root)
    ids = MemoryStore(root, create=False).ids()
    _old_layout_index(root)
    with np.load(root / "index.npz", allow_pickle=False) as npz:
        assert "ids" in npz.files and "ids_utf8" not in npz.files
    first = _cli("memory", "migrate", "--memory", str(root))
    assert first.returncode == 0, first.stderr
    assert "rebuilt the retrieval index" in first.stdout and "migrated" in first.stdout
    with np.load(root / "index.npz", allow_pickle=False) as npz:
        assert "ids_utf8" in npz.files and int(npz["generation"]) == MemoryStore(root).generation()
    assert_index_matches_entries(root)
    assert sorted(MemoryStore(root, create=False).index().ids) == ids
    snapshot = tree_hash(root)
    second = _cli("memory", "migrate", "--memory", str(root))
    assert second.returncode == 0, second.stderr
    assert "already in the current layout, nothing changed" in second.stdout
    assert tree_hash(root) == snapshot
    third = _cli("memory", "migrate", "--memory", str(root), "--json")
    assert third.returncode == 0, third.stderr
    assert json.loads(third.stdout) == {"memory": str(root), "changes": []}


def test_a_store_of_the_old_layout_keeps_working_without_migrating(tmp_path):
    root = tmp_path / "memory_store"
    shutil.copytree(ROOT / "memory_store", root)
    _old_layout_index(root)
    store = MemoryStore(root, create=False)
    assert sorted(store.index().ids) == store.ids()
    store.add(make_entry(7))
    assert make_entry(7).id in store.index().ids and store.verify() == []


def test_migrate_of_a_folder_that_is_no_store_says_so_and_creates_nothing(tmp_path):
    result = _cli("memory", "migrate", "--memory", str(tmp_path / "nothing"))
    assert result.returncode == 1
    assert result.stderr.startswith("Error: ") and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "nothing").exists()


# ---- the CLI: list filter, verify progress -----------------------------------------------------


def test_list_filters_by_object_and_task_substrings(tmp_path):
    store = MemoryStore(tmp_path)
    store.add_many([make_entry(i) for i in range(8)])  # objects and tasks cycle through 4 each
    result = CliRunner().invoke(
        memory_cli, ["list", "--memory", str(tmp_path), "--object", "MU", "--json"]
    )
    assert result.exit_code == 0, result.output
    got = json.loads(result.output)
    assert [r["id"] for r in got] == [make_entry(0).id, make_entry(4).id]
    result = CliRunner().invoke(
        memory_cli, ["list", "--memory", str(tmp_path), "--task", "hand", "--object", "pan"]
    )
    assert result.exit_code == 0, result.output
    assert make_entry(2).id in result.output and make_entry(6).id in result.output
    assert result.output.strip().endswith("2 entries")


def test_verify_shows_a_bar_on_a_terminal_and_nothing_in_a_pipe(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    store.add_many([make_entry(i) for i in range(5)])
    piped = _cli("memory", "verify", "--memory", str(tmp_path / "mem"))
    assert piped.returncode == 0, piped.stderr
    assert "ok: 5 entries" in piped.stdout and "verify" not in piped.stderr
    # stderr on a pseudo-terminal (80 columns, as a real one has a size): tqdm draws there
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    seen: list[bytes] = []

    def drain() -> None:  # read while the child runs, until its end closes the terminal
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # EIO: no writer left
                return
            if not chunk:
                return
            seen.append(chunk)

    reader = threading.Thread(target=drain)
    reader.start()
    cmd = [sys.executable, "-m", "grim_studio.cli", "memory", "verify"]
    proc = subprocess.Popen(
        [*cmd, "--memory", str(tmp_path / "mem")],
        env=_env(),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=follower,
        text=True,
    )
    os.close(follower)
    out, _ = proc.communicate(timeout=300)
    reader.join(timeout=60)
    os.close(leader)
    assert proc.returncode == 0 and "ok: 5 entries" in out
    assert b"verify:" in b"".join(seen) and b"/5 [" in b"".join(seen)  # "0/5 [00:00<?, ...]"


# ---- retrieval at scale ------------------------------------------------------------------------


def test_top_k_on_a_large_index_ranks_exactly_like_the_full_ranking():
    """The float32 pre-selection of ``retrieve(top_k=...)`` on a large memory keeps the exact
    float64 ranking, ties (duplicated rows) and exclusions included."""
    from grim.retrieve import retrieve
    from grim.types import MemoryIndex

    rng = np.random.default_rng(3)
    m = 3000
    vis = rng.normal(size=(m, 16)).astype(np.float32)
    txt = rng.normal(size=(m, 6)).astype(np.float32)
    vis[1::7], txt[1::7] = vis[0], txt[0]  # many exact ties
    vis /= np.linalg.norm(vis, axis=1, keepdims=True)
    txt /= np.linalg.norm(txt, axis=1, keepdims=True)
    idx = MemoryIndex(
        ids=tuple(f"e-{i:05d}" for i in range(m)),
        object_names=tuple(f"obj{i % 5}" for i in range(m)),
        tasks=tuple(f"task {i % 3}" for i in range(m)),
        sources=("expert_demo",) * m,
        visual=vis,
        feature_model="b",
        task_embeddings=txt,
        text_model="t",
    )
    for query, kw in [
        ((vis[0] + 0.01, txt[0]), {}),
        ((rng.normal(size=16), rng.normal(size=6)), {"exclude_objects": ["OBJ1"]}),
        ((None, rng.normal(size=6)), {"alpha": 0.3}),
    ]:
        full = retrieve(idx, query[0], query[1], **kw)
        top = retrieve(idx, query[0], query[1], top_k=10, **kw)
        np.testing.assert_array_equal(top.rows, full.rows[:10])
        np.testing.assert_array_equal(top.joint, full.joint[:10])
        assert top.excluded == full.excluded and top.n_entries == m


def test_find_with_a_delta_answers_from_the_name_columns_like_the_full_index(big):
    store = MemoryStore(big, create=False)
    store.add_many([small(i) for i in range(N_BIG, N_BIG + 30)])
    store.delete(small(5).id)
    store.correct(small(12).id, object_name="cup")
    assert (big / "index-delta.npz").is_file()
    fresh = MemoryStore(big, create=False)
    got = fresh.find(object_contains="CU", task_contains="")
    assert fresh._index_cache is None  # answered without building the index
    idx = MemoryStore(big, create=False).index()
    want = sorted(
        eid for eid, o in zip(idx.ids, idx.object_names, strict=True) if "cu" in o.casefold()
    )
    assert got == want and small(12).id in got and small(5).id not in fresh.find()
    assert fresh.find() == sorted(idx.ids) == store.ids()
    assert fresh.find(object_contains="no such object") == []
    # the merged index shares the store's vectors, read-only, instead of a second copy
    raw = fresh._read_index_arrays(fresh.generation())
    assert raw is not None and not raw["visual"].flags.writeable
    full = fresh.index()
    assert not full.visual.flags.writeable and not full.task_embeddings.flags.writeable
    assert np.shares_memory(full.visual, fresh._index_cache[2]["visual"])  # type: ignore[index]
