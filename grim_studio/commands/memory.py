"""``grim-studio memory ...``: inspect and edit a memory store, and share bundles of it.

Sub-commands: ``list``, ``show``, ``add``, ``add-view``, ``export``, ``import``, ``verify``,
``migrate``, ``revisions``, ``delete``, ``restore``. ``add`` featurizes new entries with
:func:`grim.features.integration.featurize_entry_inputs` unless ``--no-features``; ``add
--from-folder DIR`` adds one entry per row of a folder's ``tasks.csv``/``tasks.json``
(:mod:`grim.batch`), featurized on ``--executor local|ray`` and committed here, resumably. ``add-view``
registers another view of an entry's object to it and merges it in
(:meth:`grim.memory.MemoryStore.add_view`). Every error GRIM raises on purpose is one line on
stderr and exit code 1.
"""

from __future__ import annotations

import dataclasses
import errno
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np

from grim.errors import InputError
from grim.memory import (
    ON_CONFLICT,
    ON_DUPLICATE,
    MemoryStore,
    ViewMergeConfig,
    entry_views,
    export_bundle,
    import_bundle,
    read_bundle,
)
from grim.types import SOURCES, FeatureCloud, Grasp, MemoryEntry
from grim_studio.commands._common import (
    GrimGroup,
    echo_json,
    grasp_format_option,
    input_file_option,
    memory_option,
    progress_enabled,
)
from grim_studio.commands._executor import chosen_executor, executor_options


def _open(memory_dir: Path, *, create: bool) -> MemoryStore:
    return MemoryStore(memory_dir, create=create)


def _split_ids(values: Sequence[str]) -> list[str] | None:
    ids = [p.strip() for v in values for p in v.split(",") if p.strip()]
    return ids or None


def _views_json(provenance: str) -> dict[str, Any] | None:
    """The entry's recorded views (``None`` when its provenance records none)."""
    views = entry_views(provenance)
    if views is None:
        return None
    side = views.unseen_side
    return {
        "count": views.count,
        "partial": views.partial,
        "unseen_side": None if side is None else [round(float(v), 4) for v in side],
        "summary": views.describe(),
    }


def _entry_json(entry: MemoryEntry, n_revisions: int) -> dict[str, Any]:
    c = entry.cloud
    return {
        "id": entry.id,
        "object_name": entry.object_name,
        "task": entry.task,
        "source": entry.source,
        "revision": entry.revision,
        "revisions": n_revisions,
        "created": entry.created,
        "provenance": entry.provenance,
        "views": _views_json(entry.provenance),
        "n_points": len(c),
        "has_colors": c.colors is not None,
        "has_normals": c.normals is not None,
        "feature_model": entry.feature_model,
        "feature_dim": c.feature_dim,
        "filled_points": None if c.feature_filled is None else int(c.feature_filled.sum()),
        "text_model": entry.text_model,
        "task_embedding_dim": None if entry.task_embedding is None else len(entry.task_embedding),
        "grasp": {"pose": entry.grasp.pose.tolist(), "width": entry.grasp.width},
    }


@click.group("memory", cls=GrimGroup)
def memory() -> None:
    """Inspect and edit the memory store; export and import bundles."""


json_option = click.option("--json", "as_json", is_flag=True, help="Print JSON.")


