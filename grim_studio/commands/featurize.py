"""``grim-studio featurize`` and ``grim-studio memory refeaturize``: per-point image features.

``featurize --cloud PATH [--views-from DIR] [--backbone NAME] --out FILE.npz`` writes ``points``
``(N, 3)``, ``features`` ``(N, D)``, ``feature_filled`` ``(N,)``, ``seen_count`` ``(N,)`` and
``feature_model`` (a 0-d string array) -- plain arrays, readable with
``np.load(..., allow_pickle=False)``. Without ``--views-from`` the features come from virtual
views rendered around the cloud; with it, from the real RGB-D views of a folder
(:func:`_real_views`): views that store their camera pose (``{i}_camera_pose.npy``, a RealSense
capture; ``--intrinsics`` where the folder has none) are used as posed, the cloud being in that
world frame; otherwise (a TaskGrasp scan) each pose is recovered from ``{i}_pc.npy`` and
expressed in the scan's fused frame through ``{i}_to_fused.npy`` (so the cloud should be the
fused cloud, e.g. ``fused_pc_clean.npy``) -- a folder of one view needs no ``to_fused``: its own
frame is the frame of its cloud.

``refeaturize`` (attached to the ``memory`` group by the CLI) re-featurizes every entry of a
store whose features came from another backbone, one new revision per entry, on the executor
``--executor``/``--workers`` choose (:func:`grim.batch.refeaturize_with`; a rerun of an
interrupted run redoes only the entries not yet re-featurized).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import click
import numpy as np

from grim.errors import InputError, LoadError, PipelineError
from grim.features import DEFAULT_BACKBONE, backbone_names
from grim_studio.commands._common import GrimCommand, echo_json, memory_option, progress_enabled
from grim_studio.commands._executor import chosen_executor, executor_options

if TYPE_CHECKING:
    from grim.types import RGBDView

backbone_option = click.option(
    "--backbone",
    default=DEFAULT_BACKBONE,
    show_default=True,
    help=f"Image backbone: one of {', '.join(backbone_names())} ({DEFAULT_BACKBONE} is the "
    "offline default; dinov2:FOLDER_OR_HUB_ID names its weights).",
)

device_option = click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Torch device of the backbone, e.g. cuda or cuda:0.",
)


def views_option(help: str) -> Any:
    """The ``--views N`` option (into ``n_views``): how many views to render."""
    return click.option(
        "--views",
        "n_views",
        type=click.IntRange(1, 64),
        default=6,
        show_default=True,
        help=help,
    )


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` atomically (temporary file, fsync, rename)."""
    import io

    from grim import atomic_write

    path.resolve().parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    atomic_write(path, buf.getvalue())


def _real_views(
    views_dir: Path, intrinsics: Path | None
) -> tuple[list[RGBDView], list[dict[str, Any]], str]:
    """``(views, pose summaries, the frame they are posed in)`` for ``--views-from``.

    Stored camera poses (``{i}_camera_pose.npy``, camera-to-world) are used as they are; without
    them each pose is recovered from ``{i}_pc.npy``, in the fused frame when the folder has
    several views (``{i}_to_fused.npy``), in the view's own frame when it has one."""
    from grim.features.scan_views import load_scan_views
    from grim.io import load_scene_folder, view_indices

    indices = view_indices(views_dir)
    if not indices:
        raise LoadError(f"{views_dir}: no views ({{i}}_color.png) in this folder")
    unposed = [i for i in indices if not (views_dir / f"{i}_camera_pose.npy").is_file()]
    if len(unposed) < len(indices):
        if unposed:
            raise LoadError(
                f"{views_dir}: view(s) {unposed} have no {{i}}_camera_pose.npy while others do; "
                "give every view its camera pose, or none"
            )
        views = [load_scene_folder(views_dir, view=i, intrinsics=intrinsics).view for i in indices]
        return views, [{"view": i, "pose": "stored"} for i in indices], "camera_pose"
    if intrinsics is not None:
        raise InputError(
            "--intrinsics: only for views that store their camera pose ({i}_camera_pose.npy); "
            f"the views of {views_dir} are posed from their {{i}}_camerainfo.npy and {{i}}_pc.npy"
        )
    one = len(indices) == 1 and not (views_dir / f"{indices[0]}_to_fused.npy").is_file()
    frame: Literal["view", "fused"] = "view" if one else "fused"
    scan = load_scan_views(views_dir, frame=frame)
    poses = [
        {"view": s.index, "fitness": round(s.fitness, 4), "rmse_mm": round(1000 * s.rmse, 3)}
        for s in scan
    ]
    return [s.view for s in scan], poses, frame


_FRAME_WORDS = {
    "camera_pose": "the world frame of the views' camera poses",
    "fused": "the scan's fused frame",
    "view": "the frame of the view's own cloud ({i}_pc.npy)",
}


