"""One real RGB-D frame in: what finding the target and featurizing it from the frame's own image
cost, beside the virtual-view path the CLI used for a bare cloud. Baselines in the same run.

For each real frame folder (read with :func:`grim.io.load_scene_folder`):

* ``select_target`` -- :func:`grim.segmentation.select_target` (no mask: plane removal +
  clusters with the camera as viewpoint, the largest object);
* ``real image`` -- ``featurize_cloud(target, backbone, views=[frame.view])``, what
  :meth:`grim.pipeline.Grim.predict_frame` does;
* ``virtual N`` -- ``featurize_cloud(target, backbone, n_virtual_views=N)``: the baseline,
  N views rendered from the cloud (N = 6 is ``GrimConfig.n_virtual_views``).

Warm backbone (loaded and run once before timing); each time is the median of ``--repeats``
runs. ``filled`` is the share of target points no view saw (their feature is copied from the
nearest seen point). Writes ``docs/benchmarks/frame.md`` unless ``--no-write``.

Usage: ``python benchmarks/bench_frame.py [--repeats 3] [--frames mug_1,spat_1,018_mug/0]``.
Needs ``../shared/data``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim.features import DEFAULT_BACKBONE, featurize_cloud, get_backbone  # noqa: E402
from grim.io import SceneFrame, load_scene_folder  # noqa: E402
from grim.segmentation import select_target  # noqa: E402

DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))
DOC = ROOT / "docs" / "benchmarks" / "frame.md"
REALSENSE_K = np.array([608.2, 607.8, 326.2, 244.8])
"""fx, fy, cx, cy fitted for the RealSense captures (the data README; benchmarks/real_views)."""
FRAMES = ("mug_1", "spat_1", "018_mug/0")
VIRTUAL = (6, 3)


def load_frame(name: str) -> SceneFrame:
    """``mug_1`` / ``pan_1`` / ``spat_1`` (RealSense) or ``018_mug/<view>`` (TaskGrasp)."""
    if name.startswith("018_mug/"):
        view = int(name.split("/")[1])
        return load_scene_folder(DATA / "taskgrasp" / "scans" / "018_mug", view=view)
    return load_scene_folder(DATA / "realsense" / name, intrinsics=REALSENSE_K)


def median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Median wall time of ``repeats`` calls (ms) and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), out


def measure(name: str, backbone: Any, repeats: int) -> dict[str, Any]:
    frame = load_frame(name)
    t_sel, choice = median_ms(lambda: select_target(frame), repeats)
    target = frame.cloud.subset(choice.indices)
    row: dict[str, Any] = {
        "frame": name,
        "frame_points": len(frame.cloud),
        "target_points": len(target),
        "select_target_ms": t_sel,
    }
    t, lifted = median_ms(lambda: featurize_cloud(target, backbone, views=[frame.view]), repeats)
    row["real_ms"], row["real_filled"] = t, float(np.mean(lifted.feature_filled))
    for n in VIRTUAL:
        t, lifted = median_ms(
            lambda n=n: featurize_cloud(target, backbone, n_virtual_views=n), repeats
        )
        row[f"virtual{n}_ms"], row[f"virtual{n}_filled"] = t, float(np.mean(lifted.feature_filled))
    return row


def table(rows: Sequence[dict[str, Any]]) -> str:
    head = ["frame", "points (frame / target)", "select_target", "real image"]
    head += [f"virtual {n} (baseline)" for n in VIRTUAL]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            f"`{r['frame']}`",
            f"{r['frame_points']:,} / {r['target_points']:,}",
            f"{r['select_target_ms'] / 1e3:.2f} s",
            f"{r['real_ms'] / 1e3:.2f} s (filled {100 * r['real_filled']:.0f} %)",
        ]
        for n in VIRTUAL:
            ms, filled = r[f"virtual{n}_ms"], r[f"virtual{n}_filled"]
            cells.append(f"{ms / 1e3:.2f} s (filled {100 * filled:.0f} %)")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def document(
    rows: Sequence[dict[str, Any]], command: str, threads: int, load: tuple[float, float]
) -> str:
    speedups = ", ".join(f"`{r['frame']}` {r['virtual6_ms'] / r['real_ms']:.1f}x" for r in rows)
    return f"""# One RGB-D frame in: target selection and features from the real image

Written by `benchmarks/bench_frame.py` (its docstring has the protocol); regenerate with

```
{command}
```

Machine: {platform.machine()}, {os.cpu_count()} CPU cores shared with other jobs (1-minute
load average {load[0]:.1f} at the start, {load[1]:.1f} at the end: absolute times are inflated
by about that factor over the core count; the ratios between columns are what this page
measures), torch {threads} threads; backbone `{DEFAULT_BACKBONE}`, warm. Each time is a median.

{table(rows)}

*real image* is what `Grim.predict_frame` and `grim-studio predict --scene FOLDER` do: one crop
of the camera image around the target, so the features are those of the picture the memory's
entries were also featurized from. *virtual N* renders N views of the cloud first (the path of
a bare cloud file). Featurizing from the real image is faster than the default 6 virtual views
by {speedups}. *filled* counts target points no view saw (features copied from the nearest
seen point): from its own camera every point of a single view is seen. *select_target* (plane
fit + clustering of the whole frame) is the price of having no mask.
"""


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", default=",".join(FRAMES))
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    import torch

    load_start = os.getloadavg()[0]
    backbone = get_backbone(DEFAULT_BACKBONE)
    warm = load_frame("mug_1")
    featurize_cloud(warm.cloud.subset(np.arange(0, len(warm.cloud), 50)), backbone)  # warm-up
    rows = [measure(name, backbone, args.repeats) for name in args.frames.split(",")]
    print(table(rows))
    if not args.no_write:
        command = "python benchmarks/bench_frame.py " + " ".join(argv or sys.argv[1:])
        load = (load_start, os.getloadavg()[0])
        DOC.write_text(document(rows, command.strip(), torch.get_num_threads(), load))
        print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
