"""Memory retrieval (paper, "Memory Retrieval"): rank every memory entry for a scene and a task.

For a scene object with global visual descriptor ``f`` (the mean of its per-point features) and a
task embedding ``e``, entry ``i`` of the memory scores

    S_joint(i) = alpha * cos(f, f_i) + (1 - alpha) * cos(e, e_i)

where ``f_i`` / ``e_i`` are the entry's cached, L2-normalised descriptors in the
:class:`~grim.types.MemoryIndex`. The whole memory is scored with two matrix-vector products (no
loop over entries). Entries can be excluded by object name or by task text -- the paper's
held-out-object and held-out-task settings. An entry whose cloud or task was never embedded has a
zero row in the index, so that component scores 0 for it (it can still be retrieved on the other).

What an entry's task embedding ``e_i`` is
-----------------------------------------
A memory entry's task is a bare verb ("handover", "pour") while a query names the object ("hand
the mug over to a person"). Embedded as the bare verb, every entry with that verb gets the same
task score, so the task half of ``S_joint`` cannot tell a mug's hand-over from a clamp's and the
choice falls to the visual half alone -- which on real scans is weak (features lifted from a
real image against features of rendered frames). :func:`entry_task_embedding` therefore embeds
an entry's task as the normalised mean of the embeddings of the task alone and of "<task> the
<object>": the verb keeps its weight, and the object the entry was taught on breaks the tie
(``docs/benchmarks/retrieval.md`` measures it). Every writer of an entry -- the build script of
the shipped memory, ``grim-studio memory add``, the studio's panels -- calls this one function,
so that user-added and shipped entries are comparable.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from grim._validate import as_array
from grim.errors import FeatureMismatchError, InputError, PipelineError
from grim.types import MemoryIndex

__all__ = [
    "RetrievalHit",
    "RetrievalResult",
    "entry_task_embedding",
    "entry_task_texts",
    "retrieve",
    "task_from_query",
]


class _Encoder(Protocol):
    def encode(self, texts: Sequence[str]) -> np.ndarray: ...


def entry_task_texts(task: str, object_name: str | None) -> tuple[str, ...]:
    """The texts whose embeddings :func:`entry_task_embedding` averages: the task alone and
    "<task> the <object>" (only the task when there is no object name, or when the task
    already names the object)."""
    if not isinstance(task, str) or not task.strip():
        raise InputError(f"task: must be a non-empty string, got {task!r}")
    t = " ".join(task.split())
    obj = "" if object_name is None else " ".join(str(object_name).replace("_", " ").split())
    if not obj or _norm_key(obj) in _norm_key(t):
        return (t,)
    return (t, f"{t} the {obj}")


def entry_task_embedding(task: str, object_name: str | None, encoder: _Encoder) -> np.ndarray:
    """The task embedding a memory entry stores: ``(E,)`` float32 unit vector.

    The normalised mean of ``encoder``'s embeddings of :func:`entry_task_texts` -- the task
    alone and "<task> the <object>" (module docstring: why). ``object_name=None`` gives the
    plain embedding of the task.
    """
    texts = entry_task_texts(task, object_name)
    rows = np.asarray(encoder.encode(list(texts)), dtype=np.float64)
    if rows.ndim != 2 or len(rows) != len(texts) or not np.isfinite(rows).all():
        raise InputError(
            f"encoder: expected {len(texts)} finite embedding rows, got shape {rows.shape}"
        )
    mean = rows.mean(axis=0)
    return _unit(mean, "entry task embedding").astype(np.float32)


@dataclass(frozen=True)
class RetrievalHit:
    """One ranked memory entry.

    Attributes:
        entry_id: the entry's id in the memory.
        object_name: the entry's object name.
        task: the entry's task text.
        joint: ``S_joint = alpha * visual + (1 - alpha) * task_score``.
        visual: cosine similarity of the mean visual features, in ``[-1, 1]``.
        task_score: cosine similarity of the task embeddings, in ``[-1, 1]``.
        rank: 0 for the best hit.
        index_row: the entry's row in the :class:`~grim.types.MemoryIndex`.
    """

    entry_id: str
    object_name: str
    task: str
    joint: float
    visual: float
    task_score: float
    rank: int
    index_row: int


@dataclass(frozen=True, eq=False)
class RetrievalResult:
    """The ranked memory for one query.

    The scores are kept as arrays (``rows``, ``joint``, ``visual``, ``task_scores``, best
    first); :attr:`hits` builds the per-entry records from them on first use.

    Attributes:
        index: the index that was searched.
        rows: ``(H,)`` index rows of the kept entries, best first (all kept, or ``top_k``).
        joint: ``(H,)`` their joint scores.
        visual: ``(H,)`` their visual cosines.
        task_scores: ``(H,)`` their task cosines.
        excluded: how many entries the object / task filters removed.
        n_entries: entries in the memory before filtering.
        alpha: the visual weight used.
    """

    index: MemoryIndex
    rows: np.ndarray
    joint: np.ndarray
    visual: np.ndarray
    task_scores: np.ndarray
    excluded: int
    n_entries: int
    alpha: float

    def __post_init__(self) -> None:
        for name in ("rows", "joint", "visual", "task_scores"):
            arr = np.array(getattr(self, name), copy=True)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(len(self.rows))

    def hit(self, rank: int) -> RetrievalHit:
        """The hit at ``rank`` (0 = best)."""
        r = int(self.rows[rank])
        idx = self.index
        return RetrievalHit(
            entry_id=idx.ids[r],
            object_name=idx.object_names[r],
            task=idx.tasks[r],
            joint=float(self.joint[rank]),
            visual=float(self.visual[rank]),
            task_score=float(self.task_scores[rank]),
            rank=int(rank),
            index_row=r,
        )

    @functools.cached_property
    def hits(self) -> tuple[RetrievalHit, ...]:
        """Every kept hit as a record, best first."""
        return tuple(self.hit(k) for k in range(len(self.rows)))

    @property
    def best(self) -> RetrievalHit:
        """The top hit (there is always at least one)."""
        return self.hit(0)

    @property
    def entry_ids(self) -> tuple[str, ...]:
        """Ids of the kept hits, best first."""
        return tuple(self.index.ids[int(r)] for r in self.rows)


def _norm_key(text: str) -> str:
    return " ".join(str(text).lower().split())


def _unit(vec: np.ndarray, name: str) -> np.ndarray:
    norm = float(np.linalg.norm(vec))
    if norm == 0.0:
        raise InputError(f"{name}: is all zeros, so it has no direction to compare")
    return vec / norm


def _centred(rows: np.ndarray, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows and unit descriptor after subtracting the mean of the non-zero rows (zero
    rows -- entries without features -- stay zero)."""
    has = np.linalg.norm(rows, axis=1) > 0
    if has.sum() < 2:
        return rows, desc
    mu = rows[has].mean(axis=0)
    out = np.where(has[:, None], rows - mu, 0.0)
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norms > 0, out / np.where(norms > 0, norms, 1.0), 0.0)
    d = desc - mu
    n = float(np.linalg.norm(d))
    return out, (d / n if n > 0 else d)


