"""Make the README gallery: every example scene x suggested task, run through GRIM and drawn.

    python examples/make_gallery.py [--out docs]

For each scene of ``examples/scenes/`` and each of its suggested tasks, the target object is cut
out of the RGB-D frame with the scene's mask, featurized from that frame (once per scene), and
passed to :class:`grim.pipeline.Grim` with the shipped memory and the camera as the sampler's
viewpoint. The part of the object the chosen grasp lands on comes from :mod:`grim.parts`: the
grasp centre is mapped into the object's mesh frame with the scene's known object pose
(``scene.json``). It is right when ``scene.json`` lists that part for the task.

Writes ``<out>/gallery/<scene>__<task>.jpg`` (left: the camera image with the chosen grasp in
green and the transferred memory grasp ``G_S`` in orange; right: the retrieved memory entry's
cloud with its demonstrated grasp in blue), ``<out>/gallery.json`` (every number) and
``<out>/gallery.md`` (the table, the share that is right, the pictures; image links relative to
the repository root, as the fragment is merged into ``README.md``). Everything is drawn headless
with :mod:`scene_renderer`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import scene_renderer as sr
from quickstart import ROOT, SCENES
from ycb_catalog import SCENES as SCENE_SPECS
from ycb_catalog import YCB_CREDIT

from grim.features import DEFAULT_BACKBONE, DEFAULT_TEXT_ENCODER
from grim.features.backbones import get_backbone
from grim.features.lifting import featurize_cloud
from grim.features.text import get_text_encoder
from grim.gripper import DEFAULT_GRIPPER
from grim.io import SceneFrame, load_scene_folder
from grim.memory import MemoryStore
from grim.parts import part_of_point
from grim.pipeline import Grim, Prediction
from grim.types import Grasp, MemoryEntry

GREEN = (0.15, 0.85, 0.25)
ORANGE = (1.0, 0.55, 0.1)
BLUE = (0.2, 0.45, 1.0)
PANEL = (400, 300)


# ---- drawing ----------------------------------------------------------------------------------


def _gripper_layer(
    grasp: Grasp, T_cam_from_frame: np.ndarray, K: np.ndarray, size: tuple[int, int], colour
) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb (H, W, 3) float, depth (H, W), inf where empty)`` of a shaded gripper mesh."""
    mesh = DEFAULT_GRIPPER.mesh(grasp.width)
    T = T_cam_from_frame @ grasp.pose
    v = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    faces = np.asarray(mesh.faces)
    ras = sr.rasterize(v, faces, K, size[0], size[1])
    n = np.asarray(mesh.face_normals) @ T[:3, :3].T
    hit = ras.face >= 0
    shade = np.zeros(ras.face.shape)
    shade[hit] = 0.35 + 0.65 * np.abs(n[ras.face[hit], 2])
    rgb = shade[..., None] * np.asarray(colour)[None, None, :]
    return rgb, ras.depth


def _composite(image: np.ndarray, depth: np.ndarray, layers: list, alpha: list[float]) -> None:
    """Draw gripper layers over ``image`` (uint8, in place) where they are nearer than
    ``depth`` (0 = unknown: drawn)."""
    scene_depth = np.where(depth > 0, depth, np.inf)
    for (rgb, d), a in zip(layers, alpha, strict=True):
        front = d < scene_depth + 0.005
        mix = (1 - a) * image[front].astype(np.float64) + a * 255.0 * rgb[front]
        image[front] = np.clip(mix, 0, 255).astype(np.uint8)


def scene_panel(scene: SceneFrame, pred: Prediction) -> np.ndarray:
    """The camera image with the chosen grasp (green) and ``G_S`` (orange)."""
    view = scene.view
    image = view.color.copy()
    T_cam = np.linalg.inv(view.T_world_from_camera)
    h, w = view.shape
    layers = [
        _gripper_layer(pred.transferred, T_cam, view.K, (w, h), ORANGE),
        _gripper_layer(pred.chosen, T_cam, view.K, (w, h), GREEN),
    ]
    _composite(image, view.depth, layers, [0.55, 0.9])
    # crop around the target (and both grippers) and resize to the panel
    mask = scene.mask == scene.target_object["mask_id"]
    for _, d in layers:
        mask |= np.isfinite(d)
    rows, cols = np.nonzero(mask)
    cy, cx = (rows.min() + rows.max()) / 2, (cols.min() + cols.max()) / 2
    half = max(rows.max() - rows.min(), (cols.max() - cols.min()) * 0.75) / 2 + 25
    half = min(half, h / 2)
    y0 = int(np.clip(cy - half, 0, h - 2 * half))
    x0 = int(np.clip(cx - half * 4 / 3, 0, w - 2 * half * 4 / 3))
    crop = image[y0 : y0 + int(2 * half), x0 : x0 + int(2 * half * 4 / 3)]
    return cv2.resize(crop, PANEL, interpolation=cv2.INTER_AREA)


