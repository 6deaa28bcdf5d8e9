"""Build the default memory shipped in ``memory_store/`` (deterministic).

    python examples/build_default_memory.py [--out memory_store] [--only ID ...]
                                            [--views 10] [--partial]

For every demonstration in :data:`ycb_catalog.MEMORY` (object, task, the part to hold, how to
approach it):

1. **What a camera sees.** The object (YCB, or a procedural frying pan / spatula of
   :mod:`scene_renderer`) rests on a table; :data:`VIEWS` (10) depth-camera frames from seeded
   viewpoints all around it, low and high, go through the sensor model of :mod:`scene_renderer`
   (noise, grazing-angle holes, dropout); the object's valid depth pixels are back-projected and
   fused into one cloud (complete but for the underside on the table), voxel-thinned and
   subsampled to :data:`N_POINTS` points (:func:`grim.memory.budget_indices`), in the
   object's mesh frame (the frame of :mod:`grim.parts`). Normals come from
   :func:`grim.candidates.estimate_normals`, as the studio's demonstration panel gets them.
2. **Features.** The default backbone (``efficientnet-lite0``) on the same RGB frames, lifted
   onto the points with :func:`grim.features.lift_features`; the task text embedded with the
   default text encoder (``minilm``) by :func:`grim.retrieve.entry_task_embedding` (the task and
   "<task> the <object>"), as every writer of a memory entry does.
   ``--views 3 --partial`` builds the first shipped memory's partial entries instead (three
   frames from one side).
3. **The grasp, authored from the part labels** the way a person does it in the studio: a point
   on the named part (at a given share along it), an approach direction (from above, radially,
   or along the part's cross-section), a closing axis across the part, the opening from the
   part's thickness there plus a margin. The grasp centre sits in the middle of the part's
   cross-section (at most 2.5 cm deep, finger tips above the table). It is then checked
   against the object's full surface: no surface point inside a finger or the palm (with a
   3 mm safety margin), the part between the pads; if the first guess collides it is widened,
   backed off or turned about the approach axis, the smallest change first.
4. **Stored** through :class:`grim.memory.MemoryStore` (the only writer of a store) as source
   ``expert_demo``, with the one-line rationale and the YCB credit in the provenance.

The store is built in a fresh folder next to ``--out`` and swapped in when complete. Every
random choice is seeded by the entry's id and ``created`` is a fixed date, so a rebuild gives
the same entries.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scene_renderer as sr
from ycb_catalog import MEMORY, PROCEDURAL_CREDIT, YCB_CREDIT, EntrySpec, is_procedural

from grim.candidates import estimate_normals
from grim.errors import GrimError
from grim.features import DEFAULT_BACKBONE, DEFAULT_TEXT_ENCODER
from grim.features.backbones import get_backbone
from grim.features.lifting import lift_features
from grim.features.text import get_text_encoder
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.memory import DEFAULT_ENTRY_POINTS, ENTRY_VOXEL, MemoryStore, budget_indices
from grim.parts import object_parts
from grim.retrieve import entry_task_embedding
from grim.types import FeatureCloud, Grasp, MemoryEntry

N_POINTS = DEFAULT_ENTRY_POINTS
"""Points per shipped cloud (:data:`grim.memory.DEFAULT_ENTRY_POINTS`, the budget of every new
entry). A complete entry spreads them over the whole seen surface."""
VIEWS = 10
"""Camera frames per entry, all around the object (``--views``)."""
VOXEL = ENTRY_VOXEL
"""Voxel size (metres) of the thinning before the subsampling."""
CREATED = "2025-01-01T00:00:00+00:00"
BACKBONE = DEFAULT_BACKBONE
TEXT_MODEL = DEFAULT_TEXT_ENCODER
WIDTH_MARGIN = 0.006
"""Opening beyond the part's thickness on each side (metres)."""
SAFETY = 0.003
"""Clearance the authored gripper keeps from the object's surface (metres)."""


