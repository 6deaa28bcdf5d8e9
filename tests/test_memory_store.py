"""grim.memory.store: layout, revisions, trash, index, corruption handling, and real concurrent
and killed writer processes."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import filelock
import numpy as np
import pytest
from click.testing import CliRunner
from fixtures import run_threads
from fixtures.memory import make_entry, same_entry, tree_hash

from grim.errors import InputError, MemoryStoreError
from grim.memory import MemoryStore
from grim.memory import store as store_module
from grim.memory.store import PAUSE_ENV
from grim.types import Grasp
from grim_studio.cli import main as cli_main
from grim_studio.commands.memory import memory as memory_cli

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(ROOT), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


def _brute_force_index(store: MemoryStore) -> dict[str, tuple[np.ndarray | None, str | None]]:
    out = {}
    for e in store.entries():
        if e.cloud.features is None:
            out[e.id] = (None, None)
        else:
            m = e.cloud.features.astype(np.float64).mean(axis=0)
            out[e.id] = (m / np.linalg.norm(m), e.feature_model)
    return out


# ---- basics ------------------------------------------------------------------------------------


def test_a_new_store_has_the_documented_layout(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    assert len(store) == 0 and store.generation() == 0
    meta = json.loads((tmp_path / "mem" / "store.json").read_text())
    assert meta["schema"] == "grim-memory" and meta["version"] == 1
    e = store.add(make_entry(0))
    d = tmp_path / "mem" / "entries" / e.id
    assert sorted(p.name for p in d.iterdir()) == ["HEAD", "rev-1.json", "rev-1.npz"]
    assert (d / "HEAD").read_text() == "1\n"
    rev = json.loads((d / "rev-1.json").read_text())
    assert rev["grasp"]["pose"] == e.grasp.pose.tolist()
    assert rev["feature_model"] == "test-backbone" and rev["text_model"] == "test-text"
    with np.load(d / "rev-1.npz", allow_pickle=False) as npz:
        assert set(npz.files) >= {"points", "colors", "normals", "features", "task_embedding"}
    assert (tmp_path / "mem" / "index.npz").is_file()
    assert json.loads((tmp_path / "mem" / "index.json").read_text())["ids"] == [e.id]


def test_get_returns_the_entry_that_was_added(tmp_path):
    store = MemoryStore(tmp_path)
    entry = make_entry(3)
    assert same_entry(store.add(entry), entry)
    assert same_entry(store.get(entry.id), entry)
    assert same_entry(MemoryStore(tmp_path, create=False).get(entry.id), entry)


def test_entry_without_features_or_embedding_round_trips(tmp_path):
    store = MemoryStore(tmp_path)
    entry = make_entry(1, feature_model=None, text_model=None)
    store.add(entry)
    got = store.get(entry.id)
    assert same_entry(got, entry) and got.cloud.features is None and got.task_embedding is None


def test_add_refuses_an_id_that_exists_live_or_in_the_trash(tmp_path):
    store = MemoryStore(tmp_path)
    store.add(make_entry(0))
    with pytest.raises(MemoryStoreError, match="already in"):
        store.add(make_entry(0))
    store.delete(make_entry(0).id)
    with pytest.raises(MemoryStoreError, match="already in"):
        store.add(make_entry(0))


def test_new_ids_are_unique_and_named_after_the_object(tmp_path):
    store = MemoryStore(tmp_path)
    ids = {store.new_id("Coffee Mug!") for _ in range(200)}
    assert len(ids) == 200
    assert all(i.startswith("coffee-mug-") and len(i) == len("coffee-mug-") + 8 for i in ids)


def test_new_ids_with_a_task_read_like_the_shipped_ones_and_count_up(tmp_path):
    store = MemoryStore(tmp_path)
    got = []
    for k in range(3):
        eid = store.new_id("Coffee Mug!", "drink from the mug")
        store.add(make_entry(k, entry_id=eid))
        got.append(eid)
    assert got == [
        "coffee-mug-drink-from-the-mug",
        "coffee-mug-drink-from-the-mug-2",
        "coffee-mug-drink-from-the-mug-3",
    ]
    store.delete(got[0])  # an id in the trash is not reused (a restore must not collide)
    assert store.new_id("coffee mug", "Drink from the mug") == "coffee-mug-drink-from-the-mug-4"
    assert store.new_id("mug", "   ").startswith("mug-")  # no task: the random form


def test_summaries_and_entries_filter_by_object_task_and_source(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(8):
        store.add(make_entry(i, source="human_demo" if i < 2 else "expert_demo"))
    assert {s.id for s in store.summaries(object_name="mug")} == {"mug-00000000", "mug-00000004"}
    assert [s.task for s in store.summaries(task="cut")] == ["cut", "cut"]
    assert {e.id for e in store.entries(source="human_demo")} == {"mug-00000000", "knife-00000001"}
    assert store.summaries(object_name="mug", task="cut") == []
    s = store.summaries(object_name="pan")[0]
    assert (s.n_points, s.revision, s.feature_model) == (64, 1, "test-backbone")
    with pytest.raises(InputError, match="not one of"):
        store.summaries(source="youtube")


def test_opening_refuses_missing_foreign_and_newer_stores(tmp_path):
    with pytest.raises(MemoryStoreError, match="not a memory store"):
        MemoryStore(tmp_path / "absent", create=False)
    assert not (tmp_path / "absent").exists()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "thesis.tex").write_text("keep me")
    with pytest.raises(MemoryStoreError, match="not empty"):
        MemoryStore(tmp_path / "busy")
    MemoryStore(tmp_path / "new")
    meta = json.loads((tmp_path / "new" / "store.json").read_text())
    meta["version"] = 99
    (tmp_path / "new" / "store.json").write_text(json.dumps(meta))
    with pytest.raises(MemoryStoreError, match="newer than this grim"):
        MemoryStore(tmp_path / "new")


def test_a_folder_with_only_dotfiles_becomes_a_store(tmp_path):
    (tmp_path / ".gitkeep").write_text("")
    MemoryStore(tmp_path).add(make_entry(0))
    assert MemoryStore(tmp_path, create=False).ids() == ["mug-00000000"]


# ---- revisions, trash --------------------------------------------------------------------------


def test_correction_keeps_the_previous_revision_readable(tmp_path):
    store = MemoryStore(tmp_path)
    original = store.add(make_entry(0))
    new_pose = np.eye(4)
    new_pose[:3, 3] = [0.01, 0.02, 0.03]
    fixed = store.correct(original.id, grasp=Grasp(new_pose, 0.05), provenance="pose fixed")
    assert fixed.revision == 2 and np.array_equal(fixed.grasp.pose, new_pose)
    assert same_entry(store.get(original.id, revision=1), original)
    assert same_entry(store.get(original.id), fixed)
    assert [s.revision for s in store.revisions(original.id)] == [1, 2]
    # a correction that changes no array references the earlier arrays file
    rev2 = json.loads((tmp_path / "entries" / original.id / "rev-2.json").read_text())
    assert rev2["arrays"]["file"] == "rev-1.npz" and rev2["corrects_revision"] == 1
    # a new task without a new embedding drops the stale embedding, and writes new arrays
    third = store.correct(original.id, task="hand over")
    assert third.revision == 3 and third.task_embedding is None and third.text_model is None
    assert (tmp_path / "entries" / original.id / "rev-3.npz").is_file()
    assert store.get(original.id, revision=2).task_embedding is not None
    assert store.verify() == []


def test_correcting_nothing_or_a_missing_entry_is_refused(tmp_path):
    store = MemoryStore(tmp_path)
    e = store.add(make_entry(0))
    with pytest.raises(InputError, match="nothing to change"):
        store.correct(e.id)
    with pytest.raises(MemoryStoreError, match="no entry 'ghost'"):
        store.correct("ghost", task="x")
    with pytest.raises(MemoryStoreError, match="revisions 1..1"):
        store.get(e.id, revision=2)


def test_a_correction_from_a_stale_revision_is_refused_and_writes_nothing(tmp_path):
    store = MemoryStore(tmp_path)
    e = store.add(make_entry(0))
    store.correct(e.id, task="stir", expected_revision=1)  # still at 1: allowed
    before, gen = tree_hash(tmp_path), store.generation()
    with pytest.raises(MemoryStoreError, match="at revision 2, not 1"):
        store.correct(e.id, provenance="computed from revision 1", expected_revision=1)
    assert tree_hash(tmp_path) == before and store.generation() == gen
    assert store.correct(e.id, provenance="fresh", expected_revision=2).revision == 3


def test_provenance_reads_one_revision_s_notes(tmp_path):
    store = MemoryStore(tmp_path)
    e = store.add(make_entry(0))
    store.correct(e.id, provenance="second notes")
    assert store.provenance(e.id) == "second notes"
    assert store.provenance(e.id, revision=1) == e.provenance != "second notes"
    with pytest.raises(MemoryStoreError, match="revisions 1..2"):
        store.provenance(e.id, revision=3)
    with pytest.raises(MemoryStoreError, match="no entry 'ghost'"):
        store.provenance("ghost")


def test_delete_moves_to_the_trash_and_restore_brings_every_revision_back(tmp_path):
    store = MemoryStore(tmp_path)
    e = store.add(make_entry(0))
    other = store.add(make_entry(1))
    store.correct(e.id, task="stir")
    store.delete(e.id)
    assert store.ids() == [other.id] and store.deleted_ids() == [e.id]
    assert store.index().ids == (other.id,)
    with pytest.raises(MemoryStoreError, match="in the trash"):
        store.get(e.id)
    restored = store.restore(e.id)
    assert restored.revision == 2 and restored.task == "stir"
    assert same_entry(store.get(e.id, revision=1), e)
    assert store.deleted_ids() == [] and store.index().ids == tuple(sorted([e.id, other.id]))
    with pytest.raises(MemoryStoreError, match="no entry"):
        store.restore(e.id)
    store.delete(e.id)
    store.purge(e.id)
    assert store.deleted_ids() == [] and store.verify() == []


# ---- index -------------------------------------------------------------------------------------


def test_index_equals_a_brute_force_recomputation(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(7):
        store.add(make_entry(i))
    store.add(make_entry(50, feature_model=None, text_model=None))
    store.correct("mug-00000000", task="drink from")
    idx = store.index()
    brute = _brute_force_index(store)
    assert idx.ids == tuple(sorted(brute))
    assert idx.feature_model == "test-backbone" and idx.text_model == "test-text"
    for i, eid in enumerate(idx.ids):
        vec, _ = brute[eid]
        if vec is None:
            assert not idx.visual[i].any()
        else:
            np.testing.assert_allclose(idx.visual[i], vec, atol=1e-6)
        e = store.get(eid)
        assert idx.tasks[i] == e.task and idx.object_names[i] == e.object_name
        if e.task_embedding is None:
            assert not idx.task_embeddings[i].any()
        else:
            t = e.task_embedding.astype(np.float64)
            np.testing.assert_allclose(idx.task_embeddings[i], t / np.linalg.norm(t), atol=1e-6)
    assert store.index_gaps()["text"] == {
        "mug-00000000": "no task embedding",
        "pan-00000050": "no task embedding",
    }


def test_index_is_patched_by_writes_and_read_back_from_one_file(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(4):
        store.add(make_entry(i))
    on_disk = np.load(tmp_path / "index.npz", allow_pickle=False)
    assert int(on_disk["generation"]) == store.generation() == 4
    assert len(on_disk["ids_ends"]) == 4
    # a fresh object answers from index.npz alone: entry arrays are not touched
    for p in (tmp_path / "entries").glob("*/rev-1.npz"):
        p.chmod(0)
    try:
        idx = MemoryStore(tmp_path, create=False).index()
    finally:
        for p in (tmp_path / "entries").glob("*/rev-1.npz"):
            p.chmod(0o644)
    assert len(idx) == 4


def test_the_index_file_grows_with_the_text_not_with_the_longest_string(tmp_path):
    """Issue 12: one long task must not pad every row of index.npz to its length (a
    fixed-width string column grew it by rows x longest x 4 bytes)."""
    store = MemoryStore(tmp_path)
    store.add_many([make_entry(i) for i in range(40)])
    before = (tmp_path / "index.npz").stat().st_size
    long_task = "pour " + "x" * 490
    store.add(dataclasses.replace(make_entry(99), task=long_task))
    grown = (tmp_path / "index.npz").stat().st_size - before
    assert grown < 2 * len(long_task) + 1500, grown  # one row's text, not 41 x 500 x 4 bytes
    fresh = MemoryStore(tmp_path, create=False).index()
    assert long_task in fresh.tasks and len(fresh) == 41
    assert set(fresh.tasks) == {e.task for e in map(store.get, store.ids())}


def test_a_stale_or_damaged_index_is_rebuilt(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(3):
        store.add(make_entry(i))
    expect = store.index()
    (tmp_path / "index.npz").write_bytes(b"garbage")
    again = MemoryStore(tmp_path).index()
    assert again.ids == expect.ids and np.allclose(again.visual, expect.visual)
    assert store.verify() == []


def test_mixed_backbones_index_the_most_common_and_report_the_rest(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(3):
        store.add(make_entry(i, feature_model="efficientnet-lite0", feature_dim=8))
    store.add(make_entry(10, feature_model="dinov2-s", feature_dim=12))
    idx = store.index()
    assert idx.feature_model == "efficientnet-lite0" and idx.visual.shape == (4, 8)
    row = idx.ids.index("pan-00000010")
    assert not idx.visual[row].any()
    assert "dinov2-s" in store.index_gaps()["visual"]["pan-00000010"]
    # the majority flips when more dinov2 entries arrive; the index follows
    for i in range(11, 14):
        store.add(make_entry(i, feature_model="dinov2-s", feature_dim=12))
    assert store.index().feature_model == "dinov2-s" and store.index().visual.shape == (7, 12)
    assert store.verify() == []


def test_generation_lets_a_second_store_object_notice_changes(tmp_path):
    a, b = MemoryStore(tmp_path), MemoryStore(tmp_path)
    g = b.generation()
    assert len(b.index()) == 0
    a.add(make_entry(0))
    assert b.generation() == g + 1
    assert b.index().ids == ("mug-00000000",)


# ---- corruption --------------------------------------------------------------------------------


def test_a_corrupt_entry_is_reported_and_skipped_never_fatal(tmp_path):
    store = MemoryStore(tmp_path)
    for i in range(3):
        store.add(make_entry(i))
    npz = tmp_path / "entries" / "knife-00000001" / "rev-1.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    (tmp_path / "entries" / "pan-00000002" / "HEAD").write_text("7\n")
    fresh = MemoryStore(tmp_path)
    assert [e.id for e in fresh.entries()] == ["mug-00000000"]
    assert [s.id for s in fresh.summaries()] == ["knife-00000001", "mug-00000000"]
    # the cached index still lists what was committed; retrieval callers skip failed gets
    assert set(fresh.index().ids) == {"knife-00000001", "mug-00000000", "pan-00000002"}
    probs = fresh.problems()
    assert any("knife-00000001" in p and "sha256" in p for p in probs)
    assert any("pan-00000002" in p and "revision 7" in p for p in probs)
    with pytest.raises(MemoryStoreError, match="sha256"):
        fresh.get("knife-00000001")
    assert len(fresh.verify()) == 2
    before = tree_hash(tmp_path / "entries")
    fresh.add(make_entry(3))  # writing still works, and leaves the damaged entries alone
    after = {p.name for p in (tmp_path / "entries").iterdir()}
    assert {"knife-00000001", "pan-00000002", "spatula-00000003"} <= after
    assert before != tree_hash(tmp_path / "entries")


def test_a_pickled_array_in_an_entry_is_reported_not_loaded(tmp_path):
    store = MemoryStore(tmp_path)
    e = store.add(make_entry(0))
    d = tmp_path / "entries" / e.id
    import hashlib
    import io

    buf = io.BytesIO()
    np.savez(buf, points=np.array([{"evil": 1}], dtype=object))
    data = buf.getvalue()
    (d / "rev-1.npz").write_bytes(data)
    meta = json.loads((d / "rev-1.json").read_text())
    meta["arrays"].update(sha256=hashlib.sha256(data).hexdigest(), size=len(data))
    (d / "rev-1.json").write_text(json.dumps(meta))
    with pytest.raises(MemoryStoreError, match="pickled Python objects"):
        store.get(e.id)
    assert any("pickled" in p for p in store.verify())


def test_a_held_lock_times_out_with_a_clear_error(tmp_path):
    store = MemoryStore(tmp_path, lock_timeout=0.3)
    holder = filelock.FileLock(tmp_path / ".lock", thread_local=False)
    holder.acquire()  # another writer, as any platform's filelock takes it
    try:
        with pytest.raises(MemoryStoreError, match=r"locked by another writer.*waited 0\.3 s"):
            store.add(make_entry(0))
        assert store.ids() == []
    finally:
        holder.release()
    store.add(make_entry(0))
    assert store.ids() == ["mug-00000000"]


def test_a_raw_flock_of_an_older_writer_still_excludes_us(tmp_path):
    fcntl = pytest.importorskip("fcntl")  # POSIX: writers before filelock used flock directly
    store = MemoryStore(tmp_path, lock_timeout=0.3)
    fd = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(MemoryStoreError, match="locked by another writer"):
            store.add(make_entry(0))
    finally:
        os.close(fd)
    store.add(make_entry(0))
    assert store.ids() == ["mug-00000000"]


def test_threads_adding_at_once_through_one_store_object_lose_nothing(tmp_path):
    store = MemoryStore(tmp_path)
    run_threads([lambda i=i: store.add(make_entry(i)) for i in range(12)])
    assert len(store) == 12 and len(store.index()) == 12 and store.verify() == []


# ---- real processes ----------------------------------------------------------------------------
# Writers are real processes forked from one pre-imported Python server (so each costs
# milliseconds, not a fresh interpreter start). A child opens its own store, so it has its own
# file descriptors and flock; SIGKILL kills it like any other process.

_SERVER = r"""
import json, os, sys, time, traceback
from pathlib import Path
from fixtures.memory import make_entry
from grim.memory import MemoryStore
import grim.memory.store