def retrieve(
    index: MemoryIndex,
    scene_descriptor: np.ndarray | None,
    task_embedding: np.ndarray,
    *,
    alpha: float = 0.5,
    exclude_objects: Iterable[str] = (),
    exclude_tasks: Iterable[str] = (),
    feature_model: str | None = None,
    text_model: str | None = None,
    top_k: int | None = None,
    centre_visual: bool = False,
) -> RetrievalResult:
    """Rank the memory for a scene descriptor and a task embedding.

    Args:
        index: the memory's cached descriptors (``MemoryStore.index()``).
        scene_descriptor: ``(D,)`` mean visual feature of the scene object (need not be unit),
            or ``None`` when the scene has no features: every visual score is then 0.
        task_embedding: ``(E,)`` embedding of the task text (need not be unit).
        alpha: weight of the visual similarity, in ``[0, 1]`` (paper: 0.5).
        exclude_objects: object names to leave out (case- and whitespace-insensitive).
        exclude_tasks: task texts to leave out (case- and whitespace-insensitive).
        feature_model: the backbone id of ``scene_descriptor``; when given it must equal the
            index's ``feature_model``.
        text_model: the text model id of ``task_embedding``; when given it must equal the
            index's ``text_model``.
        top_k: keep only the ``top_k`` best hits (``None``: all).
        centre_visual: compare the visual descriptors after subtracting the mean of the
            memory's featurized rows from both sides (and re-normalising), so that the
            direction every descriptor shares does not make all entries look alike. Off by
            default: measured in ``docs/benchmarks/retrieval.md``, it is an option, not a fix.

    Raises:
        InputError: bad shapes, non-finite values, zero vectors, ``alpha`` outside ``[0, 1]``.
        FeatureMismatchError: a model id or a dimension differs from the index's.
        PipelineError: the memory is empty or every entry was excluded.
    """
    if not isinstance(index, MemoryIndex):
        raise InputError(f"index: expected a MemoryIndex, got {type(index).__name__}")
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"alpha: must lie in [0, 1], got {alpha}")
    if top_k is not None and (not isinstance(top_k, int) or top_k < 1):
        raise InputError(f"top_k: must be a positive integer or None, got {top_k!r}")
    m = len(index)
    if m == 0:
        raise PipelineError(
            "the memory is empty: add entries first (e.g. `grim-studio memory add ...`)"
        )
    if feature_model is not None and index.feature_model not in (None, feature_model):
        raise FeatureMismatchError(
            f"the scene features come from {feature_model!r} but the memory index was built "
            f"with {index.feature_model!r}; re-featurize one of them with the same backbone"
        )
    if text_model is not None and index.text_model not in (None, text_model):
        raise FeatureMismatchError(
            f"the task embedding comes from {text_model!r} but the memory index was built "
            f"with {index.text_model!r}; embed the task with the same text model"
        )
    emb = as_array(task_embedding, "task_embedding", shape=(None,))
    desc = None
    if scene_descriptor is not None:
        desc = as_array(scene_descriptor, "scene_descriptor", shape=(None,))
    # a memory with no featurized entry has a (M, 0) visual block: nothing to compare
    if desc is not None and index.visual.shape[1] and desc.shape[0] != index.visual.shape[1]:
        raise FeatureMismatchError(
            f"scene_descriptor has dimension {desc.shape[0]} but the memory's visual features "
            f"have {index.visual.shape[1]} (model {index.feature_model!r})"
        )
    if index.task_embeddings.shape[1] and emb.shape[0] != index.task_embeddings.shape[1]:
        raise FeatureMismatchError(
            f"task_embedding has dimension {emb.shape[0]} but the memory's task embeddings "
            f"have {index.task_embeddings.shape[1]} (model {index.text_model!r})"
        )
    emb = _unit(emb, "task_embedding")

    keep = np.ones(m, dtype=bool)
    drop_obj = {_norm_key(o) for o in exclude_objects}
    drop_task = {_norm_key(t) for t in exclude_tasks}
    if drop_obj:
        keep &= np.array([_norm_key(o) not in drop_obj for o in index.object_names])
    if drop_task:
        keep &= np.array([_norm_key(t) not in drop_task for t in index.tasks])
    excluded = int(m - np.count_nonzero(keep))
    if excluded == m:
        raise PipelineError(
            f"nothing left to retrieve: all {m} memory entries were excluded "
            f"(objects {sorted(drop_obj)}, tasks {sorted(drop_task)})"
        )

    if top_k is not None and not centre_visual and top_k * 8 < m:
        return _retrieve_top_k(index, desc, emb, alpha, keep, top_k, excluded)

    # The two cosine similarities for the whole memory: one matrix-vector product each.
    if desc is None or index.visual.shape[1] == 0:
        visual = np.zeros(m)
    else:
        desc = _unit(desc, "scene_descriptor")
        rows_v = index.visual.astype(np.float64)
        if centre_visual:
            rows_v, desc = _centred(rows_v, desc)
        visual = np.clip(rows_v @ desc, -1.0, 1.0)
    if index.task_embeddings.shape[1] == 0:
        task = np.zeros(m)
    else:
        task = np.clip(index.task_embeddings.astype(np.float64) @ emb, -1.0, 1.0)
    joint = alpha * visual + (1.0 - alpha) * task

    rows = np.flatnonzero(keep)
    order = rows[np.argsort(-joint[rows], kind="stable")]
    if top_k is not None:
        order = order[:top_k]
    return RetrievalResult(
        index=index,
        rows=order,
        joint=joint[order],
        visual=visual[order],
        task_scores=task[order],
        excluded=excluded,
        n_entries=m,
        alpha=alpha,
    )


