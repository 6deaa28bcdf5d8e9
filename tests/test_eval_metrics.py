"""grim.eval.metrics: AP equals scikit-learn's, both protocol families give the published values
on GraspGPT's real saved output, and the random baseline behaves like chance."""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import average_precision_score
from sklearn.metrics import precision_recall_curve as sk_precision_recall_curve

from grim.errors import InputError
from grim.eval import metrics as M


@st.composite
def rankings(draw: st.DrawFn, min_size: int = 1) -> tuple[np.ndarray, np.ndarray]:
    k = draw(st.integers(min_size, 40))
    labels = np.array(draw(st.lists(st.integers(0, 1), min_size=k, max_size=k)))
    # Few distinct values so that ties (one threshold for several candidates) are common.
    levels = draw(st.integers(1, 6))
    scores = np.array(draw(st.lists(st.integers(0, levels), min_size=k, max_size=k))) / levels
    noise = draw(st.booleans())
    if noise:
        scores = scores + np.array(
            draw(st.lists(st.floats(0, 1e-3), min_size=k, max_size=k)), dtype=np.float64
        )
    return labels, scores


@settings(max_examples=300, deadline=None)
@given(rankings())
def test_average_precision_equals_sklearn(case: tuple[np.ndarray, np.ndarray]) -> None:
    labels, scores = case
    if labels.sum() == 0:
        assert np.isnan(M.average_precision(labels, scores))
        return
    assert M.average_precision(labels, scores) == pytest.approx(
        average_precision_score(labels, scores), abs=1e-12
    )


@settings(max_examples=100, deadline=None)
@given(rankings())
def test_precision_recall_curve_equals_sklearn(case: tuple[np.ndarray, np.ndarray]) -> None:
    labels, scores = case
    if labels.sum() == 0:
        with pytest.raises(InputError, match="no positive"):
            M.precision_recall_curve(labels, scores)
        return
    p, r, t = M.precision_recall_curve(labels, scores)
    sp, sr, stt = sk_precision_recall_curve(labels, scores)
    np.testing.assert_allclose(p, sp)
    np.testing.assert_allclose(r, sr)
    np.testing.assert_allclose(t, stt)


@settings(max_examples=50, deadline=None)
@given(st.lists(rankings(), min_size=1, max_size=8))
def test_batched_rows_equal_one_at_a_time(cases: list[tuple[np.ndarray, np.ndarray]]) -> None:
    pairs = [M.PairResult(f"{i:03d}_x", "pour", lab, sc) for i, (lab, sc) in enumerate(cases)]
    batched = M.per_pair_ap(pairs)  # rows of unequal length are padded
    single = np.array([M.average_precision(p.labels, p.scores) for p in pairs])
    np.testing.assert_allclose(batched, single, equal_nan=True)


def test_known_answers() -> None:
    assert M.average_precision([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1]) == pytest.approx((1 + 2 / 3) / 2)
    # Every candidate tied: one threshold, AP = positive rate.
    assert M.average_precision([1, 0, 0, 1], [0.5, 0.5, 0.5, 0.5]) == pytest.approx(0.5)
    assert M.average_precision([0, 1], [0.9, 0.1]) == pytest.approx(0.5)
    rows = M.average_precision_rows(np.array([[1, 0], [0, 0]]), np.array([[0.9, 0.1], [1, 2]]))
    assert rows[0] == 1.0 and np.isnan(rows[1])


def test_a_ranking_without_positive_is_nan_where_sklearn_warns() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sk = average_precision_score([0, 0, 0], [0.1, 0.2, 0.3])
    assert sk == 0.0 or np.isnan(sk)
    assert np.isnan(M.average_precision([0, 0, 0], [0.1, 0.2, 0.3]))