def run(op, a):
    store = MemoryStore(a["root"])
    if op == "add_range":
        Path(a["ready"]).write_text("ready")
        while not Path(a["go"]).exists():
            time.sleep(0.002)
        for i in range(a["start"], a["start"] + a["count"]):
            store.add(make_entry(i))
    elif op == "add":
        store.add(make_entry(100))
    elif op == "add_many":
        store.add_many([make_entry(i) for i in (101, 102, 103)])
    elif op == "correct":
        store.correct("mug-00000000", task="drink from")
    elif op == "delete":
        store.delete("mug-00000000")
    elif op == "loop":
        for i in range(10_000):
            store.add(make_entry(i))
            # atomically: a kill inside a plain write_text would leave it empty
            Path(a["progress"] + ".tmp").write_text(str(i + 1))
            os.replace(a["progress"] + ".tmp", a["progress"])

def exit_code(status):
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)

done = {}
for line in sys.stdin:
    cmd = json.loads(line)
    if "poll" in cmd:  # has the child ended? (without waiting)
        pid, status = os.waitpid(cmd["poll"], os.WNOHANG)
        if pid:
            done[pid] = exit_code(status)
        print(json.dumps({"code": done.get(cmd["poll"])}), flush=True)
        continue
    if "wait" in cmd:
        if cmd["wait"] not in done:
            done[cmd["wait"]] = exit_code(os.waitpid(cmd["wait"], 0)[1])
        print(json.dumps({"pid": cmd["wait"], "code": done[cmd["wait"]]}), flush=True)
        continue
    pid = os.fork()
    if pid == 0:
        os.environ.update(cmd.get("env", {}))
        try:
            run(cmd["op"], cmd["args"])
            os._exit(0)
        except BaseException:
            traceback.print_exc()
            os._exit(1)
    print(json.dumps({"pid": pid}), flush=True)