_FLOAT32_MARGIN = 1e-4
"""How far below the k-th float32 joint score a row may lie and still be rescored exactly: the
float32 error of a cosine of unit vectors is ~1e-6, so no row of the exact top k is missed."""


def _scores64(
    index: MemoryIndex, rows: np.ndarray, desc: np.ndarray | None, emb: np.ndarray, alpha: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(joint, visual, task) of ``rows`` in float64, as the full path computes them."""
    if desc is None or index.visual.shape[1] == 0:
        visual = np.zeros(len(rows))
    else:
        visual = np.clip(index.visual[rows].astype(np.float64) @ desc, -1.0, 1.0)
    if index.task_embeddings.shape[1] == 0:
        task = np.zeros(len(rows))
    else:
        task = np.clip(index.task_embeddings[rows].astype(np.float64) @ emb, -1.0, 1.0)
    return alpha * visual + (1.0 - alpha) * task, visual, task


def _retrieve_top_k(
    index: MemoryIndex,
    desc: np.ndarray | None,
    emb: np.ndarray,
    alpha: float,
    keep: np.ndarray,
    top_k: int,
    excluded: int,
) -> RetrievalResult:
    """The ``top_k`` hits of a large memory, equal to the full float64 ranking: every row is
    scored in float32 (no float64 copy of the index: at 100k rows that copy cost more than
    the products), and only the rows within :data:`_FLOAT32_MARGIN` of the k-th score are
    rescored in float64 and ranked (stable, by row order on ties, like the full path)."""
    m = len(index)
    joint32 = np.zeros(m, dtype=np.float32)
    if desc is not None and index.visual.shape[1]:
        desc = _unit(desc, "scene_descriptor")
        joint32 += alpha * np.clip(index.visual @ desc.astype(np.float32), -1.0, 1.0)
    if index.task_embeddings.shape[1]:
        joint32 += (1.0 - alpha) * np.clip(
            index.task_embeddings @ emb.astype(np.float32), -1.0, 1.0
        )
    joint32[~keep] = -np.inf
    k = min(top_k, int(np.count_nonzero(keep)))
    kth = np.partition(joint32, m - k)[m - k]
    cand = np.flatnonzero((joint32 >= kth - _FLOAT32_MARGIN) & keep)
    joint, visual, task = _scores64(index, cand, desc, emb, alpha)
    best = np.argsort(-joint, kind="stable")[:top_k]
    return RetrievalResult(
        index=index,
        rows=cand[best],
        joint=joint[best],
        visual=visual[best],
        task_scores=task[best],
        excluded=excluded,
        n_entries=m,
        alpha=alpha,
    )


# ---- a query sentence's short task name -----------------------------------------------------

_DETERMINERS = frozenset("the a an this that these those my your his her its our their".split())
_STOP_WORDS = _DETERMINERS | frozenset(
    """from with to it of into onto on in for some me please by at and or then up
    can could would will you i we us let lets let's want need help how do so just""".split()
)
_PARTICLES = ("over", "up", "down", "on", "off", "out", "away", "in")
_MEANS = frozenset("use using take grab hold get".split())
"""A first word that names the means, not the task: in "use the knife to peel" the task is
the verb after "to"."""
_IRREGULAR = {"drink": ("drank", "drunk"), "hold": ("held",), "take": ("took", "taken")}
_MAX_GAP = 3
"""A split phrasal task ("pick the mug up") may put at most this many words between its parts."""
_WORD = re.compile(r"[^\W_]+(?:'[^\W_]+)?")