def entry_panel(entry: MemoryEntry) -> np.ndarray:
    """The memory entry's cloud (point splats, its own colours) with its grasp (blue)."""
    w, h = PANEL
    pts = entry.cloud.points.astype(np.float64)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    K = sr.intrinsics(w, h, f=1.1 * h)
    T_world_from_camera = sr.orbit_camera(centre, 1.2 * extent + 0.04, -60.0, 45.0)
    T_cam = np.linalg.inv(T_world_from_camera)
    p = pts @ T_cam[:3, :3].T + T_cam[:3, 3]
    u = np.round(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(int)
    cols = (
        entry.cloud.colors
        if entry.cloud.colors is not None
        else np.full((len(pts), 3), 180, dtype=np.uint8)
    )
    image = np.full((h, w, 3), 245, dtype=np.uint8)
    depth = np.zeros((h, w))
    r = 2
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    uu = (u[:, None] + du.ravel()).ravel()
    vv = (v[:, None] + dv.ravel()).ravel()
    src = np.repeat(np.arange(len(pts)), du.size)
    ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv, src = uu[ok], vv[ok], src[ok]
    pix = vv * w + uu
    order = np.lexsort((p[src, 2], pix))
    first = np.r_[True, pix[order][1:] != pix[order][:-1]]
    win = order[first]
    image.reshape(-1, 3)[pix[win]] = cols[src[win]]
    depth.reshape(-1)[pix[win]] = p[src[win], 2]
    _composite(image, depth, [_gripper_layer(entry.grasp, T_cam, K, (w, h), BLUE)], [0.9])
    return image


def caption(width: int, lines: list[str], ok: bool) -> np.ndarray:
    bar = np.full((22 * len(lines) + 8, width, 3), 255, dtype=np.uint8)
    for i, line in enumerate(lines):
        colour = (0, 0, 0) if i else ((20, 130, 40) if ok else (190, 30, 30))
        cv2.putText(
            bar, line, (8, 20 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA
        )
    return bar


# ---- the gallery ------------------------------------------------------------------------------


def object_part(scene: SceneFrame, grasp: Grasp) -> str:
    """The part of the scene's target object under the grasp centre."""
    obj = scene.target_object
    T_object_from_world = np.linalg.inv(np.asarray(obj["T_world_from_object"]))
    centre = T_object_from_world[:3, :3] @ grasp.pose[:3, 3] + T_object_from_world[:3, 3]
    return str(part_of_point(obj["key"], centre)[0])


def run(out: Path, memory: Path, log=print) -> list[dict]:
    """Run every scene x task, write the pictures; returns one record per row."""
    store = MemoryStore(memory, create=False)
    backbone = get_backbone(DEFAULT_BACKBONE)
    grim = Grim(store, backbone=backbone, text_encoder=get_text_encoder(DEFAULT_TEXT_ENCODER))
    (out / "gallery").mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in SCENE_SPECS:
        scene = load_scene_folder(SCENES / spec.name)
        cloud = featurize_cloud(scene.target, backbone, views=[scene.view])
        target = scene.target_object
        for task in scene.meta["tasks"]:
            pred = grim.predict(cloud, task["task"], viewpoint=scene.viewpoint)
            part = object_part(scene, pred.chosen)
            part_gs = object_part(scene, pred.transferred)
            right = part in task["correct_parts"]
            hit = pred.retrieval.best
            row = {
                "scene": spec.name,
                "object": target["name"],
                "category_in_memory": target["category_in_memory"],
                "task": task["task"],
                "correct_parts": task["correct_parts"],
                "retrieved": pred.retrieved_id,
                "retrieved_object": pred.entry.object_name,
                "retrieved_task": pred.entry.task,
                "similarity": round(hit.joint, 4),
                "chosen_from": pred.chosen_from,
                "part": part,
                "right": right,
                "part_transferred": part_gs,
                "right_transferred": part_gs in task["correct_parts"],
                "width_mm": round(pred.chosen.width * 1000, 1),
                "seconds": round(pred.timings_ms["total"] / 1000, 1),
                "image": f"gallery/{spec.name}__{task['task'].replace(' ', '_')}.jpg",
            }
            rows.append(row)
            left, right_img = scene_panel(scene, pred), entry_panel(pred.entry)
            pic = np.hstack([left, np.full((PANEL[1], 6, 3), 255, np.uint8), right_img])
            lines = [
                f"{task['task']} / {target['name']}: grasp on the {part} "
                f"({'right' if right else 'wrong'}; right: {', '.join(task['correct_parts'])})",
                f"retrieved {pred.retrieved_id} ({pred.entry.task} on a {pred.entry.object_name})"
                f"; G_S on the {part_gs}",
            ]
            pic = np.vstack([caption(pic.shape[1], lines, right), pic])
            cv2.imwrite(
                str(out / row["image"]),
                cv2.cvtColor(pic, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, 85],
            )
            log(
                f"{spec.name:22s} {task['task']:9s} -> {pred.retrieved_id:34s} "
                f"{part:8s} {'right' if right else 'WRONG'} (G_S: {part_gs})"
            )
    return rows


def markdown(rows: list[dict], n_entries: int, link_base: str = "") -> str:
    """The gallery fragment; image links are ``link_base + row["image"]``."""
    n_right = sum(r["right"] for r in rows)
    n_gs = sum(r["right_transferred"] for r in rows)
    held = [r for r in rows if not r["category_in_memory"]]
    lines = [
        "<!-- generated by examples/make_gallery.py; image links are relative to the "
        "repository root, for README.md -->",
        "## Gallery: GRIM on the example scenes",
        "",
        f"Every example scene (`examples/scenes/`) x suggested task, answered by GRIM with the "
        f"shipped memory ({n_entries} entries). *Part* is where the chosen grasp lands on the "
        "target, from the part labels of `grim.parts` (the grasp centre mapped into the "
        "object's mesh frame with the scene's known object pose); *right* means `scene.json` "
        "lists that part for the task. *G_S* is the memory grasp transferred by the alignment, "
        "before the re-ranking picks a candidate grasp near it.",
        "",
        f"**The chosen grasp is on the right part in {n_right} of {len(rows)} cases "
        f"({n_right / len(rows):.0%}); the transferred grasp G_S in {n_gs} of {len(rows)} "
        f"({n_gs / len(rows):.0%}).** On targets whose category is not in the memory "
        f"(held out): {sum(r['right'] for r in held)} of {len(held)}.",
        "",
        "| scene | object | task | retrieved entry | part (chosen grasp) | right? | part (G_S) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        obj = r["object"] + ("" if r["category_in_memory"] else " (held out)")
        lines.append(
            f"| `{r['scene']}` | {obj} | {r['task']} | `{r['retrieved']}` | {r['part']} | "
            f"{'yes' if r['right'] else 'no'} (right: {', '.join(r['correct_parts'])}) | "
            f"{r['part_transferred']} |"
        )
    lines += [
        "",
        "Pictures: left, the camera image with the chosen grasp (green) and G_S (orange); "
        "right, the retrieved memory entry's cloud with its demonstrated grasp (blue).",
        "",
    ]
    for r in rows:
        lines += [f"![{r['scene']} / {r['task']}]({link_base}{r['image']})", ""]
    lines += [
        "Generated by `python examples/make_gallery.py` (headless). " + YCB_CREDIT,
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--memory", type=Path, default=ROOT / "memory_store")
    args = parser.parse_args()
    rows = run(args.out, args.memory)
    n_entries = len(MemoryStore(args.memory, create=False))
    (args.out / "gallery.json").write_text(json.dumps(rows, indent=2) + "\n")
    try:  # links from the repository root (the fragment goes into README.md)
        link_base = args.out.resolve().relative_to(ROOT).as_posix() + "/"
    except ValueError:
        link_base = ""
    (args.out / "gallery.md").write_text(markdown(rows, n_entries, link_base))
    n_right = sum(r["right"] for r in rows)
    print(f"right part: {n_right}/{len(rows)} = {n_right / len(rows):.0%} -> {args.out}/gallery.md")


if __name__ == "__main__":
    main()
