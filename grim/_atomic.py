"""Atomic file writes, the one implementation every writer in GRIM uses.

A file is written to a temporary name in its own folder, fsynced, renamed over the target with
``os.replace`` (atomic on POSIX), and the folder is fsynced so the rename survives a power cut.
A reader therefore sees the old file or the new one, never a half-written one; a failed write
leaves the target untouched and removes its temporary file.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from grim.errors import InputError

TMP_PREFIX = ".tmp-"
"""Prefix of temporary files (the memory store sweeps those a killed writer left behind)."""


def fsync_dir(folder: Path) -> None:
    """fsync a folder, so that a rename inside it is durable (a no-op where unsupported)."""
    with contextlib.suppress(OSError):  # not every platform can open a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_synced(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (not atomically) and fsync it."""
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _tmp_name(path: Path) -> Path:
    return path.parent / f"{TMP_PREFIX}{os.getpid()}-{secrets.token_hex(4)}-{path.name}"


def atomic_write(path: Path | str, data: bytes, *, durable: bool = True) -> None:
    """Write ``data`` to ``path`` atomically. ``durable=False`` skips the fsyncs: for caches that
    are validated on read, where losing the newest version to a power cut only costs a rebuild."""
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: cannot write, folder {path.parent} does not exist")
    tmp = _tmp_name(path)
    try:
        if durable:
            write_synced(tmp, data)
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if durable:
        fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_target(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix, for writers that pick the format by
    suffix) to write; on success it is fsynced and renamed over ``path``; on failure it is
    removed and ``path`` is untouched."""
    final = Path(path)
    if not final.parent.is_dir():
        raise InputError(f"{final}: cannot save, folder {final.parent} does not exist")
    tmp = _tmp_name(final).with_suffix(f".tmp{final.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