def entry_id(spec: EntrySpec) -> str:
    """Stable id: ``<object>-<task>`` in lower-case words joined by ``-``."""
    words = f"{spec.object_name} {spec.task}".lower().replace("_", " ").split()
    return "-".join("".join(ch for ch in w if ch.isalnum()) for w in words)


def seed_of(text: str) -> int:
    return sr.hash_key(text) % (2**31)


# ---- geometry ---------------------------------------------------------------------------------


def surface_samples(key: str, n: int = 40000) -> np.ndarray:
    """``(n, 3)`` points spread evenly (by area) over the object's mesh, mesh frame (seeded)."""
    asset = sr.load_object(key)
    tri = asset.vertices[asset.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed_of("samples:" + key))
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    w = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)
    return np.einsum("nk,nkj->nj", w, tri[face])


def points_in_boxes(
    points: np.ndarray, pose: np.ndarray, width: float, gripper: GripperModel, inflate: float
) -> np.ndarray:
    """``(N,)`` True where a point (object frame) is inside a finger or the palm of a gripper
    at ``pose`` (``T_object_from_gripper``), each box grown by ``inflate``."""
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    inside = np.zeros(len(points), dtype=bool)
    for centre, half in gripper.boxes(width):
        inside |= np.all(np.abs(local - centre) <= half + inflate, axis=1)
    return inside


def segment_distance(points: np.ndarray, pose: np.ndarray, width: float) -> np.ndarray:
    """Distance of each point to the closing segment between the finger pads."""
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    y = np.clip(local[:, 1], -width / 2, width / 2)
    return np.sqrt(local[:, 0] ** 2 + (local[:, 1] - y) ** 2 + local[:, 2] ** 2)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _horizontal_major(points: np.ndarray) -> np.ndarray:
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    return np.array([vecs[0, -1], vecs[1, -1], 0.0])


@dataclass(frozen=True)
class Authored:
    """An authored grasp and how it was found."""

    grasp: Grasp
    target: np.ndarray
    """The point on the part the grasp was aimed at (object frame)."""
    adjustment: str
    """What had to change from the first guess ("none", "wider by 5 mm", ...)."""


