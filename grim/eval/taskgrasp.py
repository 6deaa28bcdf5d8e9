"""Reader for the official TaskGrasp dataset layout (Murali et al., CoRL 2020).

The layout (``<root>`` is the dataset folder the TaskGrasp code calls ``base_dir/folder_dir``)::

    <root>/
      task1_results.txt          stage 1: is task T possible with object O at all?
      task2_results.txt          stage 2: is grasp G of object O suitable for task T?
      misc.pkl                   [class->instances, class->instances, object->class name,
                                  object->WordNet class]   (Python 2 pickle)
      class_list.pkl             the WordNet class names (optional here)
      splits_final/{i,o,t}/{0,1,2,3}/{train,test,val}_split.txt
      scans/<object>/fused_pc_clean.npy          (N, 6) xyz (m) + rgb, the fused frame
      scans/<object>/grasps/<id>/grasp.npy       (4, 4), object-centred, approach +x

Line grammars (from ``gcngrasp/utils/splits.py`` of the TaskGrasp code):

* ``task1_results.txt``: ``<object>-<task>-<label>``, label one of ``True``, ``Weak True``,
  ``False``, ``Weak False`` (e.g. ``018_mug-pour-Weak True``). Object ids and tasks contain no
  ``-``; tasks may contain spaces (``pick up``).
* ``task2_results.txt`` and every ``*_split.txt``: ``<object>-<grasp id>-<task>:<label>``, label
  one of ``1``, ``-1``, ``0``, ``-2``; **only** ``1`` is a positive (``parse_line``:
  ``label == 1``). A split file holds the task-2 lines of its part plus, for every object-task
  pair that stage 1 rejected (``False`` / ``Weak False``), 25 lines with label ``-1``
  (``get_task1_hits``). The split files are shipped with the dataset and are read, never
  regenerated. (The TaskGrasp code drops the last line of ``task2_results.txt`` before
  splitting; this reader reads split files, so that quirk does not matter here. Blank lines are
  skipped.)
* The held-out item of a split is implied by its test lines: the object instances (``i``), the
  WordNet classes of the objects via ``misc.pkl`` (``o``), or the tasks (``t``).

Evaluation pairs: the TaskGrasp metrics (``gcngrasp/utils/eval_metrics.py``) keep only the
object-task pairs that stage 1 accepted (``True`` or ``Weak True``); :meth:`TaskGraspDataset.
test_pairs` does the same, so the stage-1-rejected all-negative pairs are not scored at all.

``misc.pkl`` is the dataset's own file and is unpickled (``encoding="latin1"``) as the TaskGrasp
code does; nothing else here, and nothing a user uploads, is ever unpickled.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Literal, get_args

import numpy as np

from grim._validate import readonly
from grim.errors import InputError, LoadError

SplitMode = Literal["i", "o", "t"]
"""``i`` held-out instances, ``o`` held-out object classes, ``t`` held-out tasks."""
SPLIT_MODES: tuple[str, ...] = get_args(SplitMode)
FOLDS: tuple[int, ...] = (0, 1, 2, 3)
SplitPart = Literal["train", "test", "val"]
SPLIT_PARTS: tuple[str, ...] = get_args(SplitPart)

TASK1_LABELS: tuple[str, ...] = ("True", "Weak True", "False", "Weak False")
TASK1_ACCEPTED: frozenset[str] = frozenset({"True", "Weak True"})
TASK2_LABELS: tuple[int, ...] = (1, -1, 0, -2)
POSITIVE_LABEL = 1

SPLIT_DIR = "splits_final"
SCANS_DIR = "scans"

_TASK1_RE = re.compile(r"^([^-]+)-([^-]+)-(True|Weak True|False|Weak False)$")
_TASK2_RE = re.compile(r"^([^-:]+)-(\d+)-([^-:]+):(-?\d+)$")


def _read_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise LoadError(f"{path}: file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise LoadError(f"{path}: cannot read ({exc})") from exc
    return [(i, ln.strip()) for i, ln in enumerate(text.splitlines(), start=1) if ln.strip()]


# ---- stage-1 labels --------------------------------------------------------------------------


def read_task1_results(path: Path | str) -> dict[tuple[str, str], str]:
    """Parse ``task1_results.txt``: ``(object, task) -> label`` (one of :data:`TASK1_LABELS`).

    Raises:
        LoadError: naming the file and line of a malformed or contradictory line.
    """
    path = Path(path)
    out: dict[tuple[str, str], str] = {}
    for lineno, line in _read_lines(path):
        m = _TASK1_RE.match(line)
        if m is None:
            raise LoadError(
                f"{path}:{lineno}: expected 'object-task-label' with label one of "
                f"{', '.join(TASK1_LABELS)}; got {line!r}"
            )
        key = (m.group(1), m.group(2))
        if key in out and out[key] != m.group(3):
            raise LoadError(
                f"{path}:{lineno}: {key[0]}-{key[1]} labelled {m.group(3)!r} here but "
                f"{out[key]!r} earlier"
            )
        out[key] = m.group(3)
    return out


# ---- grasp labels (task2_results.txt and split files) ----------------------------------------


@dataclass(frozen=True, eq=False)
class GraspLabels:
    """The lines of a ``task2_results.txt`` or ``*_split.txt``, batched.

    Attributes:
        object_ids: object instance per line, length N.
        tasks: task per line, length N.
        grasp_ids: ``(N,)`` int64 grasp ids (``scans/<object>/grasps/<id>``).
        labels: ``(N,)`` int8 raw labels, each one of :data:`TASK2_LABELS`.
        source: the file they were read from (for messages).
    """

    object_ids: tuple[str, ...]
    tasks: tuple[str, ...]
    grasp_ids: np.ndarray
    labels: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.object_ids)
        if len(self.tasks) != n:
            raise InputError(f"GraspLabels: {n} object ids but {len(self.tasks)} tasks")
        gid = np.asarray(self.grasp_ids, dtype=np.int64).reshape(-1)
        lab = np.asarray(self.labels, dtype=np.int8).reshape(-1)
        if len(gid) != n or len(lab) != n:
            raise InputError(f"GraspLabels: grasp_ids and labels need {n} entries")
        if n and not np.isin(lab, TASK2_LABELS).all():
            raise InputError(f"GraspLabels: labels must be one of {TASK2_LABELS}")
        object.__setattr__(self, "grasp_ids", readonly(gid))
        object.__setattr__(self, "labels", readonly(lab))

    def __len__(self) -> int:
        return len(self.object_ids)

    @property
    def positive(self) -> np.ndarray:
        """``(N,)`` bool, True where the label is ``1``."""
        return self.labels == POSITIVE_LABEL

    def pairs(self) -> list[LabelledPair]:
        """One :class:`LabelledPair` per object-task pair, in first-seen order, candidates
        sorted by grasp id."""
        groups: dict[tuple[str, str], list[int]] = {}
        for i, key in enumerate(zip(self.object_ids, self.tasks, strict=True)):
            groups.setdefault(key, []).append(i)
        out = []
        for (obj, task), rows in groups.items():
            idx = np.asarray(rows)
            idx = idx[np.argsort(self.grasp_ids[idx], kind="stable")]
            out.append(LabelledPair(obj, task, self.grasp_ids[idx], self.labels[idx]))
        return out


@dataclass(frozen=True, eq=False)
class LabelledPair:
    """The labelled candidates of one object-task pair.

    Attributes:
        object_id: TaskGrasp object instance (``"018_mug"``).
        task: TaskGrasp task (``"pour"``).
        grasp_ids: ``(K,)`` int64 grasp ids, increasing.
        raw_labels: ``(K,)`` int8 labels as in the file (:data:`TASK2_LABELS`).
    """

    object_id: str
    task: str
    grasp_ids: np.ndarray
    raw_labels: np.ndarray

    @property
    def labels(self) -> np.ndarray:
        """``(K,)`` bool, True where the raw label is ``1`` (the only positive)."""
        return np.asarray(self.raw_labels) == POSITIVE_LABEL

    def __len__(self) -> int:
        return int(len(self.grasp_ids))


def read_grasp_labels(path: Path | str) -> GraspLabels:
    """Parse a ``task2_results.txt`` or ``*_split.txt`` (``object-graspid-task:label``).

    Identical repeated lines are kept once; the same grasp with two different labels is an
    error.

    Raises:
        LoadError: naming the file and line of a malformed or contradictory line.
    """
    path = Path(path)
    objs: list[str] = []
    tasks: list[str] = []
    gids: list[int] = []
    labs: list[int] = []
    seen: dict[tuple[str, int, str], tuple[int, int]] = {}
    for lineno, line in _read_lines(path):
        m = _TASK2_RE.match(line)
        label = int(m.group(4)) if m is not None else None
        if m is None or label not in TASK2_LABELS:
            raise LoadError(
                f"{path}:{lineno}: expected 'object-graspid-task:label' with label one of "
                f"{', '.join(map(str, TASK2_LABELS))}; got {line!r}"
            )
        key = (m.group(1), int(m.group(2)), m.group(3))
        if key in seen:
            first_line, first_label = seen[key]
            if first_label != label:
                raise LoadError(
                    f"{path}:{lineno}: {key[0]}-{key[1]}-{key[2]} labelled {label} here but "
                    f"{first_label} on line {first_line}"
                )
            continue
        seen[key] = (lineno, label)
        objs.append(key[0])
        gids.append(key[1])
        tasks.append(key[2])
        labs.append(label)
    return GraspLabels(
        tuple(objs),
        tuple(tasks),
        np.asarray(gids, dtype=np.int64),
        np.asarray(labs, dtype=np.int8),
        source=str(path),
    )


# ---- misc.pkl --------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskGraspMisc:
    """The maps in ``misc.pkl``.

    Attributes:
        class_to_instances: WordNet class (``"mug.n.04"``) -> its object instances.
        object_to_class_name: object instance -> plain class name (``"mug"``).
        object_to_wordnet: object instance -> WordNet class; the map the TaskGrasp code uses
            for held-out classes and the class mAP.
    """

    class_to_instances: Mapping[str, tuple[str, ...]]
    object_to_class_name: Mapping[str, str]
    object_to_wordnet: Mapping[str, str]

    def class_aliases(self, object_id: str) -> frozenset[str]:
        """Every name the class of ``object_id`` goes by, lower-case, ``_`` read as a space:
        the WordNet lemma (``frying_pan.n.01`` -> ``frying pan``), and the class name and
        instance-id suffix of every instance of that class (``234_skillet`` -> ``skillet``).

        Used to hold a class out of a memory whose entries name objects in free text; erring
        towards more names makes the held-out setting stricter, never looser.
        """
        if object_id not in self.object_to_wordnet:
            raise InputError(f"object {object_id!r} is not in misc.pkl")
        wn = self.object_to_wordnet[object_id]
        names = {wn.split(".")[0]}
        for inst in set(self.class_to_instances.get(wn, ())) | {object_id}:
            if inst in self.object_to_class_name:
                names.add(self.object_to_class_name[inst])
            names.add(inst.split("_", 1)[1] if "_" in inst else inst)
        return frozenset(n.replace("_", " ").strip().lower() for n in names if n.strip())


def load_misc(path: Path | str) -> TaskGraspMisc:
    """Load TaskGrasp's ``misc.pkl`` (a Python 2 pickle; ``encoding="latin1"``).

    This unpickles: call it only on the dataset's own file, never on an upload.

    Raises:
        LoadError: when the file is missing or does not hold the four expected dicts.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            obj = pickle.load(f, encoding="latin1")  # the dataset's own file, trusted
    except FileNotFoundError as exc:
        raise LoadError(f"{path}: file not found") from exc
    except Exception as exc:
        raise LoadError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from exc
    if (
        not isinstance(obj, (list, tuple))
        or len(obj) != 4
        or not all(isinstance(d, dict) for d in obj)
    ):
        raise LoadError(
            f"{path}: expected a list of 4 dicts (class->instances x2, object->class name, "
            f"object->WordNet class); got {type(obj).__name__}"
        )
    c2i, _, o2name, o2wn = obj
    for name, d in (("object->class name", o2name), ("object->WordNet class", o2wn)):
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in d.items()):
            raise LoadError(f"{path}: the {name} dict must map strings to strings")
    if not all(isinstance(k, str) and isinstance(v, (list, tuple)) for k, v in c2i.items()):
        raise LoadError(f"{path}: the class->instances dict must map strings to lists")
    return TaskGraspMisc(
        class_to_instances=MappingProxyType({k: tuple(map(str, v)) for k, v in c2i.items()}),
        object_to_class_name=MappingProxyType(dict(o2name)),
        object_to_wordnet=MappingProxyType(dict(o2wn)),
    )


