"""Memory retrieval: S_joint over the whole index, filters, model checks, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grim.errors import FeatureMismatchError, InputError, PipelineError
from grim.retrieve import entry_task_embedding, entry_task_texts, retrieve, task_from_query
from grim.types import MemoryIndex


def _unit_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.where(n > 0, x / np.where(n > 0, n, 1), 0.0)


def _index(
    visual: np.ndarray,
    text: np.ndarray,
    objects: list[str] | None = None,
    tasks: list[str] | None = None,
    feature_model: str | None = "fm",
    text_model: str | None = "tm",
) -> MemoryIndex:
    m = len(visual)
    return MemoryIndex(
        ids=tuple(f"e{i}" for i in range(m)),
        object_names=tuple(objects or [f"obj{i}" for i in range(m)]),
        tasks=tuple(tasks or [f"task{i}" for i in range(m)]),
        sources=("import",) * m,
        visual=_unit_rows(np.asarray(visual, float)),
        feature_model=feature_model,
        task_embeddings=_unit_rows(np.asarray(text, float)),
        text_model=text_model,
    )


def _small() -> MemoryIndex:
    # cosines with desc = [1, 0]: 1, 0, -1 ; with emb = [0, 1]: 0, 1, 0.6
    visual = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    text = np.array([[1.0, 0.0], [0.0, 1.0], [0.8, 0.6]])
    return _index(
        visual, text, objects=["mug", "Mug ", "pan"], tasks=["pour", "drink", "hand over"]
    )


def test_joint_score_is_the_weighted_sum_of_the_two_cosines():
    res = retrieve(_small(), np.array([2.0, 0.0]), np.array([0.0, 3.0]), alpha=0.5)
    by_id = {h.entry_id: h for h in res.hits}
    assert by_id["e0"].visual == pytest.approx(1.0) and by_id["e0"].task_score == pytest.approx(0.0)
    assert by_id["e1"].visual == pytest.approx(0.0) and by_id["e1"].task_score == pytest.approx(1.0)
    assert by_id["e2"].visual == pytest.approx(-1.0) and by_id["e2"].task_score == pytest.approx(
        0.6
    )
    for h in res.hits:
        assert h.joint == pytest.approx(0.5 * h.visual + 0.5 * h.task_score)
    # e0 and e1 tie at 0.5: the earlier row first (stable), then e2 at -0.2
    assert [h.entry_id for h in res.hits] == ["e0", "e1", "e2"]
    assert [h.rank for h in res.hits] == [0, 1, 2]
    assert res.best.entry_id == "e0" and res.excluded == 0 and res.n_entries == 3


@pytest.mark.parametrize(("alpha", "best"), [(1.0, "e0"), (0.0, "e1"), (0.3, "e1")])
def test_alpha_balances_vision_against_the_task(alpha, best):
    res = retrieve(_small(), np.array([1.0, 0.0]), np.array([0.0, 1.0]), alpha=alpha)
    assert res.best.entry_id == best
    assert res.alpha == alpha


def test_scores_equal_a_per_entry_loop_over_a_large_memory(rng):
    m, d, e = 1000, 112, 384
    idx = _index(rng.normal(size=(m, d)), rng.normal(size=(m, e)))
    desc, emb = rng.normal(size=d), rng.normal(size=e)
    res = retrieve(idx, desc, emb, alpha=0.5)
    assert len(res.hits) == m
    for h in res.hits[:50]:
        i = h.index_row
        v = float(idx.visual[i] @ desc / np.linalg.norm(desc))
        t = float(idx.task_embeddings[i] @ emb / np.linalg.norm(emb))
        assert h.visual == pytest.approx(v, abs=1e-6)
        assert h.task_score == pytest.approx(t, abs=1e-6)
    joints = [h.joint for h in res.hits]
    assert joints == sorted(joints, reverse=True)


def test_filters_leave_out_objects_and_tasks_whatever_their_case():
    idx = _small()
    res = retrieve(idx, np.array([1.0, 0.0]), np.array([0.0, 1.0]), exclude_objects=["MUG"])
    assert [h.entry_id for h in res.hits] == ["e2"]  # "mug" and "Mug " both gone
    assert res.excluded == 2
    res = retrieve(idx, np.array([1.0, 0.0]), np.array([0.0, 1.0]), exclude_tasks=["  Drink"])
    assert {h.entry_id for h in res.hits} == {"e0", "e2"} and res.excluded == 1


def test_top_k_keeps_the_best_hits():
    res = retrieve(_small(), np.array([1.0, 0.0]), np.array([0.0, 1.0]), top_k=1)
    assert len(res.hits) == 1 and res.best.entry_id == "e0"


def test_entries_without_features_score_zero_on_vision():
    idx = _index(np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[1.0, 0.0], [1.0, 0.0]]))
    res = retrieve(idx, np.array([1.0, 0.0]), np.array([1.0, 0.0]))
    by_id = {h.entry_id: h for h in res.hits}
    assert by_id["e1"].visual == 0.0 and by_id["e0"].visual == pytest.approx(1.0)


def test_a_scene_without_features_is_ranked_by_task_alone():
    res = retrieve(_small(), None, np.array([0.0, 1.0]), alpha=0.5)
    assert all(h.visual == 0.0 for h in res.hits)
    assert res.best.entry_id == "e1"


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 40))
def test_the_ranking_does_not_depend_on_the_order_of_the_memory(seed, n):
    r = np.random.default_rng(seed)
    vis, txt = r.normal(size=(n, 5)), r.normal(size=(n, 4))
    desc, emb = r.normal(size=5), r.normal(size=4)
    perm = r.permutation(n)
    a = retrieve(_index(vis, txt), desc, emb)
    idx_b = _index(vis[perm], txt[perm])
    idx_b = MemoryIndex(
        ids=tuple(f"e{i}" for i in perm),
        object_names=idx_b.object_names,
        tasks=idx_b.tasks,
        sources=idx_b.sources,
        visual=idx_b.visual,
        feature_model="fm",
        task_embeddings=idx_b.task_embeddings,
        text_model="tm",
    )
    b = retrieve(idx_b, desc, emb)
    sa = {h.entry_id: h.joint for h in a.hits}
    sb = {h.entry_id: h.joint for h in b.hits}
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k] == pytest.approx(sb[k], abs=1e-12)
    assert a.best.joint == pytest.approx(b.best.joint, abs=1e-12)


# ---- refusals --------------------------------------------------------------------------------


def test_an_empty_memory_is_a_pipeline_error():
    idx = _index(np.zeros((0, 2)), np.zeros((0, 2)), feature_model=None, text_model=None)
    with pytest.raises(PipelineError, match="memory is empty"):
        retrieve(idx, np.ones(2), np.ones(2))


def test_nothing_left_after_the_filters_is_a_pipeline_error_naming_them():
    with pytest.raises(PipelineError, match=r"all 3 .*excluded.*'mug', 'pan'"):
        retrieve(_small(), np.ones(2), np.ones(2), exclude_objects=["mug", "pan"])


def test_other_models_are_refused():
    with pytest.raises(FeatureMismatchError, match="'dinov2'.*'fm'"):
        retrieve(_small(), np.ones(2), np.ones(2), feature_model="dinov2")
    with pytest.raises(FeatureMismatchError, match="'clip'.*'tm'"):
        retrieve(_small(), np.ones(2), np.ones(2), text_model="clip")


def test_other_dimensions_are_refused():
    with pytest.raises(FeatureMismatchError, match="dimension 3.*have 2"):
        retrieve(_small(), np.ones(3), np.ones(2))
    with pytest.raises(FeatureMismatchError, match="dimension 5.*have 2"):
        retrieve(_small(), np.ones(2), np.ones(5))


@pytest.mark.parametrize(
    ("desc", "emb", "kwargs", "match"),
    [
        (np.array([np.nan, 0.0]), np.ones(2), {}, "non-finite"),
        (np.zeros(2), np.ones(2), {}, "all zeros"),
        (np.ones(2), np.zeros(2), {}, "all zeros"),
        (np.ones((2, 2)), np.ones(2), {}, "expected shape"),
        (np.ones(2), np.ones(2), {"alpha": 1.5}, r"alpha: must lie in \[0, 1\]"),
        (np.ones(2), np.ones(2), {"top_k": 0}, "top_k"),
    ],
)
def test_bad_queries_are_refused(desc, emb, kwargs, match):
    with pytest.raises(InputError, match=match):
        retrieve(_small(), desc, emb, **kwargs)


def test_retrieve_needs_an_index():
    with pytest.raises(InputError, match="MemoryIndex"):
        retrieve({"ids": []}, np.ones(2), np.ones(2))  # type: ignore[arg-type]


# ---- the entries' task embedding --------------------------------------------------------------


class _BagOfWords:
    """A deterministic toy encoder: unit counts of a small vocabulary."""

    VOCAB = ("handover", "the", "mug", "bowl", "pour")

    def encode(self, texts):
        rows = np.array([[t.split().count(w) for w in self.VOCAB] for t in texts], float)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_entry_task_texts_are_the_task_and_the_task_on_the_object():
    assert entry_task_texts("handover", "mug") == ("handover", "handover the mug")
    assert entry_task_texts("  pick   up ", "extra_large clamp") == (
        "pick up",
        "pick up the extra large clamp",
    )
    assert entry_task_texts("pour", None) == ("pour",)
    assert entry_task_texts("pour", " ") == ("pour",)
    # a task that already names its object is embedded as it is
    assert entry_task_texts("drink from the Mug", "mug") == ("drink from the Mug",)


def test_entry_task_embedding_is_the_unit_mean_of_the_two_embeddings():
    enc = _BagOfWords()
    got = entry_task_embedding("handover", "mug", enc)
    a, b = enc.encode(["handover", "handover the mug"])
    want = (a + b) / np.linalg.norm(a + b)
    assert got.dtype == np.float32 and got.shape == (5,)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(entry_task_embedding("pour", None, enc), enc.encode(["pour"])[0])


def test_entry_task_embedding_refuses_an_empty_task():
    with pytest.raises(InputError, match="task"):
        entry_task_embedding("  ", "mug", _BagOfWords())


@pytest.fixture(scope="module")
def minilm():
    from fixtures.features import minilm

    return minilm()


@pytest.mark.parametrize(
    ("query", "right"),
    [
        ("hand the mug over to a person", "mug"),
        ("hand over the pan", "frying pan"),
        ("hand over the spatula", "spatula"),
        ("pour water out of the bowl", "bowl"),
    ],
)
def test_the_entry_embedding_lets_the_task_score_name_the_object(minilm, query, right):
    # Entries that share a verb but not an object: embedded as the bare verb (the old way)
    # they all tie on the task score, so only the (weak, on real scans) visual half decides;
    # with entry_task_embedding the entry taught on the query's object scores highest.
    objects = ["medium spring clamp", "bowl", "hammer", "mug", "frying pan", "spatula", "knife"]
    verb = "pour" if "pour" in query else "handover"
    q = minilm.encode([query])[0]
    plain = minilm.encode([verb])[0] @ q
    scores = {o: float(entry_task_embedding(verb, o, minilm) @ q) for o in objects}
    best = max(scores, key=scores.__getitem__)
    assert best == right, scores
    others = max(v for o, v in scores.items() if o != right)
    assert scores[right] > others + 0.01, scores
    assert scores[right] > plain  # naming the object brings the entry closer to the query


def test_centring_the_visual_descriptors_removes_what_every_entry_shares():
    shared = np.array([10.0, 0.0, 0.0])
    visual = shared + np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, -1.0]])
    idx = _index(visual, np.ones((3, 2)))
    desc = shared + np.array([0.0, -0.2, 1.0])  # the second entry's direction, off the mean
    raw = retrieve(idx, desc, np.ones(2), alpha=1.0)
    centred = retrieve(idx, desc, np.ones(2), alpha=1.0, centre_visual=True)
    assert centred.best.entry_id == "e1"
    # raw cosines are all near 1 (the shared part dominates); centred ones spread out
    assert np.ptp(raw.visual) < 0.05 < np.ptp(centred.visual)


# ---- real scans against the shipped memory ------------------------------------------------------


@pytest.fixture(scope="module")
def shipped_index():
    import shutil
    import tempfile
    from pathlib import Path

    from grim.memory import MemoryStore

    root = Path(__file__).resolve().parents[1] / "memory_store"
    with tempfile.TemporaryDirectory() as tmp:
        dest = Path(tmp) / "memory_store"
        shutil.copytree(root, dest, ignore=shutil.ignore_patterns(".lock"))
        yield MemoryStore(dest, create=False).index()


@pytest.mark.parametrize(
    ("view", "task", "category"),
    [
        ("mug_1", "hand the mug over to a person", "mug"),
        ("mug/0", "hand the mug over to a person", "mug"),
        ("pan_1", "hand over the pan", "pan"),
        ("pan_1", "cook with the pan", "pan"),
    ],
)
def test_real_scans_retrieve_an_entry_of_their_category_from_the_shipped_memory(
    shared_data, shipped_index, minilm, view, task, category
):
    # RealSense mug_1 with the hand-over task retrieved bowl-handover when the shipped entries
    # stored the bare verb's embedding (docs/benchmarks/retrieval.md); the pan had no entry
    from fixtures.views import featurized

    from grim.parts import PARTS

    _, cloud = featurized(view)
    res = retrieve(
        shipped_index,
        cloud.mean_feature(),
        minilm.encode([task])[0],
        feature_model=cloud.feature_model,
        text_model=minilm.id,
    )
    category_of = {p.name: p.category for p in PARTS.values()}
    assert category_of[res.best.object_name] == category, (res.best.entry_id, res.entry_ids[:4])


# ---- task_from_query: the short task a query sentence names ---------------------------------

SHIPPED_ROOT = Path(__file__).resolve().parents[1] / "memory_store"


@pytest.fixture(scope="module")
def shipped_tasks() -> tuple[str, ...]:
    """The task names of the shipped memory, from its catalog (no entry read)."""
    from grim.memory import MemoryStore

    return MemoryStore(SHIPPED_ROOT, create=False).catalog().task_names()


@pytest.mark.parametrize(
    ("sentence", "object_name", "task"),
    [
        ("pour water from the mug", "mug", "pour"),
        ("drink from the mug", "mug", "drink"),
        ("hand over the knife", "knife", "handover"),
        ("hand the knife over", "knife", "handover"),
        ("Hand it over", None, "handover"),
        ("use the drill to screw", "power drill", "screw"),
        ("Pour!", None, "pour"),
        ("Pouring some water", "mug", "pour"),
        ("cutting bread", "knife", "cut"),
        ("pick the mug up", "mug", "pick up"),
        ("turn the drill on", "power drill", "turn on"),
        ("I want to stir my coffee", "spoon", "stir"),
    ],
)
def test_a_query_that_names_a_known_task_gives_that_task(
    shipped_tasks: tuple[str, ...], sentence: str, object_name: str | None, task: str
) -> None:
    assert task in shipped_tasks
    assert task_from_query(sentence, shipped_tasks, object_name) == task


@pytest.mark.parametrize(
    ("sentence", "object_name", "task"),
    [
        ("wiggle the spoon", "spoon", "wiggle"),
        ("give me the scoop", "spoon", "give"),  # "the scoop" is a thing, not the task
        ("pass me the hammer", "hammer", "pass"),
        ("use the knife to peel the apple", "knife", "peel"),
        ("put down the mug", "mug", "put down"),
    ],
)
def test_an_unknown_task_is_the_first_word_left_after_stop_and_object_words(
    shipped_tasks: tuple[str, ...], sentence: str, object_name: str, task: str
) -> None:
    assert task_from_query(sentence, shipped_tasks, object_name) == task


def test_the_longest_known_task_wins_then_the_earliest_and_its_spelling_is_kept() -> None:
    known = ["pick", "Pick Up", "pour", "scoop"]
    assert task_from_query("pick up the mug", known) == "Pick Up"
    assert task_from_query("scoop sugar then pour it", known) == "scoop"
    assert task_from_query("hammer the nail", ["hammer"], "hammer") == "hammer"  # a verb here


def test_a_sentence_of_stop_and_object_words_comes_back_stripped() -> None:
    assert task_from_query("  the   mug ", ["pour"], "mug") == "the mug"
    assert task_from_query("please", [], None) == "please"


@pytest.mark.parametrize("sentence", ["", "   "])
def test_an_empty_query_is_refused(sentence: str) -> None:
    with pytest.raises(InputError, match="non-empty sentence"):
        task_from_query(sentence, ["pour"])