def author_grasp(
    spec: EntrySpec, samples: np.ndarray, gripper: GripperModel = DEFAULT_GRIPPER
) -> Authored:
    """The task-oriented grasp of ``spec``, in the object's mesh frame (see the module doc)."""
    parts = object_parts(spec.key)
    labels = parts.label(samples)
    on_part = labels == spec.part
    if not on_part.any():
        raise GrimError(f"{spec.key}: no surface point is labelled {spec.part!r}")
    part_pts = samples[on_part]
    coords = parts.coordinates(part_pts)
    q = coords[spec.axis]
    lo, hi = np.percentile(q, [1, 99])
    q_at = lo + spec.at * (hi - lo)
    for half in (0.003, 0.006, 0.012):
        slab = np.abs(q - q_at) < half
        if slab.sum() >= 20:
            break
    target = part_pts[slab].mean(axis=0)
    near_target = part_pts[np.linalg.norm(part_pts - target, axis=1) < 0.045]
    origin = np.array([*parts.origin, target[2]])
    radial = target - origin
    radial[2] = 0.0
    radial = _unit(radial) if np.linalg.norm(radial) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])

    if spec.approach == "down":
        a = -up
    elif spec.approach == "radial":
        a = -radial
    elif spec.approach == "major":
        band = part_pts[np.abs(part_pts[:, 2] - target[2]) < 0.01]
        major = _horizontal_major(band)
        a = -major if major @ np.array([1.0, 1.0, 0.0]) > 0 else major
    else:
        raise GrimError(f"{spec.key}: unknown approach {spec.approach!r}")

    # the part's local long axis, in the plane orthogonal to the approach
    flat = near_target - near_target.mean(axis=0)
    flat = flat - np.outer(flat @ a, a)
    _, vecs = np.linalg.eigh(flat.T @ flat)
    long_axis = vecs[:, -1]
    ang = np.radians(parts.angle)
    s_axis = np.array([np.cos(ang), np.sin(ang), 0.0])
    t_axis = np.array([-np.sin(ang), np.cos(ang), 0.0])
    if spec.closing == "across":
        c = np.cross(a, long_axis) if spec.approach == "down" else np.cross(up, a)
    elif spec.closing == "along":
        c = long_axis
    elif spec.closing == "radial":
        c = radial
    elif spec.closing == "tangential":
        c = np.cross(up, radial)
    elif spec.closing == "s_axis":
        c = s_axis
    elif spec.closing == "t_axis":
        c = t_axis
    else:
        raise GrimError(f"{spec.key}: unknown closing {spec.closing!r}")
    c = _unit(c - (c @ a) * a)

    table_z = float(samples[:, 2].min())
    tip = gripper.finger_tip_beyond_centre
    pad_back = gripper.finger_length - tip
    half_breadth = gripper.finger_breadth / 2

    def first_guess(c: np.ndarray) -> tuple[np.ndarray, float] | None:
        b = np.cross(a, c)
        local = np.stack(
            [(part_pts - target) @ a, (part_pts - target) @ c, (part_pts - target) @ b], axis=1
        )
        band = (np.abs(local[:, 2]) < half_breadth) & (np.abs(local[:, 1]) < gripper.max_width)
        near = band & (np.abs(local[:, 0]) < 0.03)
        if near.sum() < 5:
            return None
        a_lo, a_hi = local[near, 0].min(), local[near, 0].max()
        depth = min((a_lo + a_hi) / 2, a_lo + 0.025)
        if spec.approach == "down":  # the finger tips stay 1 mm above the table
            depth = min(depth, (target[2] - table_z) - tip - 0.001)
        pads = band & (local[:, 0] > depth - pad_back) & (local[:, 0] < depth + tip)
        if pads.sum() < 5:
            return None
        c_lo, c_hi = np.percentile(local[pads, 1], [0.5, 99.5])
        centre = target + depth * a + (c_lo + c_hi) / 2 * c
        width = float(c_hi - c_lo) + 2 * WIDTH_MARGIN
        return centre, width

    trials = []
    for rot in (0, 10, -10, 20, -20, 30, -30):
        for widen in (0.0, 0.005, 0.01, 0.015):
            for back in (0.0, 0.004, 0.008, 0.012, 0.016, 0.02):
                trials.append((abs(rot) / 10 + widen / 0.005 + back / 0.004, rot, widen, back))
    trials.sort()
    for _, rot, widen, back in trials:
        th = np.radians(rot)
        c_r = _unit(np.cos(th) * c + np.sin(th) * np.cross(a, c))
        guess = first_guess(c_r)
        if guess is None:
            continue
        centre, width = guess
        width += widen
        if width > gripper.max_width:
            continue
        centre = centre - back * a
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2] = a, c_r, np.cross(a, c_r)
        pose[:3, 3] = centre
        if points_in_boxes(samples, pose, width, gripper, SAFETY).any():
            continue
        if segment_distance(part_pts, pose, width).min() > 0.004:
            continue
        note = ", ".join(
            x
            for x in (
                f"turned {rot:+d} deg" if rot else "",
                f"wider by {widen * 1000:.0f} mm" if widen else "",
                f"backed off {back * 1000:.0f} mm" if back else "",
            )
            if x
        )
        return Authored(Grasp(pose, width), target, note or "none")
    raise GrimError(
        f"{spec.key} / {spec.task}: no collision-free grasp on the {spec.part} "
        f"(approach {spec.approach}, closing {spec.closing}, at {spec.at})"
    )


# ---- capture ----------------------------------------------------------------------------------


