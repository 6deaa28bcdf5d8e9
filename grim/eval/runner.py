"""The TaskGrasp evaluation runner: score every test pair of a shipped split, resumably.

For each object-task pair of a split/fold's test part (:meth:`TaskGraspDataset.test_pairs`),
the object's annotated grasps (25 in TaskGrasp) are the candidates and a *scorer* gives each a
score; :mod:`grim.eval.metrics` turns the scores and labels into both metric families.

* Scorers implement :class:`PairScorer` (``score_pair(scan, task, held_out) -> (K,) scores``
  for the scan's grasps in grasp-id order). ``random`` is built in; ``grim``, ``no-semantic``
  (geometry-only alignment) and ``no-refine`` run the GRIM pipeline (:mod:`grim.eval.scorers`).
* Held-out settings: under ``o`` the memory holds no entry of the test object's class, under
  ``t`` none of the test task (:class:`~grim.eval.taskgrasp.HeldOut`); ``i`` uses all of it.
* Work is split by object over the workers of an executor (:mod:`grim.executor`: local
  ``spawn`` processes, or Ray actors), with a progress bar on stderr; each object's result
  comes back to this process, in job order, and is written as JSON to
  ``<out>/cache/<method>/<split>/<fold>/<object>.json`` (atomically) as soon as it is back, so
  an interrupted run resumes where it stopped. A cached file is reused only when its scorer
  fingerprint and its pairs match the request.
"""

from __future__ import annotations

import json
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grim._atomic import atomic_write
from grim.errors import InputError, LoadError, PipelineError
from grim.eval.metrics import (
    PairResult,
    SeededSummary,
    TaskGraspMetrics,
    evaluate_pairs,
    random_baseline,
)
from grim.eval.records import METHODS as METHODS
from grim.eval.records import Method as Method
from grim.eval.records import PairScore as PairScore
from grim.eval.records import PairScorer as PairScorer
from grim.eval.taskgrasp import (
    FOLDS,
    HeldOut,
    TaskGraspDataset,
    check_split,
    group_by_object,
)
from grim.executor import Executor, LocalExecutor, WorkerLostError

CACHE_SCHEMA = 1


# ---- scorers ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanStub:
    """What a scorer that needs no scan receives: the object id and its grasp ids."""

    object_id: str
    grasp_ids: np.ndarray


class RandomScorer:
    """Uniform ``[0, 1)`` scores, seeded per ``(seed, object, task)`` so that a result does not
    depend on the order or the process that computed it."""

    needs_scan = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)

    def fingerprint(self) -> dict[str, Any]:
        return {"method": "random", "seed": self.seed}

    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> PairScore:
        key = zlib.crc32(f"{self.seed}|{scan.object_id}|{task}".encode())
        rng = np.random.default_rng([self.seed, key])
        return PairScore(rng.random(len(scan.grasp_ids)))


@dataclass(frozen=True)
class ScorerSpec:
    """A picklable recipe for a scorer, built once per worker process.

    Attributes:
        method: one of :data:`METHODS`.
        memory_dir: the memory store folder (pipeline methods).
        seed: seed of the ``random`` method.
        options: keyword arguments for :class:`grim.eval.scorers.GrimScorer` (``backbone``,
            ``cache_dir``, ``max_points``, ``n_virtual_views`` ...).
    """

    method: str
    memory_dir: str | None = None
    seed: int = 0
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"method {self.method!r}: use one of {', '.join(METHODS)}")
        if self.method != "random" and not self.memory_dir:
            raise InputError(f"method {self.method!r} needs a memory folder (--memory DIR)")

    def build(self) -> PairScorer:
        if self.method == "random":
            return RandomScorer(self.seed)
        from grim.eval.scorers import GrimScorer  # the pipeline, imported only when used

        return GrimScorer(Path(str(self.memory_dir)), self.method, **dict(self.options))


ScorerFactory = Callable[[], PairScorer]
"""A picklable zero-argument callable returning a scorer (a :class:`ScorerSpec`'s ``build``,
or any top-level function) -- it runs once in each worker process."""


