"""Ranking metrics of the TaskGrasp protocol -- pure functions, no I/O.

Two families are computed from the same scored object-task pairs (:class:`PairResult`):

* **GRIM's "mAP over object-task pairs"** (the GRIM paper, "Evaluation Metric"): the average
  precision of the 25 candidate scores of each pair against its 25 binary labels; pairs without
  a positive are skipped; the mean over the rest (:func:`per_pair_map`).
* **TaskGrasp / GraspGPT's pooled mAP** (``gcngrasp/utils/eval_metrics.py`` of the TaskGrasp
  code): the scores and labels of all pairs are pooled per object *instance*, per WordNet
  *class* (``misc.pkl``'s object -> WordNet-class map) and per *task*; one AP per pool; pools
  without a positive are skipped; the mean over pools (:func:`pooled_map`).

Average precision follows scikit-learn's ``average_precision_score`` exactly (the step-wise sum
``AP = sum_n (R_n - R_{n-1}) P_n`` over the distinct score thresholds, tied scores forming one
threshold), except for a ranking with no positive label: scikit-learn warns and returns 0 (older
versions returned NaN); here it is ``nan``, and every mean skips it.

The random baseline scores every candidate with an independent uniform number, for 5 seeds, and
reports the mean and the sample standard deviation (``ddof=1``) of every metric.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import InputError

RANDOM_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)
"""Seeds of the random baseline (uniform scores)."""

METRIC_NAMES: tuple[str, ...] = ("per_pair_mAP", "instance_mAP", "class_mAP", "task_mAP")
"""The four metrics of :class:`TaskGraspMetrics`, in report order."""


# ---- average precision -----------------------------------------------------------------------


def _check_ranking(labels: object, scores: object) -> tuple[np.ndarray, np.ndarray]:
    lab = np.asarray(labels)
    if lab.dtype == object or not (np.issubdtype(lab.dtype, np.number) or lab.dtype == bool):
        raise InputError(f"labels: expected 0/1 or bool values, got dtype={lab.dtype}")
    if lab.ndim != 1:
        raise InputError(f"labels: expected shape (K,), got {lab.shape}")
    if lab.size and not np.all((lab == 0) | (lab == 1)):
        bad = np.unique(lab[(lab != 0) & (lab != 1)])[:5].tolist()
        raise InputError(f"labels: must be 0/1 (or bool), got values such as {bad}")
    sc = as_array(scores, "scores", shape=(len(lab),))
    return lab.astype(bool), sc


def _ap_sorted_rows(labels_sorted: np.ndarray, scores_sorted: np.ndarray) -> np.ndarray:
    """AP of each row of rankings already sorted by decreasing score (``(P, K)`` arrays)."""
    y = labels_sorted.astype(np.float64)
    k = y.shape[1]
    tps = np.cumsum(y, axis=1)
    n_pos = tps[:, -1]
    # The last index of each group of tied scores is one threshold (as in sklearn).
    is_end = np.ones_like(y, dtype=bool)
    is_end[:, :-1] = scores_sorted[:, 1:] != scores_sorted[:, :-1]
    # True positives at the previous threshold: tps is non-decreasing, so a running maximum of
    # the end values, shifted by one, gives it.
    end_tps = np.where(is_end, tps, 0.0)
    prev = np.zeros_like(tps)
    prev[:, 1:] = np.maximum.accumulate(end_tps, axis=1)[:, :-1]
    precision = tps / np.arange(1, k + 1, dtype=np.float64)
    contrib = np.where(is_end, (tps - prev) * precision, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ap = contrib.sum(axis=1) / n_pos
    return np.where(n_pos > 0, ap, np.nan)


def average_precision(
    labels: Sequence[int] | np.ndarray, scores: Sequence[float] | np.ndarray
) -> float:
    """Average precision of one ranking, as scikit-learn's ``average_precision_score``.

    Args:
        labels: ``(K,)`` binary labels (1/True = positive).
        scores: ``(K,)`` finite scores, higher = more confident.

    Returns:
        The AP in ``[0, 1]``; ``nan`` when no label is positive (or ``K == 0``).
    """
    lab, sc = _check_ranking(labels, scores)
    if lab.size == 0:
        return float("nan")
    order = np.argsort(-sc, kind="mergesort")
    return float(_ap_sorted_rows(lab[order][None], sc[order][None])[0])


def average_precision_rows(labels: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Average precision of every row of ``(P, K)`` labels and scores at once.

    Returns:
        ``(P,)`` float64 APs; ``nan`` for rows without a positive.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise InputError(f"labels: expected shape (P, K), got {lab.shape}")
    if lab.dtype == object or not (np.issubdtype(lab.dtype, np.number) or lab.dtype == bool):
        raise InputError(f"labels: expected 0/1 or bool values, got dtype={lab.dtype}")
    if lab.size and not np.all((lab == 0) | (lab == 1)):
        raise InputError("labels: must be 0/1 (or bool)")
    sc = as_array(scores, "scores", shape=lab.shape)
    if lab.shape[1] == 0:
        return np.full(lab.shape[0], np.nan)
    order = np.argsort(-sc, axis=1, kind="mergesort")
    return _ap_sorted_rows(
        np.take_along_axis(lab.astype(bool), order, axis=1), np.take_along_axis(sc, order, axis=1)
    )


def precision_recall_curve(
    labels: Sequence[int] | np.ndarray, scores: Sequence[float] | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall at every distinct threshold, as scikit-learn's
    ``precision_recall_curve``: ``(precision, recall, thresholds)``, thresholds increasing,
    precision/recall one longer, ending at ``(1, 0)`` (scikit-learn >= 1.3, with its default
    ``drop_intermediate=False``).

    Raises:
        InputError: when no label is positive (the curve is undefined).
    """
    lab, sc = _check_ranking(labels, scores)
    if not lab.any():
        raise InputError("precision_recall_curve: no positive label, the curve is undefined")
    order = np.argsort(-sc, kind="mergesort")
    y, s = lab[order].astype(np.float64), sc[order]
    ends = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]
    tps = np.cumsum(y)[ends]
    fps = (ends + 1) - tps
    precision = tps / (tps + fps)
    recall = tps / tps[-1]
    return np.r_[precision[::-1], 1.0], np.r_[recall[::-1], 0.0], s[ends][::-1].copy()