def cameras_around(
    spec: EntrySpec, rng: np.random.Generator, centre: np.ndarray, extent: float, views: int
) -> list[np.ndarray]:
    """``views`` cameras all around the object (a complete entry): evenly spread azimuths from
    a seeded start, jittered, alternating low (25-42 deg) and high (50-68 deg) elevations, so
    that every side and the top are seen (never the underside on the table)."""
    start = rng.uniform(0.0, 360.0)
    step = 360.0 / views
    cameras = []
    for k in range(views):
        az = start + step * k + rng.uniform(-0.25, 0.25) * step
        el = rng.uniform(25.0, 42.0) if k % 2 == 0 else rng.uniform(50.0, 68.0)
        dist = max(0.38, 2.1 * extent) * rng.uniform(0.95, 1.08)
        cameras.append(sr.orbit_camera(centre, dist, az, el))
    return cameras


def cameras_one_side(
    spec: EntrySpec, rng: np.random.Generator, centre: np.ndarray, extent: float, views: int
) -> list[np.ndarray]:
    """The old partial entries' cameras: ``views`` frames at 120-degree steps (for 3 views:
    one side-ish sweep at 40-62 deg elevation, as the first shipped memory had)."""
    start = rng.uniform(0.0, 360.0)
    cameras = []
    for k in range(views):
        az = start + 120.0 * k + rng.uniform(-15.0, 15.0)
        el = rng.uniform(40.0, 62.0)
        dist = max(0.38, 2.1 * extent) * rng.uniform(0.95, 1.08)
        cameras.append(sr.orbit_camera(centre, dist, az, el))
    return cameras


def capture_cloud(
    spec: EntrySpec, views: int = VIEWS, partial: bool = False
) -> tuple[sr.Capture, np.ndarray, np.ndarray, np.ndarray]:
    """Sensor frames of the object alone on the table and its fused, thinned cloud:
    ``(capture, T_world_from_object, points_object (N,3), colors (N,3))``. ``partial`` places
    the cameras as the first shipped memory did (:func:`cameras_one_side`), else all around
    (:func:`cameras_around`)."""
    rng = np.random.default_rng(seed_of("capture:" + entry_id(spec)))
    asset = sr.load_object(spec.key)
    T_world_from_object = sr.rigid(0.0, (0.0, 0.0, -float(asset.vertices[:, 2].min())))
    lo, hi = asset.vertices.min(axis=0), asset.vertices.max(axis=0)
    centre = T_world_from_object[:3, :3] @ ((lo + hi) / 2) + T_world_from_object[:3, 3]
    extent = float(np.linalg.norm(hi - lo))
    place = cameras_one_side if partial else cameras_around
    cameras = place(spec, rng, centre, extent, views)
    table = sr.Table(centre=(float(centre[0]), float(centre[1])))
    cap = sr.capture([sr.Instance(asset, T_world_from_object)], cameras, rng, table=table)
    pts = cap.points_world
    keep = budget_indices(pts, N_POINTS, voxel=VOXEL, rng=rng)  # as the studio's Teach tab
    T_object_from_world = np.linalg.inv(T_world_from_object)
    pts_obj = pts[keep] @ T_object_from_world[:3, :3].T + T_object_from_world[:3, 3]
    return cap, T_world_from_object, pts_obj, cap.colors[keep]