# ---- per-object work -------------------------------------------------------------------------


@dataclass(frozen=True)
class JobPair:
    """One pair to score (picklable).

    Attributes:
        task: the task.
        grasp_ids: the labelled candidates' grasp ids.
        raw_labels: their labels as in the split file.
        held_out: what the memory must exclude for this pair.
    """

    task: str
    grasp_ids: tuple[int, ...]
    raw_labels: tuple[int, ...]
    held_out: HeldOut


@dataclass(frozen=True)
class ObjectJob:
    """The pairs of one object to score (picklable).

    Attributes:
        root: the dataset folder.
        object_id: the object (``scans/<object_id>``).
        mode: the split mode (``i``, ``o``, ``t``).
        pairs: its pairs.
    """

    root: str
    object_id: str
    mode: str
    pairs: tuple[JobPair, ...]


def _cache_path(out: Path, method: str, mode: str, fold: int, object_id: str) -> Path:
    return out / "cache" / method / mode / str(fold) / f"{object_id}.json"


def _request_key(job: ObjectJob) -> list[list[Any]]:
    return [
        [
            p.task,
            list(p.grasp_ids),
            list(p.raw_labels),
            sorted(p.held_out.object_names),
            sorted(p.held_out.tasks),
        ]
        for p in job.pairs
    ]


def _load_scan(root: str, object_id: str) -> Any:
    from grim.io import load_taskgrasp_scan  # the I/O package (point clouds, TaskGrasp scans)

    return load_taskgrasp_scan(Path(root) / "scans" / object_id)


def _scan_grasp_ids(scan: Any, k: int) -> np.ndarray:
    ids = getattr(scan, "grasp_ids", None)
    return np.arange(k) if ids is None else np.asarray(ids, dtype=np.int64)


def _as_pair_score(raw: PairScore | np.ndarray) -> PairScore:
    return raw if isinstance(raw, PairScore) else PairScore(np.asarray(raw, dtype=np.float64))


def score_object(job: ObjectJob, scorer: PairScorer) -> dict[str, Any]:
    """Score every pair of ``job`` with ``scorer``; the JSON-able cache record.

    The scorer answers for all the scan's grasps; the pair's candidates (its grasp ids) are
    picked from that by id.

    Raises:
        PipelineError: when a scorer returns the wrong number of scores or non-finite ones,
            or a labelled grasp id is missing from the scan.
    """
    t0 = time.perf_counter()
    all_ids = sorted({i for p in job.pairs for i in p.grasp_ids})
    if scorer.needs_scan:
        scan = _load_scan(job.root, job.object_id)
        n = len(scan.grasps) if hasattr(scan, "grasps") else len(all_ids)
        scan_ids = _scan_grasp_ids(scan, n)
    else:
        scan_ids = np.asarray(all_ids, dtype=np.int64)
        scan = ScanStub(job.object_id, scan_ids)
    where = {int(g): i for i, g in enumerate(scan_ids)}
    records = []
    for pair in job.pairs:
        task, ids, held = pair.task, pair.grasp_ids, pair.held_out
        missing = [g for g in ids if g not in where]
        if missing:
            raise PipelineError(
                f"{job.object_id}: labelled grasp ids {missing[:5]} are not in the scan "
                f"(it has ids {scan_ids.min()}..{scan_ids.max()})"
            )
        ts = time.perf_counter()
        res = _as_pair_score(scorer.score_pair(scan, task, held))
        sc = np.asarray(res.scores, dtype=np.float64).reshape(-1)
        if sc.shape != (len(scan_ids),) or not np.all(np.isfinite(sc)):
            raise PipelineError(
                f"{job.object_id}/{task}: the scorer returned {sc.shape} scores "
                f"({int(np.count_nonzero(~np.isfinite(sc)))} non-finite); expected "
                f"{len(scan_ids)} finite ones"
            )
        pick = np.array([where[g] for g in ids])
        records.append(
            {
                "task": task,
                "grasp_ids": list(ids),
                "labels": list(pair.raw_labels),
                "scores": sc[pick].tolist(),
                "held_out": {
                    "object_names": sorted(held.object_names),
                    "tasks": sorted(held.tasks),
                },
                "seconds": time.perf_counter() - ts,
                "info": _jsonable(dict(res.info)),
            }
        )
    return {
        "schema": CACHE_SCHEMA,
        "object_id": job.object_id,
        "mode": job.mode,
        "fingerprint": scorer.fingerprint(),
        "request": _request_key(job),
        "pairs": records,
        "seconds": time.perf_counter() - t0,
    }


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: np.asarray(o).tolist()))


