"""Batch work on the memory: add a folder of examples, re-featurize a store -- on any executor.

Both jobs split the same way (:mod:`grim.executor`): the driver reads and checks the inputs,
workers featurize (the models are built once per worker), and the driver -- the one writer of
the store -- commits each result as it comes back, in input order. Workers never open the
store, nor, for these two jobs, any file: they are sent the arrays. A run killed at any point
loses at most the entries in flight; a rerun does only what is missing (below).

Folder layout (``grim-studio memory add --from-folder DIR``)
------------------------------------------------------------
::

    DIR/
      tasks.csv  or  tasks.json     one row per memory entry (exactly one of the two)
      ...                           the files the rows name, anywhere below DIR

``tasks.csv`` has a header row; ``tasks.json`` is a list of objects with the same keys (values
strings, ``grasp_index`` an integer). Columns:

* ``cloud`` (required): path, relative to DIR, of an object cloud file (``.ply``, ``.pcd``,
  ``.npz``, ``.npy``; :func:`grim.io.load_cloud`) or of an RGB-D scene folder
  (:func:`grim.io.load_scene_folder`) whose mask marks a target object: its cloud is the
  entry's, its features are lifted from the folder's own image.
* ``grasp`` (required): path of a grasp file (:func:`grim.io.load_grasps`) in the cloud's frame.
* ``task``, ``object`` (required): the entry's task text and object name.
* ``grasp_index`` (optional): which grasp of a file holding several (0-based); without it the
  file must hold exactly one.
* ``grasp_format`` (optional, default ``internal``): one of :data:`grim.io.GRASP_FORMATS`.
* ``source`` (optional, default ``import``), ``provenance`` (optional): as ``memory add``.

Every row is checked (paths inside DIR, files readable, one grasp, valid texts) before the
first entry is featurized, so a bad folder changes nothing.

Resuming
--------
Each row's entry id is ``<object slug>-<12 hex digits>``, a sha256 of the row's values and of
the bytes of the files it names (:attr:`FolderRow.entry_id`), so the same row always makes the
same id and a rerun skips the rows whose entries are already in the store (or in its trash:
deleted stays deleted). A changed row or file is a new entry. ``refeaturize`` needs no record
of its own: an entry whose features already come from the backbone is done (``force`` redoes
every entry, each time it runs).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import logging
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from grim.errors import GrimError, InputError, LoadError, MemoryStoreError
from grim.features.backbones import DEFAULT_BACKBONE
from grim.features.text import DEFAULT_TEXT_ENCODER
from grim.types import SOURCES, FeatureCloud, Grasp, MemoryEntry, RGBDView

if TYPE_CHECKING:
    from grim.executor import Executor
    from grim.features.backbones import ImageBackbone
    from grim.features.integration import RefeaturizeReport
    from grim.features.text import TextEncoder
    from grim.memory import MemoryStore

__all__ = [
    "FOLDER_COLUMNS",
    "FOLDER_TABLES",
    "BatchModels",
    "FolderAddReport",
    "FolderRow",
    "ModelSpec",
    "add_from_folder",
    "featurize_item",
    "read_folder",
    "refeaturize_cloud",
    "refeaturize_with",
]

log = logging.getLogger(__name__)

FOLDER_TABLES: tuple[str, ...] = ("tasks.csv", "tasks.json")
"""The row table of a folder: exactly one of these."""
REQUIRED_COLUMNS: tuple[str, ...] = ("cloud", "grasp", "task", "object")
FOLDER_COLUMNS: tuple[str, ...] = (
    *REQUIRED_COLUMNS,
    "grasp_index",
    "grasp_format",
    "source",
    "provenance",
)
MAX_TABLE_BYTES = 16 << 20
"""A row table larger than this (16 MiB) is refused before it is parsed."""
MAX_ROWS = 100_000


# ---- the folder ------------------------------------------------------------------------------


@dataclass(frozen=True)
class FolderRow:
    """One checked row of a folder's table.

    Attributes:
        number: 1-based row number (the header does not count).
        where: ``"tasks.csv row 3"``, the prefix of every message about the row.
        cloud: the cloud file or scene folder (absolute).
        is_scene: ``cloud`` is an RGB-D scene folder.
        grasp: the grasp file (absolute).
        grasp_index: which grasp of the file, or ``None`` (the file holds exactly one).
        grasp_format: its convention.
        task: task text.
        object_name: object name.
        source: one of :data:`grim.types.SOURCES`.
        provenance: notes stored with the entry.
        entry_id: the deterministic id (module docstring).
    """

    number: int
    where: str
    cloud: Path
    is_scene: bool
    grasp: Path
    grasp_index: int | None
    grasp_format: str
    task: str
    object_name: str
    source: str
    provenance: str
    entry_id: str


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40].strip("-")
    return s or "entry"


def _table(folder: Path) -> tuple[str, list[dict[str, Any]]]:
    """``(table file name, raw rows)``."""
    found = [n for n in FOLDER_TABLES if (folder / n).is_file()]
    if len(found) != 1:
        raise LoadError(
            f"{folder}: expected exactly one of {' or '.join(FOLDER_TABLES)}, found "
            + (" and ".join(found) if found else "neither")
        )
    name = found[0]
    path = folder / name
    if path.stat().st_size > MAX_TABLE_BYTES:
        raise LoadError(f"{path}: larger than {MAX_TABLE_BYTES >> 20} MiB")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LoadError(f"{path}: not UTF-8 text (byte {exc.start})") from exc
    if name.endswith(".json"):
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise LoadError(f"{path}: not valid JSON ({type(exc).__name__} at {exc})") from None
        if isinstance(doc, dict) and set(doc) == {"entries"}:
            doc = doc["entries"]
        if not isinstance(doc, list) or not all(isinstance(r, dict) for r in doc):
            raise LoadError(f"{path}: expected a JSON list of objects, one per entry")
        rows: list[dict[str, Any]] = doc
    else:
        try:
            reader = csv.DictReader(io.StringIO(text, newline=""), strict=True)
            header = [c.strip() for c in reader.fieldnames or []]
            unknown = [c for c in header if c not in FOLDER_COLUMNS]
            missing = [c for c in REQUIRED_COLUMNS if c not in header]
            if unknown or missing:
                raise LoadError(
                    f"{path}: the header must name the columns {', '.join(REQUIRED_COLUMNS)} "
                    f"(optional: {', '.join(FOLDER_COLUMNS[len(REQUIRED_COLUMNS) :])})"
                    + (f"; missing {', '.join(missing)}" if missing else "")
                    + (f"; {len(unknown)} unknown column(s)" if unknown else "")
                )
            reader.fieldnames = header
            rows = []
            for rec in reader:
                if None in rec:
                    raise LoadError(f"{name} row {len(rows) + 1}: more values than columns")
                if all(not (v or "").strip() for v in rec.values()):
                    continue  # a blank line
                rows.append(dict(rec))
        except csv.Error as exc:
            raise LoadError(f"{path}: not a readable CSV table (line {reader.line_num})") from exc
    if not rows:
        raise LoadError(f"{path}: holds no entries")
    if len(rows) > MAX_ROWS:
        raise LoadError(f"{path}: {len(rows):,} entries, more than the {MAX_ROWS:,} allowed")
    return name, rows


def _text(rec: Mapping[str, Any], key: str, where: str, default: str | None = None) -> str:
    val = rec.get(key)
    if val is None or (isinstance(val, str) and not val.strip()):
        if default is not None:
            return default
        raise InputError(f"{where}: {key} is missing or empty")
    if not isinstance(val, str):
        raise InputError(f"{where}: {key} must be text, not {type(val).__name__}")
    return val.strip()


def _inside(folder: Path, rel: str, where: str, key: str) -> Path:
    """``folder / rel``, which must exist and lie inside ``folder`` (links resolved)."""
    if Path(rel).is_absolute():
        raise InputError(f"{where}: {key} must be a path relative to the folder")
    path = (folder / rel).resolve()
    if not path.is_relative_to(folder.resolve()):
        raise InputError(f"{where}: {key} leaves the folder")
    if not path.exists():
        raise LoadError(f"{where}: {key} names no file or folder in {folder}")
    return path


def _digest_path(h: Any, path: Path, root: Path) -> None:
    """Feed ``path``'s bytes (a folder: each file's relative name and bytes) to ``h``."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        with f.open("rb") as fp:
            while chunk := fp.read(1 << 20):
                h.update(chunk)
        h.update(b"\0")


