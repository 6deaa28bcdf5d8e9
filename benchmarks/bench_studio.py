"""Studio responsiveness in a real headless Chromium, on the shipped memory and an example scene.

Measures, in one run on this machine:

* **page interactive**: from navigation start until the tabs are clickable and the server has
  built the tab's panels (median of ``--loads`` fresh pages); and **scene drawn**: until the
  browser has rendered the example scene loaded for every new tab;
* **one coarse-candidate step** (server side, target <= 100 ms): the alignment stepper moving
  the memory cloud to a candidate's pose -- ours sets the node's pose only -- against the
  named baseline **re-send cloud** (the memory cloud's points transformed and sent again at
  every step), each over all 208 candidates; and the same steps until the browser rendered
  them (``client.get_render`` round trip).

``--screenshots DIR`` also writes the README's pictures of the main views.

    python benchmarks/bench_studio.py [--loads 5] [--json] [--screenshots docs/images]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grim_studio.app import Models, create_app  # noqa: E402
from grim_studio.draw import pose_to_wxyz_position  # noqa: E402
from grim_studio.panels.alignment import AlignmentPanel  # noqa: E402
from grim_studio.panels.base import setv  # noqa: E402
from grim_studio.panels.demo import DemoPanel  # noqa: E402
from grim_studio.panels.features import FeaturesPanel  # noqa: E402
from grim_studio.panels.grasps import GraspsPanel  # noqa: E402
from grim_studio.panels.memory import MemoryPanel  # noqa: E402
from grim_studio.panels.memory_view import MEMORY_NODE  # noqa: E402
from grim_studio.panels.query import QueryPanel  # noqa: E402
from grim_studio.panels.scene import ScenePanel  # noqa: E402
from grim_studio.panels.session import TABS  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
SCENE = ROOT / "examples" / "scenes" / "mug_and_bowl"


def wait(pred: Any, timeout: float = 120.0) -> Any:
    deadline = time.monotonic() + timeout
    while not (out := pred()):
        if time.monotonic() > deadline:
            raise TimeoutError("benchmark step timed out")
        time.sleep(0.02)
    return out


def launch_chromium(pw: Any, profile: Path) -> Any:
    """The benchmarks' headless Chromium (a persistent context in ``profile``)."""
    return pw.chromium.launch_persistent_context(
        str(profile),
        executable_path=CHROMIUM,
        headless=True,
        args=ARGS,
        viewport={"width": 1400, "height": 900},
    )


def open_page(ctx: Any, app: Any) -> tuple[Any, Any, float, float]:
    """A fresh page: (page, session, seconds to interactive, seconds to the scene drawn)."""
    known = tuple(app.sessions())
    page = ctx.new_page()
    t0 = time.perf_counter()
    page.goto(app.url)
    page.get_by_role("tab", name=TABS[-1].title).wait_for(timeout=120_000)
    session = app.wait_for_session(timeout=120, exclude=known)
    t_ui = time.perf_counter() - t0
    session.client.get_render(64, 64, timeout=120)
    t_scene = time.perf_counter() - t0
    return page, session, t_ui, t_scene


def summary(xs: list[float]) -> dict[str, float]:
    arr = np.asarray(xs) * 1e3
    return {
        "median_ms": round(float(np.median(arr)), 2),
        "p95_ms": round(float(np.percentile(arr, 95)), 2),
        "max_ms": round(float(arr.max()), 2),
        "n": len(xs),
    }


def bench_steps(session: Any) -> dict[str, Any]:
    """Every coarse candidate once, pose-only (ours) and re-sending the cloud (baseline)."""
    panel = session.panel(AlignmentPanel)
    view = session.memory_view
    n = panel.trace.n_distinct
    uploads = session.cloud_uploads(MEMORY_NODE)
    ours, ours_render = [], []
    for rank in range(n):
        t0 = time.perf_counter()
        session.callback(panel.show_coarse)(rank)
        ours.append(time.perf_counter() - t0)
        if rank % 8 == 0:
            session.client.get_render(64, 64, timeout=60)
            ours_render.append(time.perf_counter() - t0)
    assert session.cloud_uploads(MEMORY_NODE) == uploads, "a step re-sent the cloud"
    entry = view.entry
    pts = entry.cloud.points[view._display_idx].astype(np.float64)
    cols = view._colors(None)[view._display_idx]
    size = float(view.handle.point_size)
    base, base_render = [], []
    for rank in range(n):
        t0 = time.perf_counter()
        T = panel.candidate_pose(rank)  # the naive stepper: move the points, send them again
        moved = pts @ T[:3, :3].T + T[:3, 3]
        session.client.scene.add_point_cloud("/bench/resend", moved, cols, point_size=size)
        base.append(time.perf_counter() - t0)
        if rank % 8 == 0:
            session.client.get_render(64, 64, timeout=60)
            base_render.append(time.perf_counter() - t0)
    session.client.scene.remove_by_name("/bench/resend")
    wxyz, pos = pose_to_wxyz_position(panel.candidate_pose(n - 1))
    assert np.allclose(view.handle.position, pos)
    return {
        "n_candidates": n,
        "memory_cloud_points": len(pts),
        "ours_pose_only": summary(ours),
        "baseline_resend_cloud": summary(base),
        "ours_until_rendered": summary(ours_render),
        "baseline_until_rendered": summary(base_render),
    }