# ---- the dataset -----------------------------------------------------------------------------


def check_split(mode: str, fold: int) -> None:
    """Raise :class:`InputError` unless ``mode``/``fold`` name a shipped split."""
    if mode not in SPLIT_MODES:
        raise InputError(
            f"split {mode!r}: use one of {', '.join(SPLIT_MODES)} "
            "(i held-out instances, o held-out classes, t held-out tasks)"
        )
    if fold not in FOLDS:
        raise InputError(f"fold {fold!r}: use one of {', '.join(map(str, FOLDS))}")


def split_path(root: Path | str, mode: str, fold: int, part: str = "test") -> Path:
    """``<root>/splits_final/<mode>/<fold>/<part>_split.txt``."""
    check_split(mode, fold)
    if part not in SPLIT_PARTS:
        raise InputError(f"split part {part!r}: use one of {', '.join(SPLIT_PARTS)}")
    return Path(root) / SPLIT_DIR / mode / str(fold) / f"{part}_split.txt"


def name_words(name: str) -> tuple[str, ...]:
    """``name`` as lower-case words, ``_`` and ``-`` read as spaces (``"Frying_pan"`` ->
    ``("frying", "pan")``)."""
    return tuple(str(name).lower().replace("_", " ").replace("-", " ").split())


def _contains_run(words: tuple[str, ...], run: tuple[str, ...]) -> bool:
    n = len(run)
    return n > 0 and any(words[i : i + n] == run for i in range(len(words) - n + 1))