def read_folder(folder: Path | str) -> tuple[FolderRow, ...]:
    """The rows of a folder of examples (module docstring), checked as values and paths.

    Raises:
        LoadError: no table, or an unreadable one; a row names a missing file.
        InputError: a row is missing a required value, has a bad one, leaves the folder, or
            repeats another row. Messages name the row and column, never its contents.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise LoadError(f"{folder}: not a folder")
    name, raw = _table(folder)
    from grim.io import GRASP_FORMATS  # the I/O package: open3d loads only when needed

    rows: list[FolderRow] = []
    seen: dict[str, int] = {}
    root = folder.resolve()
    for k, rec in enumerate(raw, start=1):
        where = f"{name} row {k}"
        unknown = [c for c in rec if c not in FOLDER_COLUMNS]
        if unknown:
            raise InputError(
                f"{where}: {len(unknown)} unknown key(s); use {', '.join(FOLDER_COLUMNS)}"
            )
        cloud = _inside(folder, _text(rec, "cloud", where), where, "cloud")
        grasp = _inside(folder, _text(rec, "grasp", where), where, "grasp")
        if grasp.is_dir():
            raise InputError(f"{where}: grasp must be a file, not a folder")
        fmt = _text(rec, "grasp_format", where, "internal")
        if fmt not in GRASP_FORMATS:
            raise InputError(f"{where}: grasp_format must be one of {', '.join(GRASP_FORMATS)}")
        source = _text(rec, "source", where, "import")
        if source not in SOURCES:
            raise InputError(f"{where}: source must be one of {', '.join(SOURCES)}")
        index_val = rec.get("grasp_index")
        index: int | None = None
        if index_val is not None and str(index_val).strip() != "":
            text = str(index_val).strip()
            if isinstance(index_val, bool) or not text.isdigit():
                raise InputError(f"{where}: grasp_index must be a whole number >= 0")
            index = int(text)
        task = _text(rec, "task", where)
        object_name = _text(rec, "object", where)
        cloud_rel = cloud.relative_to(root).as_posix()
        grasp_rel = grasp.relative_to(root).as_posix()
        provenance = _text(
            rec,
            "provenance",
            where,
            f"added by `grim-studio memory add --from-folder` from {cloud_rel} and "
            f"{grasp_rel} ({fmt} grasp" + ("" if index is None else f" {index}") + ")",
        )
        h = hashlib.sha256()
        values = [cloud_rel, grasp_rel, index, fmt, task, object_name, source, provenance]
        h.update(json.dumps(values).encode())
        _digest_path(h, cloud, root)
        _digest_path(h, grasp, root)
        entry_id = f"{_slug(object_name)}-{h.hexdigest()[:12]}"
        if entry_id in seen:
            raise InputError(f"{where}: repeats row {seen[entry_id]} (the same entry twice)")
        seen[entry_id] = k
        rows.append(
            FolderRow(
                number=k,
                where=where,
                cloud=cloud,
                is_scene=cloud.is_dir(),
                grasp=grasp,
                grasp_index=index,
                grasp_format=fmt,
                task=task,
                object_name=object_name,
                source=source,
                provenance=provenance,
                entry_id=entry_id,
            )
        )
    return tuple(rows)


@dataclass(frozen=True, eq=False)
class _AddItem:
    """What a worker needs to featurize one row: the entry as loaded (no features yet) and,
    for a scene folder, its RGB-D view."""

    entry: MemoryEntry
    view: RGBDView | None


def _load_row(row: FolderRow) -> _AddItem:
    """The row's entry without features (and its view), read in the driver."""
    from grim.io import load_cloud, load_grasps, load_scene_folder

    try:
        view = None
        if row.is_scene:
            frame = load_scene_folder(row.cloud)
            if frame.target is None:
                raise InputError(
                    "cloud: the scene folder marks no target object (a mask and scene.json's "
                    "target); name the object's cloud file instead"
                )
            cloud, view = frame.target, frame.view
        else:
            cloud = load_cloud(row.cloud)
        grasps = load_grasps(row.grasp, row.grasp_format)  # type: ignore[arg-type]
        if row.grasp_index is None and len(grasps) != 1:
            raise InputError(
                f"grasp: the file holds {len(grasps)} grasps; say which with grasp_index"
            )
        k = 0 if row.grasp_index is None else row.grasp_index
        if k >= len(grasps):
            raise InputError(f"grasp_index {k}: the file holds {len(grasps)} grasp(s)")
        entry = MemoryEntry(
            id=row.entry_id,
            object_name=row.object_name,
            task=row.task,
            cloud=cloud,
            grasp=Grasp(grasps.poses()[k], float(grasps.widths[k])),
            source=row.source,  # type: ignore[arg-type]
            provenance=row.provenance,
        )
    except GrimError as exc:
        raise type(exc)(f"{row.where}: {exc}") from exc
    return _AddItem(entry, view)


