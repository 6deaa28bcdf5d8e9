"""Builds a small TaskGrasp dataset folder in the exact official layout, from real clouds.

Objects: the real TaskGrasp scan ``018_mug`` (its fused cloud and its 25 annotated grasps) and
the real TaskGrasp demo objects pan / spatula / tongs (their fused clouds, 25 of their sampled
grasps made object-centred exactly as the official ``grasps/<id>/grasp.npy`` are: the mean of the
cloud subtracted from the translation). They are filed under real TaskGrasp object ids so that the
real ``misc.pkl`` maps them to their WordNet classes.

Labels are hand-made in the official grammar: for each accepted object-task pair one grasp is the
"reference" and the grasps whose centres lie nearest to it are the positives (label ``1``); the
others get the negative labels ``-1``, ``0`` and ``-2`` in turn. One pair is rejected by stage 1
(``Weak False``) and appears in the split files as 25 ``-1`` lines, as ``get_task1_hits`` writes.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grim.eval.taskgrasp import format_grasp_line, format_task1_line

N_GRASPS = 25
N_POSITIVE = 8

# TaskGrasp id -> (source, task -> reference grasp id); source None = the real 018_mug scan.
OBJECTS: dict[str, tuple[str | None, dict[str, int]]] = {
    "018_mug": (None, {"drink": 3, "pour": 17, "handover": 9}),
    "003_pan": ("pan", {"pour": 2, "handover": 20}),
    "064_spatula": ("spatula", {"flip": 4, "handover": 21}),
    "081_tongs": ("tongs", {"pick up": 6, "handover": 15}),
}
REJECTED = ("081_tongs", "pour")  # stage 1 says "Weak False": all 25 grasps negative


@dataclass(frozen=True)
class Tree:
    """The folder and what was written into it.

    Attributes:
        root: the dataset folder.
        clouds: object id -> ``(N, 6)`` object-centred cloud (xyz + rgb) as written.
        grasps: object id -> ``(25, 4, 4)`` object-centred grasps, by grasp id.
        references: ``(object id, task) -> reference grasp id`` of every accepted pair.
        positives: ``(object id, task) -> (25,) bool`` labels of every accepted pair.
    """

    root: Path
    clouds: dict[str, np.ndarray]
    grasps: dict[str, np.ndarray]
    references: dict[tuple[str, str], int]
    positives: dict[tuple[str, str], np.ndarray]


def _object_source(
    data: Path, obj: str, source: str | None, keep: int | None, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``(cloud in the fused frame (N, 6), 25 grasps object-centred (25, 4, 4))``; the cloud
    is subsampled to ``keep`` points first (the mug's official grasps stay as shipped: the
    subsample's mean moves by well under a millimetre)."""
    tg = data / "taskgrasp"
    if source is None:
        scan = tg / "scans" / obj
        pc = _subsample(np.load(scan / "fused_pc_clean.npy", allow_pickle=False), keep, rng)
        grasps = np.stack(
            [
                np.load(scan / "grasps" / str(i) / "grasp.npy", allow_pickle=False)
                for i in range(N_GRASPS)
            ]
        )
        return pc, grasps
    pc = _subsample(
        np.load(tg / "demo_objects" / source / "fused_pc.npy", allow_pickle=False), keep, rng
    )
    fused = np.load(tg / "demo_objects" / source / "fused_grasps.npy", allow_pickle=False)
    pick = np.linspace(0, len(fused) - 1, N_GRASPS).round().astype(int)
    grasps = fused[pick].copy()
    grasps[:, :3, 3] -= pc[:, :3].mean(axis=0)  # object-centred, as the official grasp.npy
    return pc, grasps


def _subsample(pc: np.ndarray, keep: int | None, rng: np.random.Generator) -> np.ndarray:
    if keep is None or len(pc) <= keep:
        return pc
    return pc[np.sort(rng.choice(len(pc), keep, replace=False))]


def build_tree(data: Path, root: Path, max_points: int | None = 6000) -> Tree:
    """Write the dataset under ``root`` (created) from the real data folder ``data``.

    ``max_points`` subsamples each cloud (seeded) to keep tests fast; ``None`` keeps all.
    """
    rng = np.random.default_rng(7)
    root.mkdir(parents=True, exist_ok=True)
    shutil.copy(data / "taskgrasp" / "misc.pkl", root / "misc.pkl")
    clouds, grasps_out, refs, positives = {}, {}, {}, {}
    task1: list[str] = []
    lines: list[str] = []
    for obj, (source, tasks) in OBJECTS.items():
        pc, grasps = _object_source(data, obj, source, max_points, rng)
        scan = root / "scans" / obj
        scan.mkdir(parents=True)
        np.save(scan / "fused_pc_clean.npy", pc)
        for i, g in enumerate(grasps):
            (scan / "grasps" / str(i)).mkdir(parents=True)
            np.save(scan / "grasps" / str(i) / "grasp.npy", g)
        clouds[obj] = pc.copy()
        clouds[obj][:, :3] -= pc[:, :3].mean(axis=0)
        grasps_out[obj] = grasps
        centres = grasps[:, :3, 3]
        for k, (task, ref) in enumerate(tasks.items()):
            near = np.argsort(np.linalg.norm(centres - centres[ref], axis=1), kind="stable")
            pos = np.zeros(N_GRASPS, dtype=bool)
            pos[near[:N_POSITIVE]] = True
            refs[(obj, task)] = ref
            positives[(obj, task)] = pos
            task1.append(format_task1_line(obj, task, "True" if k % 2 == 0 else "Weak True"))
            negatives = (-1, 0, -2)
            for gid in range(N_GRASPS):
                label = 1 if pos[gid] else negatives[gid % 3]
                lines.append(format_grasp_line(obj, gid, task, label))
    obj, task = REJECTED
    task1.append(format_task1_line(obj, task, "Weak False"))
    task1.append(format_task1_line("003_pan", "drink", "False"))
    rejected_lines = [format_grasp_line(obj, gid, task, -1) for gid in range(N_GRASPS)]
    (root / "task1_results.txt").write_text("\n".join(task1) + "\n")
    (root / "task2_results.txt").write_text("\n".join(lines) + "\n")
    all_lines = lines + rejected_lines
    _write_splits(root, all_lines, data)
    return Tree(root, clouds, grasps_out, refs, positives)