def _score_task(scorer: PairScorer, job: ObjectJob) -> dict[str, Any]:
    """A worker's task (:mod:`grim.executor`): :func:`score_object` with the scorer it built."""
    return score_object(job, scorer)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file, fsync and rename (never half-written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(obj).encode())


# ---- a run -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FoldResult:
    """The scored pairs and metrics of one (method, split, fold).

    Attributes:
        method: the method name.
        split: ``i``, ``o`` or ``t``.
        fold: the fold index.
        pairs: the scored pairs.
        metrics: both metric families on ``pairs``.
        random: the uniform-random baseline on the same labels (5 seeds).
        infos: per pair ``(object, task) -> the scorer's extras``.
        seconds: scoring time summed over objects (from the cache records).
        reused: objects whose result came from the cache.
    """

    method: str
    split: str
    fold: int
    pairs: tuple[PairResult, ...]
    metrics: TaskGraspMetrics
    random: SeededSummary
    infos: Mapping[tuple[str, str], Mapping[str, Any]]
    seconds: float
    reused: int


def _read_cache(path: Path, fingerprint: dict[str, Any], job: ObjectJob) -> dict[str, Any] | None:
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (
        not isinstance(rec, dict)
        or rec.get("schema") != CACHE_SCHEMA
        or rec.get("fingerprint") != _jsonable(fingerprint)
        or rec.get("request") != _request_key(job)
    ):
        return None
    return rec


def _jobs(ds: TaskGraspDataset, mode: str, fold: int) -> list[ObjectJob]:
    pairs = ds.test_pairs(mode, fold)
    if not pairs:
        raise LoadError(
            f"{ds.root}: split {mode}/{fold} has no test pair that stage 1 accepted "
            "(check splits_final and task1_results.txt)"
        )
    jobs = []
    for obj, ps in group_by_object(pairs).items():
        ds.scan_dir(obj)  # fail early, in the parent, on a missing scan folder
        jobs.append(
            ObjectJob(
                root=str(ds.root),
                object_id=obj,
                mode=mode,
                pairs=tuple(
                    JobPair(
                        p.task,
                        tuple(map(int, p.grasp_ids)),
                        tuple(map(int, p.raw_labels)),
                        ds.held_out(mode, p),
                    )
                    for p in ps
                ),
            )
        )
    return jobs


def _progress(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="obj", file=sys.stderr, disable=not enabled)