@dataclass(frozen=True)
class HeldOut:
    """What the memory must not contain while one pair is evaluated.

    Attributes:
        object_names: names of the held-out object class (lower-case; empty = none), see
            :meth:`TaskGraspMisc.class_aliases`.
        tasks: task texts to exclude (empty = none).
    """

    object_names: frozenset[str] = field(default_factory=frozenset)
    tasks: frozenset[str] = field(default_factory=frozenset)

    def excludes_object(self, object_name: str) -> bool:
        """True when a memory entry named ``object_name`` belongs to the held-out class: one
        of :attr:`object_names` occurs in it as whole words (``"ceramic coffee mug"`` is a
        ``"mug"``; ``"saucepan"`` is not a ``"pan"``). Matching whole words rather than whole
        names errs towards holding out more, which keeps the setting honest."""
        words = name_words(object_name)
        return any(_contains_run(words, name_words(n)) for n in self.object_names)

    def excludes_task(self, task: str) -> bool:
        """True when a memory entry's task text contains a held-out task as whole words
        (``"pour water"`` is a ``"pour"``), case and spacing ignored."""
        words = name_words(task)
        return any(_contains_run(words, name_words(t)) for t in self.tasks)

    def excluded_names(
        self, object_names: Iterable[str], tasks: Iterable[str]
    ) -> tuple[list[str], list[str]]:
        """The memory's own object names and task texts (``object_names`` / ``tasks``, one per
        entry) that the held-out setting removes, ready to pass as exact-match exclusions to
        retrieval (``exclude_objects`` / ``exclude_tasks``)."""
        objs = sorted({n for n in object_names if self.excludes_object(n)})
        tsks = sorted({t for t in tasks if self.excludes_task(t)} | set(self.tasks))
        return objs, tsks