"""


class _Forker:
    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _SERVER],
            env=_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1"),
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def _ask(self, cmd: dict) -> dict:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def start(self, op: str, env: dict[str, str] | None = None, **args: object) -> int:
        return int(self._ask({"op": op, "args": args, "env": env or {}})["pid"])

    def wait(self, pid: int) -> int:
        return int(self._ask({"wait": pid})["code"])

    def poll(self, pid: int) -> int | None:
        """The child's exit code if it has ended, else ``None``."""
        code = self._ask({"poll": pid})["code"]
        return None if code is None else int(code)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def forker():
    f = _Forker()
    yield f
    f.close()


def _wait_for(
    path: Path, what: str, forker: _Forker, pids: list[int], timeout: float = 120
) -> None:
    """Wait until ``path`` exists; a child of ``pids`` that ends first (crashed: its traceback
    is on stderr) fails the test at once, not after the timeout."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        for pid in pids:
            code = forker.poll(pid)
            assert code is None, f"writer {pid} exited with {code} before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)


def test_two_processes_adding_50_entries_each_leave_exactly_100_valid_entries(tmp_path, forker):
    root = tmp_path / "mem"
    MemoryStore(root)
    go = tmp_path / "go"
    pids, readies = [], []
    for k, start in enumerate((0, 1000)):
        readies.append(tmp_path / f"ready{k}")
        pids.append(
            forker.start(
                "add_range",
                root=str(root),
                start=start,
                count=50,
                ready=str(readies[-1]),
                go=str(go),
            )
        )
    assert len(set(pids)) == 2 and os.getpid() not in pids
    for r in readies:
        _wait_for(r, "the writers to start", forker, pids)
    go.write_text("go")
    assert [forker.wait(pid) for pid in pids] == [0, 0]
    store = MemoryStore(root, create=False)
    expected = [make_entry(i) for i in (*range(50), *range(1000, 1050))]
    assert store.ids() == sorted(e.id for e in expected)
    for e in expected:
        assert same_entry(store.get(e.id), e)
    assert store.generation() == 100 and len(store.index()) == 100
    result = CliRunner().invoke(cli_main, ["memory", "verify", "--memory", str(root)])
    assert result.exit_code == 0, result.output
    assert "ok: 100 entries" in result.output


def test_a_writer_holding_the_lock_makes_another_process_wait_and_time_out(tmp_path, forker):
    """Contention proven by a handshake: writer A is paused INSIDE the lock (its marker file
    says so); a second writer then cannot get the lock and times out, and gets it once A is
    gone."""
    root = tmp_path / "mem"
    MemoryStore(root)
    marker = tmp_path / "paused"
    pid = forker.start("add", env={PAUSE_ENV: f"after-arrays:{marker}"}, root=str(root))
    _wait_for(marker, "the writer to hold the lock", forker, [pid])
    other = MemoryStore(root, create=False, lock_timeout=0.2)
    with pytest.raises(MemoryStoreError, match="locked by another writer"):
        other.add(make_entry(7))
    os.kill(pid, signal.SIGKILL)
    assert forker.wait(pid) == -signal.SIGKILL
    other.add(make_entry(7))
    assert make_entry(7).id in other.ids() and make_entry(100).id not in other.ids()


# (operation, pause point, ids after recovery)
_BASE = ["knife-00000001", "mug-00000000", "pan-00000002"]
_KILLS = {
    "add/after-arrays": ("add", "after-arrays", _BASE),
    "add/after-metadata": ("add", "after-metadata", _BASE),
    "add_many/before-commit": ("add_many", "before-commit", _BASE),
    "add_many/mid-commit": (
        "add_many",
        "mid-commit",
        sorted([*_BASE, "knife-00000101", "pan-00000102", "spatula-00000103"]),
    ),
    "correct/after-metadata": ("correct", "after-metadata", _BASE),
    "delete/after-generation": ("delete", "after-generation", _BASE),
}


@pytest.mark.parametrize("case", list(_KILLS))
def test_a_writer_killed_mid_write_leaves_a_store_that_verifies(tmp_path, forker, case):
    op, point, ids_after = _KILLS[case]
    root = tmp_path / "mem"
    store = MemoryStore(root)
    base = [store.add(make_entry(i)) for i in range(3)]
    marker = tmp_path / "paused"
    pid = forker.start(op, env={PAUSE_ENV: f"{point}:{marker}"}, root=str(root))
    _wait_for(marker, f"the writer to reach {point}", forker, [pid])
    assert int(marker.read_text()) == pid
    os.kill(pid, signal.SIGKILL)
    assert forker.wait(pid) == -signal.SIGKILL
    # readers see exactly the committed entries, intact, while the leftovers are still there:
    # a batch killed mid-commit is whole for them already (all-or-nothing for readers too)
    reader = MemoryStore(root, create=False)
    assert reader.ids() == ids_after
    for eid in ids_after:
        assert reader.get(eid).id == eid
    assert [s.id for s in reader.summaries()] == ids_after
    if point in ("after-arrays", "after-metadata", "before-commit", "mid-commit"):
        assert any("interrupted write" in p for p in reader.problems())
    for e in base:
        assert same_entry(reader.get(e.id), e)
    # `memory verify` (the CLI) recovers and passes
    result = CliRunner().invoke(memory_cli, ["verify", "--memory", str(root)])
    assert result.exit_code == 0, result.output
    assert reader.ids() == ids_after and reader.problems() == []
    assert not any((root / "staging").iterdir())
    for e in base:
        assert same_entry(reader.get(e.id), e)
    assert reader.get("mug-00000000").revision == 1
    # the kernel released the dead writer's lock: writing works again
    reader.add(make_entry(200))
    assert reader.verify() == [] and len(reader.index()) == len(ids_after) + 1


def test_a_writer_killed_at_a_random_moment_keeps_every_completed_entry(tmp_path, forker):
    root = tmp_path / "mem"
    MemoryStore(root)
    progress = tmp_path / "progress"
    pid = forker.start("loop", root=str(root), progress=str(progress))
    deadline = time.monotonic() + 120
    while not (progress.exists() and int(progress.read_text() or 0) >= 8):
        assert forker.poll(pid) is None, "the writer ended before it was killed"
        assert time.monotonic() < deadline
        time.sleep(0.002)
    time.sleep(0.013)  # land somewhere inside a later add
    os.kill(pid, signal.SIGKILL)
    assert forker.wait(pid) == -signal.SIGKILL
    done = int(progress.read_text() or 0)
    store = MemoryStore(root, create=False)
    assert store.verify() == []
    ids = store.ids()
    assert done <= len(ids) <= done + 1
    for i in range(len(ids)):
        assert same_entry(store.get(make_entry(i).id), make_entry(i))


def test_a_reader_never_sees_a_half_written_entry(tmp_path):
    root = tmp_path / "mem"
    writer = MemoryStore(root)
    stop = threading.Event()
    reads = [0]

    def read_loop() -> None:
        # any exception here (a half-written entry, or anything else) fails the test
        reader = MemoryStore(root, create=False)
        while not stop.is_set():
            for eid in reader.ids():
                assert reader.get(eid).id == eid
                reads[0] += 1

    def write_all() -> None:
        try:
            for i in range(6):
                writer.add(make_entry(i))
                writer.correct(make_entry(i).id, task=f"task {i}")
        finally:
            stop.set()

    run_threads([read_loop, write_all])
    assert writer.verify() == [] and len(writer) == 6


def test_a_write_failing_before_its_commit_leaves_no_staging_and_no_entry(tmp_path, monkeypatch):
    store = MemoryStore(tmp_path)
    store.add(make_entry(0))
    real = store_module._write_staged
    calls = [0]

    def disk_full_on_the_fourth_file(path, data):  # type: ignore[no-untyped-def]
        calls[0] += 1
        if calls[0] == 4:  # inside the second entry of the batch
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(store_module, "_write_staged", disk_full_on_the_fourth_file)
    with pytest.raises(OSError, match="No space left"):
        store.add_many([make_entry(1), make_entry(2)])
    monkeypatch.undo()
    assert store.ids() == [make_entry(0).id]
    staging = tmp_path / "staging"
    assert not staging.exists() or not any(staging.iterdir())
    assert store.verify(recover=False) == []


# ---- the index's finiteness contract: checked when written, trusted when read ----------------


def test_a_non_finite_vector_is_refused_when_it_would_be_written_to_the_index(tmp_path):
    from grim.memory.index import IndexRow, assemble_index

    nan = np.full(8, np.nan, dtype=np.float32)
    row = IndexRow("a-1", "a", "t", "expert_demo", 1, "m", nan, None, None)
    with pytest.raises(InputError, match="NaN or inf"):
        assemble_index([row], 1)
    store = MemoryStore(tmp_path)
    store.add_many([make_entry(i) for i in range(3)])
    raw = store_module.MemoryStore(tmp_path, create=False)._read_index_arrays(store.generation())
    assert raw is not None
    bad = dataclasses.replace(row, feature_model=str(raw["visual_model"]))
    with pytest.raises(InputError, match="NaN or inf"):  # the append and patch paths
        store_module._new_row_columns(raw, [bad])
    with pytest.raises(InputError, match="NaN or inf"):
        store_module._patch_arrays(raw, set(), [bad], 9)
    # an entry whose stored vector is not finite is left out of a rebuilt index, with a warning
    import hashlib
    import io

    d = tmp_path / "entries" / "mug-00000000"
    with np.load(d / "rev-1.npz", allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["global_visual"] = np.full_like(arrays["global_visual"], np.inf)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    (d / "rev-1.npz").write_bytes(data)
    meta = json.loads((d / "rev-1.json").read_text())
    meta["arrays"].update(sha256=hashlib.sha256(data).hexdigest(), size=len(data))
    (d / "rev-1.json").write_text(json.dumps(meta))
    (tmp_path / "index.npz").unlink()
    idx = MemoryStore(tmp_path, create=False).index()
    assert "mug-00000000" not in idx.ids and len(idx) == 2
    assert np.isfinite(idx.visual).all()


def test_the_stored_index_skips_the_scan_but_a_callers_vectors_are_still_checked(
    tmp_path, monkeypatch
):
    import grim.types
    from grim.memory.index import StoredIndex

    store = MemoryStore(tmp_path)
    store.add_many([make_entry(i) for i in range(3)])
    scans = []
    real = grim.types.as_array
    monkeypatch.setattr(grim.types, "as_array", lambda *a, **k: scans.append(a[1]) or real(*a, **k))
    idx = MemoryStore(tmp_path, create=False).index()  # read back from index.npz
    assert isinstance(idx, StoredIndex) and scans == []
    assert not idx.visual.flags.writeable and not idx.task_embeddings.flags.writeable
    nan = np.array(idx.visual, copy=True)
    nan[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):  # a writable array of the caller
        dataclasses.replace(idx, visual=nan)
    nan.flags.writeable = False
    with pytest.raises(InputError, match="non-finite"):  # read-only float32 is no pass either
        dataclasses.replace(idx, visual=nan)
    with pytest.raises(InputError, match="non-finite"):
        StoredIndex(**{**{f: getattr(idx, f) for f in idx.__dataclass_fields__}, "visual": nan})
    from grim.memory.index import index_from_arrays

    raw = store._read_index_arrays(store.generation())
    assert raw is not None
    with pytest.raises(InputError, match="non-finite"):  # unchecked arrays are scanned
        index_from_arrays({**raw, "visual": nan})
    assert "visual" in scans


def test_packed_text_columns_unpack_exactly_and_refuse_bad_offsets():
    def packed(strs, ends=None):
        enc = [s.encode("utf-8") for s in strs]
        blob = np.frombuffer(b"".join(enc), dtype=np.uint8)
        return {"k_utf8": blob, "k_ends": np.cumsum([len(e) for e in enc], dtype=np.int64)}

    cases = [[], [""], ["", ""], ["a", "", "é€ 杯", "", ""], ["mug-1", "pan-22"] * 500]
    cases += [["x\x1fy", "z"], ["bench-text"] * 300, ["é"] * 3, ["ab", "ab", "ac"], ["ab", "ba"]]
    for strs in cases:
        col = store_module._unpack_text(packed(strs), "k", len(strs))
        assert col.dtype == object and col.tolist() == strs
    split_char = packed(["é"])
    split_char["k_ends"] = np.array([1, 2])  # an offset inside a two-byte character
    with pytest.raises(ValueError):
        store_module._unpack_text(split_char, "k", 2)
    with pytest.raises(ValueError, match="offsets"):
        store_module._unpack_text(packed(["ab", "c"]), "k", 3)
    backwards = packed(["ab", "c"])
    backwards["k_ends"] = np.array([3, 2])
    with pytest.raises(ValueError, match="offsets"):
        store_module._unpack_text(backwards, "k", 2)