def _words(text: str) -> list[str]:
    return _WORD.findall(text.casefold())


def _forms(verb: str) -> frozenset[str]:
    """``verb`` and its simple inflections (pours, poured, pouring; slicing; cutting)."""
    forms = {verb, verb + "s", verb + "es", verb + "ed", verb + "d", verb + "ing"}
    forms.update(_IRREGULAR.get(verb, ()))
    if verb.endswith("e"):
        forms.add(verb[:-1] + "ing")
    if len(verb) > 2 and verb[-1] == "y" and verb[-2] not in "aeiou":
        forms.update((verb[:-1] + "ies", verb[:-1] + "ied"))
    vowels = "aeiou"
    if (
        len(verb) >= 3
        and verb[-1] not in vowels + "wxy"
        and verb[-2] in vowels
        and verb[-3] not in vowels
        and len(re.findall(r"[aeiou]+", verb)) == 1
    ):  # one syllable ending consonant-vowel-consonant: cut -> cutting, stab -> stabbed
        forms.update((verb + verb[-1] + "ing", verb + verb[-1] + "ed"))
    return frozenset(forms)


def _task_parts(task: str) -> list[tuple[str, ...]]:
    """The word sequences a task may be written as: its own words ("pick up"), and a compound
    of a verb and a particle split in two ("handover" -> "hand over")."""
    words = tuple(_words(task))
    out = [words] if words else []
    if len(words) == 1:
        for p in _PARTICLES:
            w = words[0]
            if w.endswith(p) and len(w) > len(p) + 1:
                out.append((w[: -len(p)], p))
    return out