@dataclass(frozen=True)
class TaskGraspDataset:
    """An official TaskGrasp folder, opened (labels and maps read, scans read on demand).

    Attributes:
        root: the dataset folder.
        misc: its ``misc.pkl``.
        task1: ``task1_results.txt`` parsed, or ``None`` when the file is absent (then every
            pair of a split is evaluated, as the TaskGrasp code's "unfiltered" metrics do).
    """

    root: Path
    misc: TaskGraspMisc
    task1: Mapping[tuple[str, str], str] | None

    @classmethod
    def open(cls, root: Path | str) -> TaskGraspDataset:
        """Open ``root``; it needs ``misc.pkl``, ``scans/`` and ``splits_final/``.

        Raises:
            LoadError: naming what is missing.
        """
        root = Path(root)
        if not root.is_dir():
            raise LoadError(f"{root}: not a folder (expected the TaskGrasp dataset root)")
        missing = [n for n in ("misc.pkl", SCANS_DIR, SPLIT_DIR) if not (root / n).exists()]
        if missing:
            raise LoadError(
                f"{root}: not a TaskGrasp dataset folder, missing {', '.join(missing)} "
                "(expected task1_results.txt, misc.pkl, scans/, splits_final/)"
            )
        t1 = root / "task1_results.txt"
        task1 = MappingProxyType(read_task1_results(t1)) if t1.exists() else None
        return cls(root=root, misc=load_misc(root / "misc.pkl"), task1=task1)

    def scan_dir(self, object_id: str) -> Path:
        """``<root>/scans/<object_id>`` (checked to exist)."""
        d = self.root / SCANS_DIR / object_id
        if not d.is_dir():
            raise LoadError(f"{d}: scan folder of {object_id!r} not found")
        return d

    def split(self, mode: str, fold: int, part: str = "test") -> GraspLabels:
        """The lines of one shipped split file."""
        return read_grasp_labels(split_path(self.root, mode, fold, part))

    def available_folds(self, mode: str) -> tuple[int, ...]:
        """Folds of ``mode`` whose ``test_split.txt`` exists."""
        return tuple(f for f in FOLDS if split_path(self.root, mode, f).is_file())

    def test_pairs(self, mode: str, fold: int) -> list[LabelledPair]:
        """The object-task pairs of a split's test part that stage 1 accepted (all when
        ``task1_results.txt`` is absent), candidates sorted by grasp id.

        Raises:
            LoadError: when a test object is unknown to ``misc.pkl``.
        """
        labels = self.split(mode, fold, "test")
        unknown = sorted(set(labels.object_ids) - set(self.misc.object_to_wordnet))
        if unknown:
            raise LoadError(
                f"{labels.source}: {len(unknown)} objects are not in misc.pkl, e.g. {unknown[:5]}"
            )
        pairs = labels.pairs()
        if self.task1 is not None:
            pairs = [p for p in pairs if self.task1.get((p.object_id, p.task)) in TASK1_ACCEPTED]
        return pairs

    def held_out(self, mode: str, pair: LabelledPair | tuple[str, str]) -> HeldOut:
        """What the memory must exclude for ``pair`` under ``mode``: the object's class
        (``o``), the task (``t``), nothing (``i``)."""
        check_split(mode, 0)
        obj, task = (pair.object_id, pair.task) if isinstance(pair, LabelledPair) else pair
        if mode == "o":
            return HeldOut(object_names=self.misc.class_aliases(obj))
        if mode == "t":
            return HeldOut(tasks=frozenset({task}))
        return HeldOut()