# ---- scored pairs ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PairResult:
    """The scored candidates of one object-task pair.

    Attributes:
        object_id: the TaskGrasp object instance (``"018_mug"``).
        task: the task text (``"pour"``).
        labels: ``(K,)`` bool, True where the candidate is a positive for the task.
        scores: ``(K,)`` float64 finite scores of the method, higher = better.
        grasp_ids: ``(K,)`` int64 ids of the candidates (TaskGrasp grasp ids), or ``None``.
    """

    object_id: str
    task: str
    labels: np.ndarray
    scores: np.ndarray
    grasp_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("object_id", "task"):
            val = getattr(self, name)
            if not isinstance(val, str) or not val:
                raise InputError(f"PairResult.{name}: must be a non-empty string, got {val!r}")
        lab, sc = _check_ranking(self.labels, self.scores)
        if lab.size == 0:
            raise InputError(f"PairResult {self.object_id}/{self.task}: no candidates")
        object.__setattr__(self, "labels", readonly(lab))
        object.__setattr__(self, "scores", readonly(sc))
        if self.grasp_ids is not None:
            ids = as_array(self.grasp_ids, "grasp_ids", shape=(len(lab),), dtype=np.int64)
            object.__setattr__(self, "grasp_ids", readonly(ids))

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def has_positive(self) -> bool:
        return bool(self.labels.any())

    def with_scores(self, scores: np.ndarray) -> PairResult:
        """The same pair and labels with other scores (e.g. a baseline's)."""
        return PairResult(self.object_id, self.task, self.labels, scores, self.grasp_ids)


def _pad(pairs: Sequence[PairResult]) -> tuple[np.ndarray, np.ndarray]:
    """``(P, Kmax)`` labels and scores; short rows padded with negatives scored ``-inf``, which
    sit below every real candidate and so add no recall and change no AP."""
    kmax = max(len(p) for p in pairs)
    lab = np.zeros((len(pairs), kmax), dtype=bool)
    sc = np.full((len(pairs), kmax), -np.inf)
    for i, p in enumerate(pairs):
        lab[i, : len(p)] = p.labels
        sc[i, : len(p)] = p.scores
    return lab, sc


def per_pair_ap(pairs: Sequence[PairResult]) -> np.ndarray:
    """``(P,)`` AP of every pair (``nan`` where a pair has no positive)."""
    if not pairs:
        return np.zeros(0)
    lab, sc = _pad(pairs)
    order = np.argsort(-sc, axis=1, kind="mergesort")
    return _ap_sorted_rows(
        np.take_along_axis(lab, order, axis=1), np.take_along_axis(sc, order, axis=1)
    )


@dataclass(frozen=True)
class MeanAP:
    """A mean of APs over groups, skipping groups without a positive.

    Attributes:
        value: the mean AP (``nan`` when no group has a positive).
        n_used: groups with a positive (averaged).
        n_skipped: groups without a positive (skipped).
    """

    value: float
    n_used: int
    n_skipped: int


def _mean_ap(aps: np.ndarray) -> MeanAP:
    ok = ~np.isnan(aps)
    n = int(ok.sum())
    return MeanAP(float(aps[ok].mean()) if n else float("nan"), n, int(len(aps) - n))


def per_pair_map(pairs: Sequence[PairResult]) -> MeanAP:
    """GRIM's "mAP over object-task pairs": the mean per-pair AP over pairs with a positive."""
    return _mean_ap(per_pair_ap(pairs))