def _find(tokens: list[str], parts: tuple[str, ...]) -> int | None:
    """Where the first word of ``parts`` (inflected) starts in ``tokens`` -- the rest following
    in order, the last word at most :data:`_MAX_GAP` words after the one before -- or ``None``.
    A first word right after a determiner is a noun ("the scoop"), not the task."""
    verbs = _forms(parts[0])
    for i, tok in enumerate(tokens):
        if tok not in verbs or (i > 0 and tokens[i - 1] in _DETERMINERS):
            continue
        j = i
        for k, word in enumerate(parts[1:], start=1):
            gap = _MAX_GAP if k == len(parts) - 1 else 0
            nxt = next(
                (m for m in range(j + 1, j + 2 + gap) if m < len(tokens) and tokens[m] == word),
                None,
            )
            if nxt is None:
                break
            j = nxt
        else:
            return i
    return None


def task_from_query(
    sentence: str, known_tasks: Iterable[str], object_name: str | None = None
) -> str:
    """A short task name for a query sentence, to file a new memory entry under.

    Entries store a short task ("pour", "pick up") and their object apart, and retrieval embeds
    the two together (:func:`entry_task_embedding`), so a new entry is filed under the task the
    memory already uses when the sentence names one: the longest of ``known_tasks`` found as
    whole words (case-insensitive, simple inflections: "pouring" -> "pour"; a phrasal task may
    be split: "pick the mug up", "hand it over" -> "handover"), earliest first on a tie, in the
    spelling of ``known_tasks``. Otherwise the sentence's first word that is neither a stop word
    nor a word of ``object_name`` (with a particle right after it: "put down"; after "use ...
    to": the verb after "to"). Never empty: a sentence with no such word comes back stripped.

    Raises:
        InputError: ``sentence`` is empty.
    """
    if not isinstance(sentence, str) or not sentence.strip():
        raise InputError(f"query: must be a non-empty sentence, got {sentence!r}")
    tokens = _words(sentence)
    best: tuple[int, int, int, str] | None = None  # (-words, -letters, start, task)
    for task in dict.fromkeys(str(t).strip() for t in known_tasks if str(t).strip()):
        for parts in _task_parts(task):
            start = _find(tokens, parts)
            if start is not None:
                key = (-len(parts), -len(task), start, task)
                best = key if best is None or key < best else best
    if best is not None:
        return best[3]
    drop = _STOP_WORDS | set(_words(object_name or ""))
    content = [i for i, tok in enumerate(tokens) if tok not in drop]
    if not content:
        return " ".join(sentence.split())
    first = content[0]
    if tokens[first] in _MEANS and "to" in tokens[first + 1 :]:
        after = [i for i in content if i > tokens.index("to", first + 1)]
        if after:
            first = after[0]
    nxt = tokens[first + 1] if first + 1 < len(tokens) else None
    if nxt in _PARTICLES:
        return f"{tokens[first]} {nxt}"
    return tokens[first]