# ---- the models a worker builds ----------------------------------------------------------------


@dataclass(frozen=True)
class ModelSpec:
    """A picklable recipe for the models of a worker (built once per worker).

    Attributes:
        backbone: image backbone name (:func:`grim.features.get_backbone`).
        text_encoder: text encoder name, or ``None`` where no task is embedded (refeaturize).
        device: torch device of both.
        n_virtual_views: rendered views per cloud (object clouds come without posed images).
    """

    backbone: str = DEFAULT_BACKBONE
    text_encoder: str | None = DEFAULT_TEXT_ENCODER
    device: str = "cpu"
    n_virtual_views: int = 6

    def build(self) -> BatchModels:
        from grim.features import get_backbone, get_text_encoder

        return BatchModels(
            get_backbone(self.backbone, device=self.device),
            None
            if self.text_encoder is None
            else get_text_encoder(self.text_encoder, device=self.device),
            self.n_virtual_views,
        )


@dataclass(frozen=True, eq=False)
class BatchModels:
    """The models one worker holds (:meth:`ModelSpec.build`)."""

    backbone: ImageBackbone
    text_encoder: TextEncoder | None
    n_virtual_views: int


# ---- worker tasks (top-level, so that they pickle by name) ------------------------------------


def featurize_item(models: BatchModels, item: _AddItem) -> MemoryEntry:
    """A worker's part of ``add --from-folder``: the entry with features (lifted from its
    scene's view, else from rendered views) and its task embedding."""
    from grim.features.integration import strip_features
    from grim.features.lifting import featurize_cloud
    from grim.retrieve import entry_task_embedding

    e = item.entry
    cloud = e.cloud
    if item.view is not None:
        cloud = featurize_cloud(strip_features(cloud), models.backbone, views=[item.view])
    elif cloud.features is None or cloud.feature_model != models.backbone.id:
        cloud = featurize_cloud(
            strip_features(cloud), models.backbone, n_virtual_views=models.n_virtual_views
        )
    if models.text_encoder is None:
        raise InputError("featurize_item: the models hold no text encoder")
    emb = entry_task_embedding(e.task, e.object_name, models.text_encoder)
    return dataclasses.replace(
        e, cloud=cloud, task_embedding=emb, text_model=str(models.text_encoder.id)
    )