def run_fold(
    root: Path | str,
    split: str,
    fold: int,
    method: str,
    out: Path | str,
    *,
    factory: ScorerFactory | None = None,
    memory_dir: Path | str | None = None,
    workers: int = 2,
    progress: bool = True,
    dataset: TaskGraspDataset | None = None,
    executor: Executor | None = None,
) -> FoldResult:
    """Score every accepted test pair of ``split``/``fold`` with ``method`` and evaluate.

    Args:
        root: the TaskGrasp dataset folder.
        split: ``i``, ``o`` or ``t``.
        fold: 0..3.
        method: one of :data:`METHODS` (names the cache folder).
        out: output folder; the cache lives in ``<out>/cache``.
        factory: builds the scorer (in each worker); default: ``ScorerSpec(method,
            memory_dir).build``.
        memory_dir: the memory store folder (pipeline methods).
        workers: worker processes (1 = run in this process), when no ``executor`` is given.
        progress: show a tqdm bar on stderr.
        dataset: an already opened dataset (else ``root`` is opened).
        executor: where the objects are scored (:mod:`grim.executor`; default a
            :class:`~grim.executor.LocalExecutor` of ``workers``). Results come back to this
            process in job order and are cached here, so workers need the dataset and the
            memory but write nothing.
    """
    check_split(split, fold)
    if method not in METHODS:
        raise InputError(f"method {method!r}: use one of {', '.join(METHODS)}")
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: must be a positive integer, got {workers!r}")
    ds = dataset or TaskGraspDataset.open(root)
    out = Path(out)
    if factory is None:
        factory = ScorerSpec(method, None if memory_dir is None else str(memory_dir)).build
    jobs = _jobs(ds, split, fold)
    # The fingerprint of the scorer as the workers will build it (cheap for every scorer:
    # building one reads configuration and the memory index, never the models' weights).
    probe = factory()
    fingerprint = probe.fingerprint()
    if executor is None or not probe.needs_scan:
        # nothing heavy to share out without a scan: starting processes would cost more
        executor = LocalExecutor(workers if probe.needs_scan else 1)
    records: dict[str, dict[str, Any]] = {}
    todo: list[ObjectJob] = []
    for job in jobs:
        rec = _read_cache(_cache_path(out, method, split, fold, job.object_id), fingerprint, job)
        if rec is None:
            todo.append(job)
        else:
            records[job.object_id] = rec
    reused = len(records)
    bar = _progress(len(jobs), f"{method} {split}/{fold}", progress)
    bar.update(reused)
    # In this process the probe is the scorer; elsewhere each worker builds its own.
    in_process = isinstance(executor, LocalExecutor) and executor.workers == 1
    setup: ScorerFactory = (lambda: probe) if in_process else factory
    try:
        if todo:
            with closing(executor.imap(setup, _score_task, todo)) as results:
                for job, rec in zip(todo, results, strict=False):
                    write_json_atomic(_cache_path(out, method, split, fold, job.object_id), rec)
                    records[job.object_id] = rec
                    bar.update(1)
    except WorkerLostError as exc:
        raise PipelineError(
            f"a worker died while scoring {method} {split}/{fold} ({exc}); the "
            f"objects finished so far are cached under {out / 'cache'}: run again to resume"
        ) from exc
    finally:
        bar.close()
    return _fold_result(ds, method, split, fold, jobs, records, reused)


def _fold_result(
    ds: TaskGraspDataset,
    method: str,
    split: str,
    fold: int,
    jobs: Sequence[ObjectJob],
    records: Mapping[str, Mapping[str, Any]],
    reused: int,
) -> FoldResult:
    pairs: list[PairResult] = []
    infos: dict[tuple[str, str], Mapping[str, Any]] = {}
    seconds = 0.0
    for job in jobs:
        rec = records[job.object_id]
        seconds += float(rec.get("seconds", 0.0))
        for p in rec["pairs"]:
            raw = np.asarray(p["labels"])
            pairs.append(
                PairResult(job.object_id, p["task"], raw == 1, p["scores"], p["grasp_ids"])
            )
            infos[(job.object_id, p["task"])] = {
                "seconds": p.get("seconds"),
                "held_out": p.get("held_out"),
                **dict(p.get("info", {})),
            }
    o2c = ds.misc.object_to_wordnet
    return FoldResult(
        method=method,
        split=split,
        fold=fold,
        pairs=tuple(pairs),
        metrics=evaluate_pairs(pairs, o2c),
        random=random_baseline(pairs, o2c),
        infos=infos,
        seconds=seconds,
        reused=reused,
    )


def resolve_folds(ds: TaskGraspDataset, split: str, fold: int | str) -> tuple[int, ...]:
    """``fold`` as a tuple: one fold, or every shipped fold of ``split`` for ``"all"``."""
    if fold == "all":
        folds = ds.available_folds(split)
        if not folds:
            raise LoadError(f"{ds.root}: no splits_final/{split}/<fold>/test_split.txt found")
        return folds
    try:
        k = int(fold)
    except (TypeError, ValueError) as exc:
        raise InputError(f"fold {fold!r}: use one of {', '.join(map(str, FOLDS))} or all") from exc
    check_split(split, k)
    return (k,)