@click.command("featurize", cls=GrimCommand)
@click.option(
    "--cloud",
    "cloud_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Point cloud: .ply, .pcd, .npy or .npz ((N,3) xyz or (N,6) xyz+rgb).",
)
@click.option(
    "--views-from",
    "views_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder of real views to lift from: {i}_color.png + {i}_depth.npy with a stored "
    "{i}_camera_pose.npy (a RealSense capture), or a TaskGrasp scan ({i}_camerainfo.npy, "
    "{i}_pc.npy, and {i}_to_fused.npy when it has several views).",
)
@click.option(
    "--intrinsics",
    "intrinsics_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="With --views-from, for posed views that store none: 3x3 K .npy, JSON (fx, fy, cx, "
    "cy or K), open3d intrinsics JSON or ROS CameraInfo JSON/YAML.",
)
@backbone_option
@views_option("Virtual views to render (without --views-from).")
@click.option(
    "--image-size",
    type=click.IntRange(64, 2048),
    default=448,
    show_default=True,
    help="Side of the object-centred crop the backbone sees (and of rendered views).",
)
@device_option
@click.option(
    "--out",
    "out_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Output .npz (points, features, feature_model, feature_filled, seen_count).",
)
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def featurize(
    cloud_path: Path,
    views_dir: Path | None,
    intrinsics_path: Path | None,
    backbone: str,
    n_views: int,
    image_size: int,
    device: str,
    out_path: Path,
    as_json: bool,
) -> None:
    """Lift per-point image features onto a point cloud and save them."""
    from grim.features.backbones import get_backbone
    from grim.features.lifting import lift_cloud
    from grim.io.clouds import load_cloud

    if out_path.suffix.lower() != ".npz":
        raise InputError(f"--out: must end in .npz, got {out_path.name!r}")
    if intrinsics_path is not None and views_dir is None:
        raise InputError("--intrinsics: only with --views-from (rendered views need none)")
    cloud = load_cloud(cloud_path)
    model = get_backbone(backbone, device=device)
    poses: list[dict[str, Any]] = []
    views, frame = None, None
    if views_dir is not None:
        views, poses, frame = _real_views(views_dir, intrinsics_path)
    from tqdm import tqdm

    with tqdm(
        total=n_views if views is None else len(views),
        desc=f"featurizing with {model.id}",
        unit="view",
        file=sys.stderr,
        disable=not progress_enabled(),  # a bar on a terminal only; silent in pipes and logs
    ) as bar:

        def advance(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        res = lift_cloud(
            cloud,
            model,
            views=views,
            n_virtual_views=n_views,
            image_size=image_size,
            on_progress=advance,
        )
    n_used = n_views if views is None else len(views)
    if views_dir is not None and frame is not None and res.seen_share < 0.05:
        raise PipelineError(
            f"only {100 * res.seen_share:.1f}% of the cloud's points are visible in the views of "
            f"{views_dir}: the cloud is probably not in {_FRAME_WORDS[frame]}"
        )
    _write_npz(
        out_path,
        {
            "points": cloud.points.astype(np.float32),
            "features": res.features,
            "feature_model": np.array(res.feature_model),
            "feature_filled": res.filled,
            "seen_count": res.seen_count,
        },
    )
    summary = {
        "out": str(out_path),
        "points": len(cloud),
        "feature_model": res.feature_model,
        "feature_dim": int(res.features.shape[1]),
        "views": n_used,
        "real_views": views_dir is not None,
        "frame": frame,
        "seen_share": round(res.seen_share, 4),
        "filled_points": int(res.filled.sum()),
        "poses": poses,
    }
    if as_json:
        echo_json(summary)
    else:
        click.echo(
            f"{out_path}: {len(cloud)} points x {summary['feature_dim']} features "
            f"({res.feature_model}, {n_used} {'real' if views_dir else 'virtual'} views, "
            f"{100 * res.seen_share:.1f}% seen, {summary['filled_points']} filled)"
        )


@click.command("refeaturize", cls=GrimCommand)
@backbone_option
@memory_option
@click.option("--force", is_flag=True, help="Also redo entries already featurized by the backbone.")
@views_option("Virtual views rendered per entry.")
@device_option
@executor_options()
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def refeaturize(
    backbone: str,
    memory_dir: Path,
    force: bool,
    n_views: int,
    device: str,
    executor: str,
    ray_address: str | None,
    workers: int,
    as_json: bool,
) -> None:
    """Re-featurize every memory entry with BACKBONE (a new revision per changed entry)."""
    from grim.batch import ModelSpec, refeaturize_with
    from grim.features.backbones import get_backbone
    from grim.memory import MemoryStore

    store = MemoryStore(memory_dir, create=False)
    model = get_backbone(backbone, device=device)
    total = len(store.ids())
    from tqdm import tqdm

    spec = ModelSpec(backbone=backbone, device=device, n_virtual_views=n_views)
    with (
        chosen_executor(executor, ray_address, workers) as ex,
        tqdm(
            total=total,
            desc=f"featurizing with {model.id}",
            unit="entry",
            file=sys.stderr,
            disable=not progress_enabled(),  # a bar on a terminal only; silent in pipes and logs
        ) as bar,
    ):
        report = refeaturize_with(
            store,
            spec,
            executor=ex,
            force=force,
            on_entry=lambda _e: bar.update(1),
            model_id=str(model.id),
        )
    if as_json:
        echo_json(
            {
                "feature_model": report.feature_model,
                "changed": list(report.changed),
                "skipped": list(report.skipped),
            }
        )
    else:
        click.echo(
            f"{len(report.changed)} entries re-featurized with {report.feature_model}, "
            f"{len(report.skipped)} already were"
        )