def refeaturize_cloud(models: BatchModels, cloud: FeatureCloud) -> FeatureCloud:
    """A worker's part of ``refeaturize``: the cloud with new features from rendered views."""
    from grim.features.integration import strip_features
    from grim.features.lifting import featurize_cloud

    return featurize_cloud(
        strip_features(cloud), models.backbone, n_virtual_views=models.n_virtual_views
    )


# ---- drivers (the one writer) ----------------------------------------------------------------


@dataclass(frozen=True)
class FolderAddReport:
    """What :func:`add_from_folder` did.

    Attributes:
        added: ids committed by this run, in row order.
        present: ids of rows already in the store (an earlier run committed them).
        in_trash: ids of rows whose entries were deleted since (left deleted).
        rows: rows in the folder.
    """

    added: tuple[str, ...]
    present: tuple[str, ...]
    in_trash: tuple[str, ...]
    rows: int


def _default_executor() -> Executor:
    from grim.executor import LocalExecutor

    return LocalExecutor(1)


def add_from_folder(
    store: MemoryStore | Path,
    rows: Sequence[FolderRow],
    *,
    executor: Executor | None = None,
    models: ModelSpec | None = None,
    featurize: bool = True,
    on_entry: Callable[[MemoryEntry], None] | None = None,
) -> FolderAddReport:
    """Add the entries of ``rows`` (:func:`read_folder`) that ``store`` lacks.

    ``store`` is a store, or the folder of one (created, when it holds none, only once every
    row has passed its checks). Every missing row is loaded and checked first (nothing is
    written when one is bad); then
    ``executor`` featurizes them (with ``models``; ``featurize=False`` stores them as loaded)
    and each comes back, in row order, to be committed here with :meth:`MemoryStore.add`
    -- one entry per commit, so a killed run keeps all it finished. ``on_entry`` is called
    after each commit.
    """
    from grim.memory import MemoryStore

    opened: MemoryStore | None = None
    if isinstance(store, MemoryStore):
        opened = store
    else:
        try:
            opened = MemoryStore(store, create=False)
        except MemoryStoreError:
            opened = None  # no store there yet: made below, after the checks
    live = set() if opened is None else set(opened.ids())
    trash = set() if opened is None else set(opened.deleted_ids())
    present = tuple(r.entry_id for r in rows if r.entry_id in live)
    in_trash = tuple(r.entry_id for r in rows if r.entry_id in trash)
    todo = [r for r in rows if r.entry_id not in live and r.entry_id not in trash]
    for row in todo:
        _load_row(row)  # check every row before the first is featurized or written
    target = opened if opened is not None else MemoryStore(Path(store), create=True)  # type: ignore[arg-type]
    added: list[str] = []

    def commit(entry: MemoryEntry) -> None:
        target.add(entry)
        added.append(entry.id)
        log.info("added %s (%d of %d to do)", entry.id, len(added), len(todo))
        if on_entry is not None:
            on_entry(entry)

    items: Iterator[_AddItem] = (_load_row(r) for r in todo)  # loaded again, one at a time
    if not featurize:
        for item in items:
            commit(item.entry)
    elif todo:
        ex = executor if executor is not None else _default_executor()
        spec = models if models is not None else ModelSpec()
        with closing(ex.imap(spec.build, featurize_item, items)) as results:
            for entry in results:
                commit(entry)
    return FolderAddReport(tuple(added), present, in_trash, len(rows))