@memory.command("list")
@memory_option
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@click.option("--object", "object_contains", default="", help="Only objects containing this.")
@click.option("--task", "task_contains", default="", help="Only tasks containing this.")
def list_cmd(memory_dir: Path, as_json: bool, object_contains: str, task_contains: str) -> None:
    """List the entries of the memory (--object / --task: case-insensitive substrings)."""
    store = _open(memory_dir, create=False)
    if object_contains or task_contains:  # matched on the index: only matches are read
        ids = store.find(object_contains=object_contains, task_contains=task_contains)
    else:
        ids = store.ids()
    rows = store.summaries(ids=ids)
    skipped = len(ids) - len(rows)
    if skipped:
        click.echo(f"warning: {skipped} unreadable entries skipped (run `memory verify`)", err=True)
    if as_json:
        echo_json([dataclasses.asdict(s) for s in rows])
        return
    if not rows:
        click.echo(f"(no entries in {memory_dir})")
        return
    table = [("ID", "OBJECT", "TASK", "SOURCE", "REV", "POINTS", "FEATURES", "CREATED")]
    for s in rows:
        table.append(
            (
                s.id,
                s.object_name,
                s.task,
                s.source,
                str(s.revision),
                str(s.n_points),
                s.feature_model or "-",
                s.created,
            )
        )
    widths = [max(len(r[i]) for r in table) for i in range(len(table[0]))]
    for r in table:
        click.echo("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    click.echo(f"{len(rows)} entries")


@memory.command("show")
@click.argument("entry_id", metavar="ID")
@memory_option
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.option("--revision", type=click.IntRange(min=1), default=None, help="An older revision.")
def show_cmd(entry_id: str, memory_dir: Path, as_json: bool, revision: int | None) -> None:
    """Show one entry (its current revision unless --revision)."""
    store = _open(memory_dir, create=False)
    entry = store.get(entry_id, revision)
    doc = _entry_json(entry, len(store.revisions(entry_id)))
    if as_json:
        echo_json(doc)
        return
    pose = doc.pop("grasp")
    views = doc.pop("views")
    doc["views"] = "-" if views is None else views["summary"]
    for key, val in doc.items():
        click.echo(f"{key + ':':<20}{'-' if val is None else val}")
    click.echo(f"{'grasp width:':<20}{pose['width']:.4f} m")
    click.echo("grasp pose (T_object_from_gripper, +x approach, +y closing):")
    for row in pose["pose"]:
        click.echo("  " + "  ".join(f"{v:+.6f}" for v in row))


@memory.command("add")
@input_file_option("--cloud", "cloud_path", "Object point cloud (.ply, .pcd, .npy, .npz).")
@input_file_option(
    "--grasp", "grasp_path", "One grasp: a 4x4 .npy pose, or a graspnet row (17 floats)."
)
@input_file_option(
    "--hand-keypoints",
    "hand_path",
    "Instead of --grasp: 21 hand keypoints (MediaPipe/OpenPose order, metres, in the "
    "cloud's frame; .npy/.json/.txt) turned into a gripper pose as in the paper.",
)
@click.option("--task", default=None, help="Task text, e.g. 'pour'.")
@click.option("--object", "object_name", default=None, help="Object name, e.g. 'mug'.")
@click.option(
    "--source",
    type=click.Choice(SOURCES),
    default="import",
    show_default=True,
    help="Where the example came from.",
)
@grasp_format_option("--grasp-format", "Convention of --grasp.")
@click.option("--provenance", default=None, help="Notes on where the data came from.")
@click.option(
    "--features/--no-features",
    "featurize",
    default=True,
    show_default=True,
    help="Featurize the cloud and embed the task with the default models (takes seconds; "
    "with --no-features the entry is stored as loaded: run `memory refeaturize` later).",
)
@click.option(
    "--from-folder",
    "folder",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="Instead of one entry: a folder of examples, one entry per row of its tasks.csv or "
    "tasks.json (columns cloud, grasp, task, object; optional grasp_index, grasp_format, "
    "source, provenance; docs/architecture.md). A rerun adds only the rows not yet in the memory.",
)
@click.option(
    "--views",
    "n_views",
    type=click.IntRange(1, 64),
    default=6,
    show_default=True,
    help="With --from-folder: rendered views per object cloud when featurizing.",
)
@executor_options()
@memory_option
@json_option
@click.pass_context
def add_cmd(
    ctx: click.Context,
    cloud_path: Path | None,
    grasp_path: Path | None,
    hand_path: Path | None,
    task: str | None,
    object_name: str | None,
    source: str,
    grasp_format: str,
    provenance: str | None,
    featurize: bool,
    folder: Path | None,
    n_views: int,
    executor: str,
    ray_address: str | None,
    workers: int,
    memory_dir: Path,
    as_json: bool,
) -> None:
    """Add an entry from a cloud file and a grasp (or hand keypoints) file; prints the new id.
    With --from-folder, add every row of a folder of examples (prints each new id)."""
    from grim.io import load_cloud, load_grasps  # open3d is slow to import: only when needed

    if folder is not None:
        _check_folder_options(ctx)
        _add_from_folder(
            folder,
            memory_dir,
            featurize=featurize,
            n_views=n_views,
            options=(executor, ray_address, workers),
            as_json=as_json,
        )
        return
    for name, flag in (("n_views", "--views"), *_EXECUTOR_FLAGS):
        if _given(ctx, name):
            raise InputError(f"{flag}: only with --from-folder (or `memory refeaturize`)")
    for value, flag in ((cloud_path, "--cloud"), (task, "--task"), (object_name, "--object")):
        if value is None:
            raise click.UsageError(f"Missing option '{flag}' (or give --from-folder DIR).")
    assert cloud_path is not None and task is not None and object_name is not None
    if not task.strip() or not object_name.strip():
        raise InputError("--task and --object must not be empty")
    if (grasp_path is None) == (hand_path is None):
        raise InputError("give exactly one of --grasp and --hand-keypoints")
    cloud = load_cloud(cloud_path)
    if hand_path is not None:
        from grim.hand import hand_keypoints_to_grasp
        from grim.io.hand import load_hand_keypoints

        grasp = hand_keypoints_to_grasp(load_hand_keypoints(hand_path))
        grasp_desc = f"{hand_path.name} (hand keypoints)"
    else:
        assert grasp_path is not None
        grasps = load_grasps(grasp_path, grasp_format)  # type: ignore[arg-type]
        if len(grasps) != 1:
            raise InputError(
                f"{grasp_path}: holds {len(grasps)} grasps; `memory add` needs exactly one"
            )
        grasp = Grasp(grasps.poses()[0], float(grasps.widths[0]))
        grasp_desc = f"{grasp_path.name} ({grasp_format} grasp)"
    task_embedding, text_model = None, None
    if featurize:
        from grim.features.integration import featurize_entry_inputs

        cloud, task_embedding, text_model = featurize_entry_inputs(
            cloud, task, object_name=object_name
        )
    store = _open(memory_dir, create=True)
    entry = MemoryEntry(
        id=store.new_id(object_name, task),
        object_name=object_name,
        task=task,
        cloud=cloud,
        grasp=grasp,
        source=source,  # type: ignore[arg-type]
        provenance=provenance
        if provenance is not None
        else f"added by `grim-studio memory add` from {cloud_path.name} and {grasp_desc}",
        task_embedding=task_embedding,
        text_model=text_model,
    )
    added = store.add(entry)
    if as_json:
        echo_json(_entry_json(added, 1))
        return
    click.echo(added.id)


_EXECUTOR_FLAGS = (
    ("executor", "--executor"),
    ("ray_address", "--ray-address"),
    ("workers", "--workers"),
)
_SINGLE_FLAGS = (
    ("cloud_path", "--cloud"),
    ("grasp_path", "--grasp"),
    ("hand_path", "--hand-keypoints"),
    ("task", "--task"),
    ("object_name", "--object"),
    ("source", "--source"),
    ("grasp_format", "--grasp-format"),
    ("provenance", "--provenance"),
)


def _given(ctx: click.Context, name: str) -> bool:
    return ctx.get_parameter_source(name) not in (None, click.core.ParameterSource.DEFAULT)


def _check_folder_options(ctx: click.Context) -> None:
    """``--from-folder`` takes every entry's values from the folder's rows."""
    for name, flag in _SINGLE_FLAGS:
        if _given(ctx, name):
            raise InputError(
                f"{flag}: not with --from-folder (each row of the folder's table gives its own)"
            )


def _add_from_folder(
    folder: Path,
    memory_dir: Path,
    *,
    featurize: bool,
    n_views: int,
    options: tuple[str, str | None, int],
    as_json: bool,
) -> None:
    """``memory add --from-folder``: check every row, then featurize the missing ones on the
    chosen executor and commit each here, in row order (grim.batch)."""
    from tqdm import tqdm

    from grim.batch import ModelSpec, add_from_folder, read_folder

    rows = read_folder(folder)  # checked before the store is even created
    with (
        chosen_executor(*options) as ex,
        tqdm(
            total=len(rows),
            desc="adding entries",
            unit="entry",
            file=sys.stderr,
            disable=not progress_enabled(),  # a bar on a terminal only; silent in pipes and logs
        ) as bar,
    ):

        def done(entry: MemoryEntry) -> None:
            bar.update(1)
            if not as_json:
                click.echo(entry.id)

        report = add_from_folder(
            memory_dir,
            rows,
            executor=ex,
            models=ModelSpec(n_virtual_views=n_views),
            featurize=featurize,
            on_entry=done,
        )
        bar.update(bar.total - bar.n)  # rows a rerun skipped (already in the memory)
    if as_json:
        echo_json(
            {
                "added": list(report.added),
                "present": list(report.present),
                "in_trash": list(report.in_trash),
                "rows": report.rows,
                "memory": str(memory_dir),
            }
        )
        return
    click.echo(
        f"added {len(report.added)} of {report.rows} entries from {folder} to {memory_dir}"
        f" ({len(report.present)} already there, {len(report.in_trash)} in the trash)",
        err=True,
    )


def _view_from_scene(path: Path, feature_model: str | None) -> tuple[FeatureCloud, Any, str]:
    """The target object of a scene folder (features lifted from its RGB-D frame) or a cloud
    file (its own features when they are the entry's, else from rendered views), with the
    camera centre (``None`` when unknown) and a label."""
    from grim.features import featurize_cloud, get_backbone
    from grim.io import load_cloud, load_scene_folder

    if feature_model is None:
        raise InputError("the entry has no features: run `memory refeaturize` before adding views")
    if path.is_dir():
        frame = load_scene_folder(path)
        cloud = frame.target if frame.target is not None else frame.cloud
        pose = frame.view.T_world_from_camera
        camera = pose[:3, 3] if pose is not None else np.zeros(3)
        return (
            featurize_cloud(cloud, get_backbone(feature_model), views=[frame.view]),
            camera,
            frame.name,
        )
    cloud = load_cloud(path)
    if cloud.features is None or cloud.feature_model != feature_model:
        bare = FeatureCloud(cloud.points, colors=cloud.colors, normals=cloud.normals)
        cloud = featurize_cloud(bare, get_backbone(feature_model))
    return cloud, None, path.name


@memory.command("add-view")
@click.argument("entry_id", metavar="ID")
@click.option(
    "--scene",
    "scene_path",
    required=True,
    type=click.Path(exists=True, path_type=Path),
    help="Another view of the entry's object: a scene folder (RGB-D frame; its target object, "
    "features from its image) or an object cloud file (.npz with features, .ply, .pcd, .npy).",
)
@click.option(
    "--min-fitness",
    type=click.FloatRange(0.0, 1.0),
    default=ViewMergeConfig().min_fitness,
    show_default=True,
    help="Refuse the view when a smaller share of its points registers to the entry.",
)
@memory_option
@json_option
def add_view_cmd(
    entry_id: str, scene_path: Path, min_fitness: float, memory_dir: Path, as_json: bool
) -> None:
    """Register another view of an entry's object to it and merge it in (a new revision; the
    grasp is kept). A view that does not register is refused and nothing is written."""
    store = _open(memory_dir, create=False)
    view, camera, label = _view_from_scene(scene_path, store.get(entry_id).feature_model)
    merged = store.add_view(
        entry_id,
        view,
        camera_position=camera,
        note=f"`grim-studio memory add-view --scene {label}`",
        config=ViewMergeConfig(min_fitness=min_fitness),
    )
    reg = merged.registration
    if as_json:
        echo_json(
            {
                **_entry_json(merged.entry, merged.entry.revision),
                "fitness": reg.fitness,
                "inlier_distance_m": reg.inlier_distance,
                "rmse_m": reg.rmse,
                "new_points": merged.new_points,
            }
        )
        return
    click.echo(
        f"added view {merged.views.count} to {entry_id} (revision {merged.entry.revision}): "
        f"registration fitness {reg.fitness:.2f} at {1e3 * reg.inlier_distance:.0f} mm, "
        f"RMSE {1e3 * reg.rmse:.1f} mm, {merged.new_points:,} new points, "
        f"{merged.n_points:,} points in all"
    )
    click.echo(f"views: {merged.views.describe()}")


@memory.command("export")
@click.option(
    "--out",
    "out_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Bundle file to write (.zip).",
)
@click.option(
    "--ids", "ids", multiple=True, help="Entry ids (comma-separated or repeated); default all."
)
@click.option("--task", default=None, help="Only entries with exactly this task.")
@click.option("--object", "object_name", default=None, help="Only entries of this object.")
@click.option("--source", type=click.Choice(SOURCES), default=None, help="Only this source.")
@memory_option
@json_option
def export_cmd(
    out_path: Path,
    ids: tuple[str, ...],
    task: str | None,
    object_name: str | None,
    source: str | None,
    memory_dir: Path,
    as_json: bool,
) -> None:
    """Export a selection of entries to one bundle (.zip)."""
    store = _open(memory_dir, create=False)
    manifest = export_bundle(
        store, out_path, ids=_split_ids(ids), object_name=object_name, task=task, source=source
    )
    c = manifest.counts
    if as_json:
        echo_json({"out": str(out_path), "ids": list(manifest.ids), **c})
        return
    click.echo(
        f"exported {c['entries']} entries ({c['objects']} objects, {c['tasks']} tasks, "
        f"{c['bytes']} bytes) to {out_path}"
    )


@memory.command("import")
@click.argument("bundle_path", metavar="FILE.zip", type=click.Path(path_type=Path))
@click.option(
    "--on-conflict",
    type=click.Choice(ON_CONFLICT),
    default="new-id",
    show_default=True,
    help="What to do with ids the memory already uses.",
)
@click.option(
    "--on-duplicate",
    type=click.Choice(ON_DUPLICATE),
    default="refuse",
    show_default=True,
    help="What to do with entries identical to ones in the memory (a bundle imported twice).",
)
@click.option(
    "--allow-backbone-change",
    is_flag=True,
    help="Import entries whose features or task embeddings come from other models than the "
    "memory's index (they are not retrievable until re-featurized).",
)
@memory_option
@json_option
def import_cmd(
    bundle_path: Path,
    on_conflict: str,
    on_duplicate: str,
    allow_backbone_change: bool,
    memory_dir: Path,
    as_json: bool,
) -> None:
    """Import a bundle: everything is checked first, then written all-or-nothing."""
    bundle = read_bundle(bundle_path)  # validate before the store is even created
    store = _open(memory_dir, create=True)
    ids = import_bundle(
        store,
        bundle,
        on_conflict=on_conflict,  # type: ignore[arg-type]
        on_duplicate=on_duplicate,
        allow_backbone_change=allow_backbone_change,
    )
    skipped = len(bundle.entries) - len(ids)
    if as_json:
        echo_json({"imported": ids, "skipped": skipped, "memory": str(memory_dir)})
        return
    click.echo(
        f"imported {len(ids)} entries into {memory_dir}"
        + (f" ({skipped} skipped: already present)" if skipped else "")
    )
    for eid in ids:
        click.echo(eid)


def _verify_with_progress(store: MemoryStore) -> list[str]:
    """``store.verify(recover=False)`` with a tqdm bar on stderr when it is a terminal (quiet
    otherwise: logs and pipes get no bar)."""
    from tqdm import tqdm

    with tqdm(
        desc="verify",
        unit="entry",
        file=sys.stderr,
        disable=not progress_enabled(),  # a bar on a terminal only; silent in pipes and logs
        leave=False,
    ) as bar:

        def step(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
                bar.refresh()
            bar.update(done - bar.n)

        return store.verify(recover=False, progress=step)


@memory.command("migrate")
@memory_option
@json_option
def migrate_cmd(memory_dir: Path, as_json: bool) -> None:
    """Bring a store written by an older grim to the current layout (idempotent).

    An old store keeps working without it (its index is a cache, rebuilt when it does not
    read); migrating pays that rebuild once instead of in the next process that retrieves.
    """
    store = _open(memory_dir, create=False)
    notes = store.migrate()
    if as_json:
        echo_json({"memory": str(memory_dir), "changes": list(notes)})
        return
    for note in notes:
        click.echo(f"done: {note}")
    click.echo(
        f"{memory_dir}: migrated ({len(notes)} change(s))"
        if notes
        else f"{memory_dir}: already in the current layout, nothing changed"
    )


@memory.command("verify")
@memory_option
@json_option
def verify_cmd(memory_dir: Path, as_json: bool) -> None:
    """Check every entry, revision and the index; exit 0 only when all are consistent."""
    store = _open(memory_dir, create=False)
    try:
        notes = store.recover()
    except OSError as exc:
        if exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise
        notes = ["read-only store: leftovers of interrupted writes were not cleaned"]
    for note in notes:
        click.echo(f"note: {note}", err=True)
    problems = _verify_with_progress(store)
    if as_json:
        summaries = [] if problems else store.summaries()
        echo_json(
            {
                "ok": not problems,
                "problems": problems,
                "notes": notes,
                "entries": len(summaries) if not problems else len(store.ids()),
                "revisions": sum(s.revision for s in summaries) if not problems else None,
                "trash": len(store.deleted_ids()),
                "generation": store.generation(),
            }
        )
        if problems:
            raise click.ClickException(f"{memory_dir}: {len(problems)} problem(s) found")
        return
    if problems:
        for p in problems:
            click.echo(f"problem: {p}")
        raise click.ClickException(f"{memory_dir}: {len(problems)} problem(s) found")
    summaries = store.summaries()
    click.echo(
        f"ok: {len(summaries)} entries ({sum(s.revision for s in summaries)} revisions), "
        f"{len(store.deleted_ids())} in the trash, index consistent "
        f"(generation {store.generation()})"
    )


@memory.command("revisions")
@click.argument("entry_id", metavar="ID")
@memory_option
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def revisions_cmd(entry_id: str, memory_dir: Path, as_json: bool) -> None:
    """List the revisions of one entry, oldest first."""
    revs = _open(memory_dir, create=False).revisions(entry_id)
    if as_json:
        echo_json([dataclasses.asdict(s) for s in revs])
        return
    for s in revs:
        click.echo(f"{s.revision:>4}  {s.created}  {s.object_name}  {s.task}  ({s.source})")


@memory.command("delete")
@click.argument("entry_id", metavar="ID")
@memory_option
@json_option
def delete_cmd(entry_id: str, memory_dir: Path, as_json: bool) -> None:
    """Move an entry to the trash (`memory restore ID` brings it back)."""
    _open(memory_dir, create=False).delete(entry_id)
    if as_json:
        echo_json({"deleted": entry_id})
        return
    click.echo(f"deleted {entry_id} (moved to the trash)")


@memory.command("restore")
@click.argument("entry_id", metavar="ID")
@memory_option
@json_option
def restore_cmd(entry_id: str, memory_dir: Path, as_json: bool) -> None:
    """Bring a deleted entry back from the trash."""
    _open(memory_dir, create=False).restore(entry_id)
    if as_json:
        echo_json({"restored": entry_id})
        return
    click.echo(f"restored {entry_id}")