def build_entry(
    spec: EntrySpec, backbone, text_encoder, views: int = VIEWS, partial: bool = False
) -> tuple[MemoryEntry, Authored]:
    """One memory entry from its spec (deterministic)."""
    cap, T_world_from_object, pts, cols = capture_cloud(spec, views, partial)
    points_world = pts @ T_world_from_object[:3, :3].T + T_world_from_object[:3, 3]
    lifted = lift_features(points_world, cap.views, backbone)
    normals = estimate_normals(pts)
    cloud = FeatureCloud(
        points=pts,
        colors=cols,
        normals=normals,
        features=lifted.features,
        feature_model=lifted.feature_model,
        feature_filled=lifted.filled,
    )
    authored = author_grasp(spec, surface_samples(spec.key))
    g = authored.grasp
    # the shipped (partial, noisy) cloud must agree with the grasp as well
    if points_in_boxes(
        cloud.points.astype(np.float64), g.pose, g.width, DEFAULT_GRIPPER, 0.0
    ).any():
        raise GrimError(f"{entry_id(spec)}: the gripper collides with the captured cloud")
    embedding = entry_task_embedding(spec.task, spec.object_name, text_encoder)
    entry = MemoryEntry(
        id=entry_id(spec),
        object_name=spec.object_name,
        task=spec.task,
        cloud=cloud,
        grasp=g,
        source="expert_demo",
        created=CREATED,
        provenance=(
            f"{spec.rationale}. Grasp on the {spec.part} (grim.parts labels of {spec.key}), "
            f"authored by examples/build_default_memory.py; cloud fused from {views} rendered "
            f"depth-camera views {'from one side' if partial else 'all around the object'}. "
            f"{PROCEDURAL_CREDIT if is_procedural(spec.key) else YCB_CREDIT}"
        ),
        task_embedding=embedding,
        text_model=text_encoder.id,
    )
    return entry, authored


def build(
    out: Path,
    only: list[str] | None = None,
    log=print,
    views: int = VIEWS,
    partial: bool = False,
) -> list[MemoryEntry]:
    """Build the memory into ``out`` (replaced when complete); returns the entries."""
    specs = [s for s in MEMORY if not only or entry_id(s) in only]
    backbone = get_backbone(BACKBONE)
    text_encoder = get_text_encoder(TEXT_MODEL)
    entries = []
    for spec in specs:
        t0 = time.perf_counter()
        entry, authored = build_entry(spec, backbone, text_encoder, views, partial)
        entries.append(entry)
        log(
            f"{entry.id:34s} {spec.part:8s} width {entry.grasp.width * 1000:4.0f} mm  "
            f"{len(entry.cloud)} pts  seen {1 - entry.cloud.feature_filled.mean():.0%}  "
            f"adjust: {authored.adjustment}  ({time.perf_counter() - t0:.1f} s)"
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=out.name + ".building-", dir=out.parent))
    try:
        store = MemoryStore(staging / "store", create=True)
        store.add_many(entries)
        problems = store.verify()
        if problems:
            raise GrimError("the new store does not verify: " + "; ".join(problems))
        old = out.with_name(out.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        if out.exists():
            out.rename(old)
        (staging / "store").rename(out)
        if old.exists():
            shutil.rmtree(old)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return entries


def store_size(root: Path) -> int:
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "memory_store"
    )
    parser.add_argument("--only", nargs="*", default=None, help="entry ids (default: all)")
    parser.add_argument(
        "--views", type=int, default=VIEWS, help=f"camera frames per entry (default {VIEWS})"
    )
    parser.add_argument(
        "--partial",
        action="store_true",
        help="place the cameras on one side, as the first shipped memory did (with --views 3)",
    )
    args = parser.parse_args()
    if args.views < 1:
        parser.error("--views must be at least 1")
    ids = {entry_id(s) for s in MEMORY}
    for name in args.only or []:
        if name not in ids:
            parser.error(f"unknown entry {name!r}; entries: {', '.join(sorted(ids))}")
    t0 = time.perf_counter()
    entries = build(args.out, args.only, views=args.views, partial=args.partial)
    cats = {s.category for s in MEMORY if s.object_name in {e.object_name for e in entries}}
    print(
        f"{len(entries)} entries, {len({e.task for e in entries})} tasks, {len(cats)} categories "
        f"-> {args.out} ({store_size(args.out) / 1e6:.1f} MB) in {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    sys.exit(main())