def group_by_object(pairs: Iterable[LabelledPair]) -> dict[str, list[LabelledPair]]:
    """``object_id -> its pairs``, in first-seen order."""
    out: dict[str, list[LabelledPair]] = {}
    for p in pairs:
        out.setdefault(p.object_id, []).append(p)
    return out


def scan_grasp_ids(scan_dir: Path | str) -> tuple[int, ...]:
    """The grasp ids under ``<scan>/grasps/`` (folders named by integers), increasing."""
    d = Path(scan_dir) / "grasps"
    if not d.is_dir():
        raise LoadError(f"{d}: no grasps folder")
    return tuple(sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()))


def format_task1_line(object_id: str, task: str, label: str) -> str:
    """One ``task1_results.txt`` line (for writing fixtures in the official grammar)."""
    if label not in TASK1_LABELS:
        raise InputError(f"task1 label {label!r}: use one of {', '.join(TASK1_LABELS)}")
    return f"{object_id}-{task}-{label}"


def format_grasp_line(object_id: str, grasp_id: int, task: str, label: int) -> str:
    """One ``task2_results.txt`` / split line (for writing fixtures in the official grammar)."""
    if label not in TASK2_LABELS:
        raise InputError(f"task2 label {label!r}: use one of {TASK2_LABELS}")
    return f"{object_id}-{int(grasp_id)}-{task}:{int(label)}"


def object_class_names(misc: TaskGraspMisc, object_ids: Sequence[str]) -> dict[str, str]:
    """``object_id -> WordNet class`` for ``object_ids`` (a :class:`LoadError` if unknown)."""
    missing = [o for o in object_ids if o not in misc.object_to_wordnet]
    if missing:
        raise LoadError(f"misc.pkl has no class for {missing[:5]}")
    return {o: misc.object_to_wordnet[o] for o in object_ids}