def screenshots(page: Any, session: Any, out: Path) -> list[Path]:
    """The main views, for the README."""
    out.mkdir(parents=True, exist_ok=True)
    shots: list[Path] = []
    # Notifications (the software-WebGL warning, "scene loaded" ...) would cover the view.
    page.add_style_tag(content='div[role="alert"] { display: none !important; }')

    def shot(name: str) -> None:
        session.client.get_render(64, 64, timeout=120)
        time.sleep(0.3)
        path = out / f"studio-{name}.jpg"
        page.screenshot(path=str(path), type="jpeg", quality=82)
        shots.append(path)

    def tab(name: str) -> None:
        page.get_by_role("tab", name=name).click()
        session.use_tab(name)  # what touching one of its controls tells the server

    def step_back(factor: float) -> None:
        """Move the camera away from what it looks at (full-size hands need the room)."""
        cam = session.client.camera
        look = np.asarray(cam.look_at, dtype=np.float64)
        cam.position = look + factor * (np.asarray(cam.position, dtype=np.float64) - look)

    tab("Scene")
    page.get_by_role("button", name="Find objects (remove plane, cluster)").click()
    scene_panel = session.panel(ScenePanel)
    wait(lambda: scene_panel.labels is not None)
    shot("scene-segmented")
    labels = scene_panel.labels
    session.callback(scene_panel.select_object)(
        np.flatnonzero(labels == labels[session.scene.object_index[0]])
    )
    tab("Memory")
    step_back(1.8)
    memory_panel = session.panel(MemoryPanel)
    session.callback(setv)(memory_panel.search.object, "mug")
    session.callback(memory_panel.show_selected)()
    shot("memory")
    tab("Query")
    page.get_by_role("button", name="Run query").click()
    wait(lambda: session.query is not None and session.query.prediction is not None, timeout=300)
    shot("query")
    tab("Align")
    session.callback(session.panel(AlignmentPanel).show_coarse)(12)
    shot("align-coarse")
    session.callback(session.panel(AlignmentPanel).show_final)()
    tab("Grasps")
    shot("grasps")
    tab("Align")  # its Features folder
    page.get_by_role("combobox", name="Colour by").first.click()
    page.get_by_role("option", name="PCA features").click()
    wait(lambda: session.panel(FeaturesPanel).mode_value == "PCA features")
    shot("features-pca")
    setv(session.panel(FeaturesPanel).mode, "RGB")
    tab("Teach")
    session.callback(session.panel(GraspsPanel).show_candidates_now)(False)
    obj = session.scene.object_cloud.points
    cam = session.client.camera
    eye = np.asarray(cam.position)
    i = int(
        np.argmin(np.linalg.norm(obj - (obj.mean(axis=0) + 0.3 * (eye - obj.mean(axis=0))), axis=1))
    )
    session.callback(session.panel(DemoPanel).place_at)(i, eye)
    shot("teach")
    return shots


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loads", type=int, default=5, help="fresh page loads to time")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--screenshots", type=Path, default=None, help="write the README pictures here")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    models = Models(None, None)
    models.preload()
    tmp = Path(tempfile.mkdtemp(prefix="grim-bench-studio-"))
    shutil.copytree(ROOT / "memory_store", tmp / "memory")
    app = create_app(tmp / "memory", port=0, scene=SCENE, models=models, task="pour")
    result: dict[str, Any] = {"machine": "this machine (2 shared cores, SwiftShader WebGL)"}
    try:
        with sync_playwright() as pw:
            ctx = launch_chromium(pw, tmp / "profile")
            ui, drawn = [], []
            page = session = None
            for k in range(args.loads):
                page, session, t_ui, t_scene = open_page(ctx, app)
                ui.append(t_ui)
                drawn.append(t_scene)
                if k < args.loads - 1:
                    page.close()
            result["page_interactive_s"] = {
                "median": round(statistics.median(ui), 3),
                "max": round(max(ui), 3),
                "n": len(ui),
            }
            result["scene_drawn_s"] = {
                "median": round(statistics.median(drawn), 3),
                "max": round(max(drawn), 3),
                "n": len(drawn),
            }
            assert page is not None and session is not None
            session.callback(session.panel(QueryPanel).run_query)()
            if session.query is None or session.query.prediction is None:
                raise RuntimeError(f"the query failed: {session.notifications}")
            result["query_ms"] = {k: round(v, 1) for k, v in session.query.timings_ms.items()}
            result["coarse_step"] = bench_steps(session)
            if args.screenshots is not None:
                result["screenshots"] = [
                    str(p) for p in screenshots(page, session, args.screenshots)
                ]
            ctx.close()
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    p, s = result["page_interactive_s"], result["scene_drawn_s"]
    print(
        f"page interactive after navigation: median {p['median']:.2f} s (max {p['max']:.2f}, n={p['n']})"
    )
    print(
        f"example scene drawn (300k-point RGB-D frame): median {s['median']:.2f} s (max {s['max']:.2f})"
    )
    c = result["coarse_step"]
    print(
        f"\none coarse-candidate step, {c['n_candidates']} candidates, memory cloud {c['memory_cloud_points']} points"
    )
    print(f"{'method':32s} {'median ms':>10s} {'p95 ms':>8s} {'max ms':>8s}")
    for key, label in (
        ("ours_pose_only", "ours: pose only (server)"),
        ("baseline_resend_cloud", "baseline: re-send cloud (server)"),
        ("ours_until_rendered", "ours: until browser rendered"),
        ("baseline_until_rendered", "baseline: until browser rendered"),
    ):
        v = c[key]
        print(f"{label:32s} {v['median_ms']:10.2f} {v['p95_ms']:8.2f} {v['max_ms']:8.2f}")
    print(
        "\nquery stages (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in result["query_ms"].items())
    )


if __name__ == "__main__":
    main()