def test_bad_input_is_refused_with_a_clear_message() -> None:
    with pytest.raises(InputError, match="0/1"):
        M.average_precision([2, 0], [0.1, 0.2])
    with pytest.raises(InputError, match="scores"):
        M.average_precision([1, 0], [0.1])
    with pytest.raises(InputError, match="non-finite"):
        M.average_precision([1, 0], [np.nan, 0.2])
    with pytest.raises(InputError, match="no candidates"):
        M.PairResult("018_mug", "pour", [], [])
    with pytest.raises(InputError, match="no class"):
        M.evaluate_pairs([M.PairResult("018_mug", "pour", [1], [0.5])], {})
    with pytest.raises(InputError, match="no scored pairs"):
        M.evaluate_pairs([], {})


def test_pools_without_positive_are_skipped_not_counted_as_zero() -> None:
    pairs = [
        M.PairResult("001_a", "pour", [1, 0], [0.9, 0.1]),
        M.PairResult("002_b", "pour", [0, 0], [0.9, 0.1]),
        M.PairResult("002_b", "cut", [0, 0], [0.9, 0.1]),
    ]
    got = M.evaluate_pairs(pairs, {"001_a": "a.n.01", "002_b": "b.n.01"})
    assert got.per_pair_mAP == 1.0 and got.n_pairs_with_positive == 1
    assert got.instance_mAP == 1.0 and got.n_instances == 1
    assert got.class_mAP == 1.0 and got.n_classes == 1
    # Task "pour" pools 001_a and 002_b: ranking [1(.9), 0(.9), 0(.1), 0(.1)] -> tie at 0.9.
    assert got.task_mAP == pytest.approx(0.5) and got.n_tasks == 1


def _graspgpt_pairs(path: Path) -> list[M.PairResult]:
    data = json.loads(path.read_text())["pairs"]
    return [
        M.PairResult(obj, task, d["labels"], d["graspgpt_probs"])
        for obj, tasks in data.items()
        for task, d in tasks.items()
    ]


def test_graspgpt_saved_output_gives_the_published_values(shared_data: Path) -> None:
    res = shared_data / "graspgpt_results"
    expected = json.loads((res / "expected.json").read_text())["expected_t_split_0"]
    with open(shared_data / "taskgrasp" / "misc.pkl", "rb") as f:
        misc = pickle.load(f, encoding="latin1")  # the dataset's own file, trusted
    pairs = _graspgpt_pairs(res / "t_split_0.json")
    got = M.evaluate_pairs(pairs, misc[3])
    assert got.n_pairs == expected["n_pairs"]
    for name in M.METRIC_NAMES:
        assert round(getattr(got, name), 3) == expected[name], name
    # And the pooled values are exactly what scikit-learn gives pool by pool.
    by_task: dict[str, list[M.PairResult]] = {}
    for p in pairs:
        by_task.setdefault(p.task, []).append(p)
    sk = [
        average_precision_score(
            np.concatenate([p.labels for p in g]), np.concatenate([p.scores for p in g])
        )
        for g in by_task.values()
    ]
    assert got.task_mAP == pytest.approx(float(np.mean(sk)), abs=1e-12)


def test_random_baseline_is_chance_level_and_seeded(shared_data: Path) -> None:
    with open(shared_data / "taskgrasp" / "misc.pkl", "rb") as f:
        misc = pickle.load(f, encoding="latin1")
    pairs = _graspgpt_pairs(shared_data / "graspgpt_results" / "t_split_0.json")
    rb = M.random_baseline(pairs, misc[3])
    again = M.random_baseline(pairs, misc[3])
    assert rb.mean == again.mean and rb.seeds == M.RANDOM_SEEDS
    real = M.evaluate_pairs(pairs, misc[3])
    pos_rate = float(np.mean([p.labels.mean() for p in pairs if p.has_positive]))
    for name in M.METRIC_NAMES:
        assert rb.mean[name] < getattr(real, name)
        assert 0 < rb.std[name] < 0.05
    # Per-pair AP of a random ranking is close to (a bit above) the positive rate.
    assert pos_rate - 0.02 < rb.mean["per_pair_mAP"] < pos_rate + 0.15
