"""Render every YCB object of :mod:`grim.parts` coloured by its part labels, to check the rules.

    python examples/render_part_labels.py [--out docs/parts]

Writes one picture per object (a top view and two oblique views, a legend of its parts), so that
a person can look at each labelling.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scene_renderer as sr  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from grim.parts import object_keys, object_parts  # noqa: E402

LABEL_COLOURS = [
    (0.90, 0.30, 0.20),
    (0.20, 0.55, 0.90),
    (0.25, 0.75, 0.30),
    (0.95, 0.75, 0.10),
    (0.65, 0.35, 0.80),
    (0.10, 0.80, 0.80),
]


def labelled_views(key: str, size: int = 320) -> tuple[list[np.ndarray], dict[str, tuple]]:
    """Three renders of ``key`` with every vertex coloured by its part."""
    asset = sr.load_object(key)
    spec = object_parts(key)
    names = spec.parts
    colour_of = {n: LABEL_COLOURS[i % len(LABEL_COLOURS)] for i, n in enumerate(names)}
    vertex_parts = spec.label(asset.vertices)
    colours = np.array([colour_of[p] for p in vertex_parts])
    painted = sr.ObjectAsset(
        asset.key, asset.vertices, asset.faces, asset.vertex_normals, asset.face_parts, colours
    )
    centre = (asset.vertices.min(axis=0) + asset.vertices.max(axis=0)) / 2
    extent = float(np.linalg.norm(asset.vertices.max(axis=0) - asset.vertices.min(axis=0)))
    K = sr.intrinsics(size, size, f=size * 1.1)
    dist = 1.3 * extent
    cams = [
        sr.look_at(centre + np.array([0.0, -1e-3, dist]), centre),
        sr.orbit_camera(centre, dist, -60.0, 40.0),
        sr.orbit_camera(centre, dist, 120.0, 40.0),
    ]
    table = sr.Table(centre=(float(centre[0]), float(centre[1])), colour=(0.9, 0.9, 0.9))
    light = sr.Light(direction=(0.2, -0.1, -1.0), shadow=0.0)
    images = []
    for T in cams:
        frame = sr.render(size, size, K, T, [sr.Instance(painted, np.eye(4))], table, light)
        img = frame.color.copy()
        img[frame.mask == 0] = 255
        images.append(img)
    return images, colour_of


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/parts"))
    parser.add_argument("--keys", nargs="*", default=None, help="YCB keys (default: all)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    keys = args.keys or list(object_keys())
    cols = 3
    for key in keys:
        images, colour_of = labelled_views(key)
        handles = [Patch(color=c, label=n) for n, c in colour_of.items()]
        fig, axes = plt.subplots(1, cols, figsize=(3 * cols, 3.2))
        for ax, img, title in zip(axes, images, ["top", "oblique", "other side"], strict=True):
            ax.imshow(img)
            ax.set_axis_off()
            ax.set_title(f"{key} ({title})", fontsize=9)
        axes[0].legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.8)
        fig.tight_layout()
        fig.savefig(args.out / f"{key}.png", dpi=80)
        plt.close(fig)
        print(f"{key}: parts {', '.join(colour_of)} -> {args.out / (key + '.png')}")


if __name__ == "__main__":
    main()
