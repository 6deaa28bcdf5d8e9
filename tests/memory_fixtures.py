"""Deterministic small memory entries for the memory-store, bundle and CLI tests (also imported
by the writer subprocesses those tests start, with this folder on PYTHONPATH)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from grim.types import FeatureCloud, Grasp, MemoryEntry

OBJECTS = ("mug", "knife", "pan", "spatula")
TASKS = ("pour", "cut", "hand over", "stir")


def make_entry(
    seed: int,
    *,
    entry_id: str | None = None,
    object_name: str | None = None,
    task: str | None = None,
    n_points: int = 64,
    feature_dim: int = 8,
    feature_model: str | None = "test-backbone",
    text_model: str | None = "test-text",
    source: str = "expert_demo",
    created: str = "2024-01-01T00:00:00+00:00",
) -> MemoryEntry:
    """A valid entry whose every array is a function of ``seed``."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=0.05, size=(n_points, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(n_points, 3), dtype=np.uint8)
    nrm = rng.normal(size=(n_points, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    feats = filled = None
    if feature_model is not None:
        feats = rng.normal(size=(n_points, feature_dim)).astype(np.float32) + 0.5
        filled = rng.random(n_points) < 0.1
    emb = None if text_model is None else rng.normal(size=6).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    pose = np.eye(4)
    pose[:3, :3] = q
    pose[:3, 3] = rng.normal(scale=0.05, size=3)
    obj = object_name or OBJECTS[seed % len(OBJECTS)]
    return MemoryEntry(
        id=entry_id or f"{obj}-{seed:08d}",
        object_name=obj,
        task=task or TASKS[seed % len(TASKS)],
        cloud=FeatureCloud(
            points=pts,
            colors=cols,
            normals=nrm,
            features=feats,
            feature_model=feature_model if feats is not None else None,
            feature_filled=filled,
        ),
        grasp=Grasp(pose, float(rng.uniform(0.02, 0.08))),
        source=source,  # type: ignore[arg-type]
        created=created,
        provenance=f"synthetic test entry, seed {seed}",
        task_embedding=emb,
        text_model=text_model,
    )


def same_entry(a: MemoryEntry, b: MemoryEntry, *, provenance: bool = True) -> bool:
    """True when two entries hold equal metadata and arrays (``created`` included)."""
    fields = ["id", "object_name", "task", "source", "created", "revision", "text_model"]
    if provenance:
        fields.append("provenance")
    if any(getattr(a, f) != getattr(b, f) for f in fields):
        return False
    if a.feature_model != b.feature_model or a.grasp.width != b.grasp.width:
        return False
    if not np.array_equal(a.grasp.pose, b.grasp.pose):
        return False
    for name in ("points", "colors", "normals", "features", "feature_filled"):
        x, y = getattr(a.cloud, name), getattr(b.cloud, name)
        if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y)):
            return False
        if x is not None and x.dtype != y.dtype:
            return False
    x, y = a.task_embedding, b.task_embedding
    return (x is None) == (y is None) and (x is None or np.array_equal(x, y))


def tree_hash(root: Path) -> str:
    """A digest of every path (files and folders) and file content under ``root``."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            h.update(b"L" + rel.encode() + b"\0" + str(p.readlink()).encode())
        elif p.is_dir():
            h.update(b"D" + rel.encode() + b"\0")
        else:
            h.update(b"F" + rel.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()