def pooled_map(pairs: Sequence[PairResult], key: Callable[[PairResult], str]) -> MeanAP:
    """TaskGrasp's pooled mAP: candidates of all pairs with the same ``key(pair)`` form one
    ranking; the mean AP over pools with a positive."""
    groups: dict[str, list[PairResult]] = {}
    for p in pairs:
        groups.setdefault(key(p), []).append(p)
    aps = np.array(
        [
            average_precision(
                np.concatenate([p.labels for p in g]), np.concatenate([p.scores for p in g])
            )
            for g in groups.values()
        ],
        dtype=np.float64,
    )
    return _mean_ap(aps)


@dataclass(frozen=True)
class TaskGraspMetrics:
    """Both metric families on one set of scored pairs.

    Attributes:
        per_pair_mAP: GRIM's mAP over object-task pairs (pairs with a positive).
        instance_mAP: AP pooled per object instance, then averaged.
        class_mAP: AP pooled per WordNet class, then averaged.
        task_mAP: AP pooled per task, then averaged.
        n_pairs: scored pairs in all.
        n_pairs_with_positive: pairs that entered ``per_pair_mAP``.
        n_instances, n_classes, n_tasks: pools with a positive that entered each pooled mAP.
    """

    per_pair_mAP: float
    instance_mAP: float
    class_mAP: float
    task_mAP: float
    n_pairs: int
    n_pairs_with_positive: int
    n_instances: int
    n_classes: int
    n_tasks: int

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def _class_key(object_to_class: Mapping[str, str]) -> Callable[[PairResult], str]:
    def key(p: PairResult) -> str:
        return object_to_class[p.object_id]

    return key


def evaluate_pairs(
    pairs: Sequence[PairResult], object_to_class: Mapping[str, str]
) -> TaskGraspMetrics:
    """All four metrics of :data:`METRIC_NAMES` on ``pairs``.

    Args:
        pairs: the scored object-task pairs.
        object_to_class: object instance -> WordNet class (``misc.pkl``'s fourth dict,
            :attr:`grim.eval.taskgrasp.TaskGraspMisc.object_to_wordnet`).

    Raises:
        InputError: when ``pairs`` is empty or an object has no class in ``object_to_class``.
    """
    if not pairs:
        raise InputError("evaluate_pairs: no scored pairs")
    missing = sorted({p.object_id for p in pairs} - set(object_to_class))
    if missing:
        raise InputError(
            f"object_to_class has no class for {len(missing)} objects, e.g. {missing[:5]}"
        )
    pp = per_pair_map(pairs)
    inst = pooled_map(pairs, lambda p: p.object_id)
    cls = pooled_map(pairs, _class_key(object_to_class))
    task = pooled_map(pairs, lambda p: p.task)
    return TaskGraspMetrics(
        per_pair_mAP=pp.value,
        instance_mAP=inst.value,
        class_mAP=cls.value,
        task_mAP=task.value,
        n_pairs=len(pairs),
        n_pairs_with_positive=pp.n_used,
        n_instances=inst.n_used,
        n_classes=cls.n_used,
        n_tasks=task.n_used,
    )


# ---- random baseline -------------------------------------------------------------------------


def random_scores(pairs: Sequence[PairResult], seed: int) -> list[PairResult]:
    """``pairs`` re-scored with independent uniform ``[0, 1)`` numbers from ``seed``."""
    rng = np.random.default_rng(seed)
    total = sum(len(p) for p in pairs)
    draws = rng.random(total)
    cuts = np.cumsum([len(p) for p in pairs])[:-1]
    return [p.with_scores(s) for p, s in zip(pairs, np.split(draws, cuts), strict=True)]


@dataclass(frozen=True)
class SeededSummary:
    """Mean and sample standard deviation (``ddof=1``) of each metric over seeds.

    Attributes:
        seeds: the seeds used.
        mean: metric name -> mean over seeds.
        std: metric name -> standard deviation over seeds (0 for one seed).
        runs: the metrics of each seed, in ``seeds`` order.
    """

    seeds: tuple[int, ...]
    mean: Mapping[str, float]
    std: Mapping[str, float]
    runs: tuple[TaskGraspMetrics, ...]

    def as_dict(self) -> dict[str, object]:
        return {
            "seeds": list(self.seeds),
            "mean": dict(self.mean),
            "std": dict(self.std),
        }


def random_baseline(
    pairs: Sequence[PairResult],
    object_to_class: Mapping[str, str],
    seeds: Iterable[int] = RANDOM_SEEDS,
) -> SeededSummary:
    """The metrics of uniform random scores on the labels of ``pairs``, over ``seeds``."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise InputError("random_baseline: give at least one seed")
    runs = tuple(evaluate_pairs(random_scores(pairs, s), object_to_class) for s in seeds)
    table = np.array([[getattr(r, m) for m in METRIC_NAMES] for r in runs], dtype=np.float64)
    std = table.std(axis=0, ddof=1) if len(seeds) > 1 else np.zeros(len(METRIC_NAMES))
    return SeededSummary(
        seeds=seeds,
        mean=dict(zip(METRIC_NAMES, table.mean(axis=0).tolist(), strict=True)),
        std=dict(zip(METRIC_NAMES, std.tolist(), strict=True)),
        runs=runs,
    )
