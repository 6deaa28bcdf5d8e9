"""The studio's app factory and its shared, guarded memory store (grim_studio.app)."""

from __future__ import annotations

import threading
import urllib.request
from pathlib import Path

import pytest
from fixtures.memory import make_entry

from grim.errors import InputError, MemoryStoreError
from grim.memory import MemoryStore
from grim_studio.app import SharedMemory, create_app


def test_create_app_serves_the_ui_on_localhost_and_stops(tmp_path: Path) -> None:
    app = create_app(tmp_path / "mem", port=0)
    try:
        assert app.host == "127.0.0.1"
        assert app.port > 0
        with urllib.request.urlopen(app.url, timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(2000).lower()
        assert (tmp_path / "mem" / "store.json").is_file()  # a new store was created
    finally:
        app.stop()
    app.stop()  # idempotent
    with pytest.raises(OSError):
        urllib.request.urlopen(app.url, timeout=2)


def test_create_app_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="port"):
        create_app(tmp_path / "mem", port=70000)
    with pytest.raises(InputError, match="does not exist"):
        create_app(tmp_path / "mem", port=0, scene=tmp_path / "nope.ply")
    with pytest.raises(MemoryStoreError, match="does not exist"):
        create_app(tmp_path / "missing", port=0, read_only=True)


def test_two_threads_saving_at_once_lose_nothing(tmp_path: Path) -> None:
    mem = SharedMemory(tmp_path / "mem", read_only=False)
    gen0 = mem.generation()
    errors: list[BaseException] = []

    def writer(offset: int) -> None:
        try:
            for i in range(15):
                entry = make_entry(offset + i)
                mem.write(lambda s, e=entry: s.add(e))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k * 100,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert mem.read(lambda s: len(s.ids())) == 30
    assert mem.generation() > gen0
    assert mem.changed.is_set()
    # Another process's view of the store agrees, and the store verifies.
    other = MemoryStore(tmp_path / "mem", create=False)
    assert len(other.ids()) == 30
    assert other.verify() == []


def test_read_only_memory_refuses_writes_and_keeps_the_store(tmp_path: Path) -> None:
    MemoryStore(tmp_path / "mem").add(make_entry(1))
    mem = SharedMemory(tmp_path / "mem", read_only=True)
    with pytest.raises(InputError, match="read-only"):
        mem.write(lambda s: s.add(make_entry(2)))
    assert mem.read(lambda s: s.ids()) == [make_entry(1).id]
