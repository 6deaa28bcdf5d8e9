"""grim._atomic: a write interrupted at any point -- an I/O error, a failed rename, a SIGKILL --
leaves the old file whole; checked on atomic_write itself and through its users (the memory
store, the eval runner's JSON, save_cloud)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures.memory import make_entry

from grim._atomic import TMP_PREFIX, atomic_target, atomic_write
from grim.eval.runner import write_json_atomic
from grim.io import load_cloud, save_cloud
from grim.memory import MemoryStore
from grim.types import FeatureCloud

OLD, NEW = b"old contents, complete\n" * 100, b"new contents\n" * 1000


def _failing(real, fail_if):
    def call(*args, **kwargs):
        if fail_if(*args):
            raise OSError(28, "No space left on device (injected)")
        return real(*args, **kwargs)

    return call


@pytest.mark.parametrize("durable", [True, False])
def test_a_failed_rename_leaves_the_old_file_whole_and_no_temporary(tmp_path, monkeypatch, durable):
    target = tmp_path / "f.bin"
    target.write_bytes(OLD)
    monkeypatch.setattr(os, "replace", _failing(os.replace, lambda *a: True))
    with pytest.raises(OSError, match="injected"):
        atomic_write(target, NEW, durable=durable)
    assert target.read_bytes() == OLD
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def test_a_failed_fsync_leaves_the_old_file_whole(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    target.write_bytes(OLD)
    monkeypatch.setattr(os, "fsync", _failing(os.fsync, lambda *a: True))
    with pytest.raises(OSError, match="injected"):
        atomic_write(target, NEW)
    assert target.read_bytes() == OLD
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def test_a_successful_write_replaces_the_file_and_leaves_nothing_else(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(OLD)
    atomic_write(target, NEW)
    assert target.read_bytes() == NEW
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


_KILLED_WRITER = r"""
import os, sys, time
from grim._atomic import atomic_write

def paused_replace(src, dst):
    # the new data is fully written to its temporary file: stop here, to be killed
    print("paused", src, flush=True)
    time.sleep(600)

os.replace = paused_replace
atomic_write(sys.argv[1], b"new contents\n" * 1000)
print("finished", flush=True)
"""


def test_a_writer_killed_before_its_rename_leaves_the_old_file_whole(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(OLD)
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(target)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # blocks until the writer reaches its rename (or exits)
        assert line.startswith("paused"), f"the writer never reached a rename: {line!r}"
        tmp = Path(line.split(maxsplit=1)[1].strip())
        assert tmp.parent == tmp_path and tmp.name.startswith(TMP_PREFIX)
        assert tmp.read_bytes() == NEW  # the new data went to the temporary file ...
        assert target.read_bytes() == OLD  # ... and never touched the target
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert target.read_bytes() == OLD


def test_atomic_target_removes_its_temporary_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "c.npz"
    target.write_bytes(OLD)
    with pytest.raises(RuntimeError, match="writer failed"), atomic_target(target) as tmp:
        tmp.write_bytes(NEW[:10])
        raise RuntimeError("writer failed")
    assert target.read_bytes() == OLD
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


# ---- through the writers that use it ----------------------------------------------------------


def test_a_store_correction_whose_head_write_fails_keeps_the_old_revision(tmp_path, monkeypatch):
    store = MemoryStore(tmp_path / "mem")
    e = store.add(make_entry(0))
    head = tmp_path / "mem" / "entries" / e.id / "HEAD"
    before = head.read_bytes()
    monkeypatch.setattr(
        os, "replace", _failing(os.replace, lambda src, dst: Path(dst).name == "HEAD")
    )
    with pytest.raises(OSError, match="injected"):
        store.correct(e.id, task="something else entirely")
    monkeypatch.undo()
    assert head.read_bytes() == before
    reader = MemoryStore(tmp_path / "mem", create=False)
    got = reader.get(e.id)
    assert got.revision == 1 and got.task == e.task
    reader.verify()  # sweeps what the failed correction left (its rev-2.json)
    assert reader.verify() == [] and reader.get(e.id).task == e.task


def test_the_eval_runners_json_survives_a_failed_write(tmp_path, monkeypatch):
    path = tmp_path / "cache" / "r.json"
    write_json_atomic(path, {"score": 1})
    monkeypatch.setattr(os, "replace", _failing(os.replace, lambda *a: True))
    with pytest.raises(OSError, match="injected"):
        write_json_atomic(path, {"score": 2, "more": list(range(1000))})
    assert json.loads(path.read_text()) == {"score": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["r.json"]


def test_save_cloud_over_an_existing_file_that_fails_keeps_the_old_cloud(tmp_path, monkeypatch):
    path = tmp_path / "cloud.npz"
    old = FeatureCloud(np.arange(30.0).reshape(10, 3))
    save_cloud(path, old)
    monkeypatch.setattr(os, "replace", _failing(os.replace, lambda *a: True))
    with pytest.raises(OSError, match="injected"):
        save_cloud(path, FeatureCloud(np.ones((500, 3))))
    monkeypatch.undo()
    np.testing.assert_array_equal(load_cloud(path).points, old.points)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.npz"]