def refeaturize_with(
    store: MemoryStore,
    models: ModelSpec,
    *,
    executor: Executor | None = None,
    force: bool = False,
    on_entry: Callable[[str], None] | None = None,
    model_id: str | None = None,
) -> RefeaturizeReport:
    """Re-featurize the entries of ``store`` whose features are not ``models.backbone``'s (every
    entry with ``force``) on ``executor``; each comes back in id order and is committed here as
    a new revision (``correct(..., expected_revision=...)``: an entry changed meanwhile is an
    error, never overwritten). ``on_entry(id)`` is called for every entry, done or skipped.
    An interrupted run rerun (without ``force``) redoes only the entries not yet committed.
    ``model_id``: the backbone's id where the caller has built it (else it is built here once,
    which also checks the name before any work).
    """
    from grim.features.backbones import get_backbone
    from grim.features.integration import RefeaturizeReport

    if model_id is None:
        model_id = str(get_backbone(models.backbone, device=models.device).id)  # fails early
    summaries = store.summaries()
    todo = [s for s in summaries if force or s.feature_model != model_id]
    skipped = tuple(s.id for s in summaries if not (force or s.feature_model != model_id))
    for eid in skipped:
        if on_entry is not None:
            on_entry(eid)
    revisions: dict[str, int] = {}

    def clouds() -> Iterator[FeatureCloud]:
        for s in todo:
            entry = store.get(s.id)
            revisions[s.id] = entry.revision
            yield entry.cloud

    changed: list[str] = []
    ex = executor if executor is not None else _default_executor()
    spec = dataclasses.replace(models, text_encoder=None)
    if todo:
        with closing(ex.imap(spec.build, refeaturize_cloud, clouds())) as results:
            for s, cloud in zip(todo, results, strict=False):
                store.correct(s.id, cloud=cloud, expected_revision=revisions[s.id])
                changed.append(s.id)
                log.info("re-featurized %s (%d of %d to do)", s.id, len(changed), len(todo))
                if on_entry is not None:
                    on_entry(s.id)
    return RefeaturizeReport(tuple(changed), skipped, model_id)