def _write_splits(root: Path, lines: list[str], data: Path) -> None:
    """Fold 0 of each mode: ``i`` tests the tongs and the mug instances, ``o`` the coffee-mug
    and tongs classes, ``t`` the tasks handover and pour; the rest is train (no val lines)."""

    def obj_of(line: str) -> str:
        return line.split("-")[0]

    def task_of(line: str) -> str:
        return line.split(":")[0].split("-")[2]

    tests = {
        "i": lambda ln: obj_of(ln) in {"081_tongs", "018_mug"},
        "o": lambda ln: obj_of(ln) in {"018_mug", "081_tongs"},  # coffee_mug.n.01, tongs.n.01
        "t": lambda ln: task_of(ln) in {"handover", "pour"},
    }
    for mode, is_test in tests.items():
        d = root / "splits_final" / mode / "0"
        d.mkdir(parents=True)
        test = [ln for ln in lines if is_test(ln)]
        train = [ln for ln in lines if not is_test(ln)]
        (d / "test_split.txt").write_text("".join(ln + "\n" for ln in test))
        (d / "train_split.txt").write_text("".join(ln + "\n" for ln in train))
        (d / "val_split.txt").write_text("")


# Plain class names the memory entries use (free text, as a person would type them).
OBJECT_NAMES = {
    "018_mug": "coffee mug",
    "003_pan": "frying pan",
    "064_spatula": "spatula",
    "081_tongs": "tongs",
}


def build_memory(
    tree: Tree,
    store_dir: Path,
    backbone: object,
    text_encoder: object,
    *,
    n_points: int = 1500,
    n_virtual_views: int = 3,
    image_size: int = 224,
) -> list[str]:
    """A real memory store holding, for every accepted pair of the tree, the object's cloud (a
    different subsample than the scan's, featurized from rendered views by ``backbone``), the
    pair's reference grasp, the task (embedded by ``text_encoder``) and the object's plain name.
    Returns the entry ids."""
    from grim.features import featurize_cloud
    from grim.memory import MemoryStore
    from grim.types import FeatureCloud, Grasp, MemoryEntry

    rng = np.random.default_rng(11)
    store = MemoryStore(store_dir, create=True)
    entries = []
    for obj in OBJECTS:
        pc = tree.clouds[obj]
        pick = np.sort(rng.choice(len(pc), min(n_points, len(pc)), replace=False))
        cloud = FeatureCloud(points=pc[pick, :3], colors=pc[pick, 3:])
        cloud = featurize_cloud(
            cloud, backbone, n_virtual_views=n_virtual_views, image_size=image_size
        )
        for task in OBJECTS[obj][1]:
            ref = tree.references[(obj, task)]
            entries.append(
                MemoryEntry(
                    id=f"{obj.replace('_', '-')}-{task.replace(' ', '-')}",
                    object_name=OBJECT_NAMES[obj],
                    task=task,
                    cloud=cloud,
                    grasp=Grasp(tree.grasps[obj][ref]),
                    source="import",
                    provenance="test fixture: a TaskGrasp object and its hand-made reference grasp",
                    task_embedding=text_encoder.encode([task])[0],
                    text_model=str(text_encoder.id),
                )
            )
    store.add_many(entries)
    return [e.id for e in entries]


@dataclass(frozen=True)
class World:
    """A tree and a memory built from it, shared by the evaluation tests of one session.

    Attributes:
        tree: the official-layout TaskGrasp folder.
        memory: the memory store folder (:func:`build_memory`).
        views: rendered views per cloud used for the memory (pass the same to the scorer).
        image_size: their side in pixels.
    """

    tree: Tree
    memory: Path
    views: int = 3
    image_size: int = 224


@functools.lru_cache(maxsize=2)
def eval_world(data: Path) -> World:
    """Build (once per test process) a tree with 3000-point clouds and its memory, featurized
    by the process-wide default models of :mod:`grim.eval.scorers` (so scorers running in this
    process reuse them). The folder is removed when the process exits."""
    from grim.eval.scorers import shared_backbone, shared_text_encoder

    root = Path(tempfile.mkdtemp(prefix="grim-eval-world-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    tree = build_tree(data, root / "taskgrasp", max_points=3000)
    world = World(tree=tree, memory=root / "memory")
    build_memory(
        tree,
        world.memory,
        shared_backbone("efficientnet-lite0"),
        shared_text_encoder("minilm"),
        n_virtual_views=world.views,
        image_size=world.image_size,
    )
    return world
