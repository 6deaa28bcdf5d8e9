"""The GRIM pipeline: retrieve -> align -> transfer -> re-rank, as one object.

>>> grim = Grim(MemoryStore("memory_store"))                     # doctest: +SKIP
>>> pred = grim.predict(scene_cloud, "pour water")               # doctest: +SKIP
>>> pred.chosen.pose                                             # doctest: +SKIP

:meth:`Grim.predict` runs, for a scene object cloud and a task text:

1. *featurize* the scene (only when it has no features; the memory's backbone, rendered views),
2. *embed* the task (skipped when a ``task_embedding`` is passed),
3. *retrieve* the best memory entry (:func:`grim.retrieve.retrieve`),
4. *align* its cloud to the scene (:func:`grim.align.align`),
5. *transfer* its grasp, ``G_S = T_scene_from_memory · G_M`` (:func:`grim.transfer.transfer_grasp`),
6. *candidates*: sample them on the scene (:func:`grim.candidates.sample_candidates`) unless given,
   and add local candidates around ``G_S`` (:func:`grim.candidates.local_candidates`; beyond the
   paper, ``GrimConfig(local_candidates=False)`` is the paper's behaviour),
7. *re-rank* them against ``G_S`` (:func:`grim.transfer.rerank`) and choose the best.

:meth:`Grim.predict_frame` is the operating case, one RGB-D frame (:class:`grim.io.SceneFrame`):
it finds the target object, lifts its features from the frame's image and passes the camera as
the sampler's viewpoint. Without a viewpoint, the sampler estimates the camera of a cloud that
looks like one view (:func:`grim.candidates.estimate_viewpoint`), and the later steps use it.

Everything is returned in one :class:`Prediction` with the time of each stage, so a caller (the
studio, the CLI, the evaluation) can show every intermediate without recomputing.

Models are optional: a scene that already carries features and a precomputed
``task_embedding`` need neither a backbone nor a text encoder (the TaskGrasp evaluation runs so);
otherwise they are built lazily by name (``GrimConfig.backbone`` / ``GrimConfig.text_model``).

Ablations (the paper's Table "Ablation"): ``GrimConfig(align=AlignConfig(use_features=False))`` is
"w/o semantic alignment" (geometry-only coarse search); ``GrimConfig(refine=False)`` is
"w/o grasp refinement": the transferred grasp ``G_S`` itself is the answer, and candidates (when
given) are only ordered by how near their centre is to ``G_S`` (``s_position``), with no
orientation or quality term -- see :attr:`Prediction.scores`.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from grim._validate import as_array, readonly
from grim.align import AlignConfig, AlignmentResult, align
from grim.errors import FeatureMismatchError, InputError, PipelineError
from grim.features.backbones import DEFAULT_BACKBONE
from grim.features.text import DEFAULT_TEXT_ENCODER
from grim.gripper import DEFAULT_GRIPPER, GripperModel
from grim.memory.index import index_from_entries
from grim.retrieve import RetrievalResult, retrieve
from grim.transfer import RankedGrasps, rerank, transfer_grasp
from grim.types import FeatureCloud, Grasp, GraspSet, MemoryEntry, MemoryIndex

if TYPE_CHECKING:  # pragma: no cover
    from grim.candidates import ViewpointEstimate
    from grim.features.backbones import ImageBackbone
    from grim.features.text import TextEncoder
    from grim.io.scenes import SceneFrame
    from grim.memory import MemoryStore
    from grim.segmentation import TargetChoice

__all__ = ["GrimConfig", "Grim", "Prediction", "index_from_entries"]

_DEVICE = re.compile(r"[a-z_]+(:\d+)?")
"""The shape of a torch device string (``cpu``, ``cuda:1``); torch itself checks the rest."""


@dataclass(frozen=True)
class GrimConfig:
    """Options of the pipeline (defaults = the paper's values).

    Attributes:
        alpha: retrieval weight of the visual similarity (paper: 0.5).
        align: options of the semantic alignment (:class:`~grim.align.AlignConfig`).
        sigma: re-ranking position bandwidth, metres (paper: 0.02).
        w_task: re-ranking weight of ``S_task`` (paper: 0.95).
        w_geo: re-ranking weight of ``S_geo`` (paper: 0.05; 0 when candidates have no quality).
        n_candidates: candidates sampled on the scene when none are given (0: none, and no
            local candidates either, so ``G_S`` is the answer). 200: on the real single views
            the chosen grasps were the same as with 500 (the local candidates serve ``G_S``'s
            neighbourhood), at two thirds of the query's CPU (``docs/benchmarks/query.md``).
        refine: ``False`` is the "w/o grasp refinement" ablation (module docstring).
        seed: seed of the candidate sampler (the alignment has its own, ``align.seed``).
        backbone: image backbone id, used when the scene must be featurized (and to build the
            backbone lazily when none was passed).
        text_model: text encoder id (built lazily when none was passed; also the model id a
            precomputed ``task_embedding`` is taken to come from).
        n_virtual_views: rendered views when featurizing a scene without images.
        include_transferred: when the pipeline samples the candidates itself (not when
            candidates are passed in), also put the transferred grasp ``G_S`` among them,
            fitted to the scene (:func:`grim.candidates.fit_grasps`) and scored like the
            sampled ones (:func:`grim.candidates.evaluate_grasps`), if it is then
            collision-free, holds at least ``min_points_between`` points and (with a
            viewpoint) stays in seen space. Off by default: the paper has no such step, and on
            the example scenes it mostly replaces the refinement instead of helping it
            (``docs/benchmarks/gallery.md``). With ``local_candidates`` on, the local set
            holds ``G_S`` fitted to the scene too (its unperturbed member), so this option
            adds little there.
        local_candidates: when the pipeline samples the candidates itself, also add grasps
            around ``G_S`` -- perturbations of it fitted to the scene, collision-checked and
            scored like the sampled ones (:func:`grim.candidates.local_candidates`, ``kind``
            ``"local"``) -- so that when ``G_S`` lies on a graspable surface the chosen grasp
            is near it even where the global sampler found little there. Beyond the paper;
            ``False`` gives the paper's candidates, exactly as before
            (``docs/benchmarks/local_candidates.md``).
        device: torch device the models built from ``backbone`` / ``text_model`` run on
            (``"cpu"``, ``"cuda"``, ``"cuda:0"``); models passed to :class:`Grim` keep their
            own. Checked when a model is built: CUDA where there is none is a
            :class:`~grim.errors.ModelUnavailableError`.
    """

    alpha: float = 0.5
    align: AlignConfig = field(default_factory=AlignConfig)
    sigma: float = 0.02
    w_task: float = 0.95
    w_geo: float = 0.05
    n_candidates: int = 200
    refine: bool = True
    seed: int = 0
    backbone: str = DEFAULT_BACKBONE
    text_model: str = DEFAULT_TEXT_ENCODER
    n_virtual_views: int = 6
    include_transferred: bool = False
    local_candidates: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not isinstance(self.align, AlignConfig):
            raise InputError(f"GrimConfig.align: expected an AlignConfig, got {self.align!r}")
        if not 0.0 <= float(self.alpha) <= 1.0:
            raise InputError(f"GrimConfig.alpha: must lie in [0, 1], got {self.alpha}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise InputError(f"GrimConfig.sigma: must be > 0 metres, got {self.sigma}")
        for name in ("w_task", "w_geo"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise InputError(f"GrimConfig.{name}: must be finite and >= 0, got {val}")
        for name in ("n_candidates", "n_virtual_views", "seed"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 0:
                raise InputError(f"GrimConfig.{name}: must be an integer >= 0, got {val!r}")
        for name in ("backbone", "text_model"):
            val = getattr(self, name)
            if not isinstance(val, str) or not val.strip():
                raise InputError(f"GrimConfig.{name}: must be a non-empty model id, got {val!r}")
        for name in ("include_transferred", "local_candidates"):
            val = getattr(self, name)
            if not isinstance(val, bool):
                raise InputError(f"GrimConfig.{name}: must be True or False, got {val!r}")
        if not isinstance(self.device, str) or not _DEVICE.fullmatch(self.device.strip()):
            raise InputError(
                f"GrimConfig.device: expected a torch device such as 'cpu', 'cuda' or 'cuda:0', "
                f"got {self.device!r}"
            )


ChosenFrom = Literal["candidate", "transferred"]


@dataclass(frozen=True, eq=False)
class Prediction:
    """Everything :meth:`Grim.predict` computed, in the scene frame.

    Attributes:
        task: the task text.
        scene: the scene cloud as used (with features).
        retrieval: the ranked memory (:class:`~grim.retrieve.RetrievalResult`).
        entry: the retrieved :class:`~grim.types.MemoryEntry`.
        alignment: the alignment, with its full trace (``alignment.trace``).
        transferred: ``G_S = T_scene_from_memory · G_M``.
        candidates: the candidates in their input order (given or sampled), or ``None`` when
            there were none to consider (``refine=False`` without given candidates).
        ranked: the candidates re-ranked against ``G_S`` with every score component, best
            first; ``None`` like ``candidates``; empty (``ranked.is_empty``) for zero candidates.
        chosen: the grasp to execute: the best re-ranked candidate, or ``G_S`` itself when
            there is no candidate or refinement is off.
        chosen_from: ``"candidate"`` or ``"transferred"``.
        chosen_index: index of the chosen candidate in ``candidates`` (``None`` otherwise).
        notes: plain-language remarks (e.g. why ``G_S`` was chosen).
        timings_ms: wall time per stage: (``select_target``, :meth:`Grim.predict_frame` only),
            ``featurize``, ``embed``, ``retrieval``, ``entry``, ``pca``, ``coarse``, ``icp``,
            ``align``, ``transfer``, ``candidates``, ``local`` (the local candidates around
            ``G_S``), ``rerank``, ``total`` (stages that did not run are absent).
        config: the :class:`GrimConfig` used.
        viewpoint: ``(3,)`` the camera centre (scene frame) the candidate sampler used, or
            ``None``: the one :meth:`Grim.predict` was given (the local candidates used it
            too), or -- when none was given and candidates were sampled -- the one the sampler
            estimated from the cloud (then ``viewpoint_estimate`` is set; ``None`` for a
            complete or fused cloud, where none is found; the local candidates then use no
            camera).
        viewpoint_estimate: the sampler's estimate of the camera
            (:class:`~grim.candidates.ViewpointEstimate`) when ``viewpoint`` was estimated,
            ``None`` when it was given or there is none.
        target: how :meth:`Grim.predict_frame` found the target object in its frame (its
            ``indices`` into ``frame.cloud``, the mask or clusters, the rule), or ``None``
            when :meth:`Grim.predict` was given the object cloud itself.
    """

    task: str
    scene: FeatureCloud
    retrieval: RetrievalResult
    entry: MemoryEntry
    alignment: AlignmentResult
    transferred: Grasp
    candidates: GraspSet | None
    ranked: RankedGrasps | None
    chosen: Grasp
    chosen_from: ChosenFrom
    chosen_index: int | None
    notes: tuple[str, ...]
    timings_ms: Mapping[str, float]
    config: GrimConfig
    viewpoint: np.ndarray | None = None
    target: TargetChoice | None = None
    viewpoint_estimate: ViewpointEstimate | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "timings_ms", MappingProxyType(dict(self.timings_ms)))
        if self.viewpoint is not None:
            object.__setattr__(self, "viewpoint", readonly(np.asarray(self.viewpoint, float)))

    @property
    def retrieved_id(self) -> str:
        return self.entry.id

    @property
    def aligned_memory_points(self) -> np.ndarray:
        """``(N, 3)`` the retrieved entry's cloud moved onto the scene by the alignment: what
        the local candidates take for the scene object's unseen side."""
        return self.alignment.memory_points_in_scene(self.entry.cloud.points)

    @property
    def T_scene_from_memory(self) -> np.ndarray:
        return self.alignment.T_scene_from_memory

    @property
    def scores(self) -> np.ndarray:
        """``(N,)`` the score each candidate got, in the candidates' INPUT order: ``s_final``
        with refinement, ``s_position`` (nearness to ``G_S``) without. Empty when there are no
        candidates. This is what an evaluation ranks by."""
        if self.ranked is None or self.ranked.is_empty:
            return np.zeros(0)
        out = np.empty(len(self.ranked))
        vals = self.ranked.s_final if self.config.refine else self.ranked.s_position
        out[self.ranked.order] = vals
        return out


# ---- the transferred grasp as a candidate -----------------------------------------------------


def _with_transferred(
    scene: FeatureCloud,
    sampled: GraspSet,
    transferred: Grasp,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
) -> tuple[GraspSet, str]:
    """``sampled`` plus ``G_S`` fitted to the scene and scored like them, when it is a valid
    grasp there (:attr:`GrimConfig.include_transferred`); and a note saying what happened."""
    from grim.candidates import (
        DEFAULT_SAMPLER_CONFIG,
        GRASP_KINDS,
        SAMPLER_FIELDS,
        evaluate_grasps,
        fit_grasps,
    )

    fitted = fit_grasps(scene, transferred.as_set(), gripper=gripper)
    scored = evaluate_grasps(scene, fitted, gripper=gripper, viewpoint=viewpoint)
    f = scored.fields
    if f["fitted"][0] == 0:
        return sampled, "the transferred grasp was not added: nothing to hold between its pads"
    bad = []
    if f["collision_free"][0] == 0:
        bad.append("it collides with the scene")
    if f["points_between"][0] < DEFAULT_SAMPLER_CONFIG.min_points_between:
        bad.append("too few points between its pads")
    if f.get("occluded", np.zeros(1))[0] == 1:
        bad.append("it reaches into space the camera did not see")
    if bad:
        return sampled, "the transferred grasp was not added: " + "; ".join(bad)
    row = {k: f[k] for k in SAMPLER_FIELDS if k in f}
    row["kind"] = np.array([float(GRASP_KINDS.index("transferred"))])
    fitted = GraspSet(scored.rotations, scored.translations, scored.widths, row)
    return _joined(sampled, fitted), (
        "the transferred grasp, fitted to the scene, was added to the candidates"
    )


def _with_local(
    scene: FeatureCloud,
    sampled: GraspSet,
    transferred: Grasp,
    gripper: GripperModel,
    viewpoint: np.ndarray | None,
    memory_points: np.ndarray,
) -> tuple[GraspSet, str]:
    """``sampled`` plus the local candidates around ``G_S``
    (:attr:`GrimConfig.local_candidates`), after them; and a note saying what was found.
    ``memory_points`` (the aligned memory object, scene frame) stands in for the scene
    object's unseen side (:class:`grim.candidates.seen_space.Completion`)."""
    from grim.candidates import local_candidates

    found = local_candidates(
        scene, transferred, gripper=gripper, viewpoint=viewpoint, completion=memory_points
    )
    return _joined(sampled, found.grasps), found.summary()


def _joined(first: GraspSet, then: GraspSet) -> GraspSet:
    """``first`` followed by ``then``, with the sampler's fields (:data:`SAMPLER_FIELDS`)."""
    from grim.candidates import SAMPLER_FIELDS

    return GraspSet(
        np.concatenate([first.rotations, then.rotations]),
        np.concatenate([first.translations, then.translations]),
        np.concatenate([first.widths, then.widths]),
        {k: np.concatenate([first.fields[k], then.fields[k]]) for k in SAMPLER_FIELDS},
    )


# ---- the pipeline ----------------------------------------------------------------------------

EntryGetter = Callable[[str], MemoryEntry]


class Grim:
    """GRIM over one memory (see the module docstring).

    Args:
        memory: a :class:`~grim.memory.MemoryStore` (its ``index()`` and ``get()`` are used,
            so entries added later are seen), a sequence of :class:`~grim.types.MemoryEntry`,
            or a :class:`~grim.types.MemoryIndex` together with ``get_entry``.
        backbone: an image backbone (``grim.features.get_backbone``) or ``None`` (built from
            ``config.backbone`` the first time a scene needs features).
        text_encoder: a text encoder or ``None`` (built from ``config.text_model`` when first
            needed).
        config: :class:`GrimConfig`.
        get_entry: ``entry_id -> MemoryEntry``; required with a bare ``MemoryIndex``.
        gripper: the gripper model the candidate sampler uses.
    """

    def __init__(
        self,
        memory: MemoryStore | MemoryIndex | Sequence[MemoryEntry],
        backbone: ImageBackbone | None = None,
        text_encoder: TextEncoder | None = None,
        config: GrimConfig | None = None,
        *,
        get_entry: EntryGetter | None = None,
        gripper: GripperModel = DEFAULT_GRIPPER,
    ) -> None:
        self.config = GrimConfig() if config is None else config
        if not isinstance(self.config, GrimConfig):
            raise InputError(f"config: expected a GrimConfig, got {type(self.config).__name__}")
        if not isinstance(gripper, GripperModel):
            raise InputError(f"gripper: expected a GripperModel, got {type(gripper).__name__}")
        self.gripper = gripper
        self._backbone = backbone
        self._text_encoder = text_encoder
        self._index_fn: Callable[[], MemoryIndex]
        self._get: EntryGetter
        if isinstance(memory, MemoryIndex):
            if get_entry is None:
                raise InputError("memory: a bare MemoryIndex needs get_entry=(id -> MemoryEntry)")
            idx = memory
            self._index_fn = lambda: idx
            self._get = get_entry
        elif hasattr(memory, "index") and hasattr(memory, "get"):
            store: Any = memory
            self._index_fn = store.index
            self._get = get_entry if get_entry is not None else store.get
        elif isinstance(memory, Sequence) and not isinstance(memory, (str, bytes)):
            entries = list(memory)
            idx = index_from_entries(entries)
            by_id = {e.id: e for e in entries}
            self._index_fn = lambda: idx
            self._get = get_entry if get_entry is not None else by_id.__getitem__
        else:
            raise InputError(
                "memory: expected a MemoryStore, a sequence of MemoryEntry, or a MemoryIndex "
                f"with get_entry; got {type(memory).__name__}"
            )

    # -- models (lazy) -------------------------------------------------------------------------

    @property
    def backbone(self) -> ImageBackbone:
        if self._backbone is None:
            from grim.features import get_backbone

            self._backbone = get_backbone(self.config.backbone, device=self.config.device)
        return self._backbone

    @property
    def text_encoder(self) -> TextEncoder:
        if self._text_encoder is None:
            from grim.features import get_text_encoder

            self._text_encoder = get_text_encoder(self.config.text_model, device=self.config.device)
        return self._text_encoder

    def index(self) -> MemoryIndex:
        """The memory's current retrieval index."""
        return self._index_fn()

    # -- the query -----------------------------------------------------------------------------

    def predict(
        self,
        scene_cloud: FeatureCloud,
        task: str,
        *,
        task_embedding: np.ndarray | None = None,
        candidates: GraspSet | None = None,
        exclude_objects: Iterable[str] = (),
        exclude_tasks: Iterable[str] = (),
        entry_id: str | None = None,
        viewpoint: np.ndarray | None = None,
    ) -> Prediction:
        """Predict a task-oriented grasp on ``scene_cloud`` for ``task`` (module docstring).

        Args:
            scene_cloud: the scene object's cloud (scene frame), with or without features.
            task: the task text.
            task_embedding: ``(E,)`` precomputed embedding of ``task`` from the text model
                ``config.text_model`` (then no text encoder is needed).
            candidates: grasp candidates on the scene object (scene frame); ``None`` samples
                ``config.n_candidates`` of them (with ``refine=False``: none are sampled).
                A set of zero candidates is valid: ``G_S`` is then chosen and a note says so.
            exclude_objects: object names the retrieval must skip (held-out objects).
            exclude_tasks: task texts the retrieval must skip (held-out tasks).
            entry_id: use this memory entry instead of the retrieval's top hit (the studio's
                "choose another entry"); it must be among the hits left by the filters.
            viewpoint: ``(3,)`` the camera centre in the scene frame when the scene is one
                RGB-D view (e.g. ``view.T_world_from_camera[:3, 3]`` for a cloud from
                :func:`grim.io.rgbd_to_cloud`): the sampler then also makes one-face grasps
                and keeps them in space the camera saw (:func:`grim.candidates.sample_candidates`).

        Raises:
            InputError: bad arguments. FeatureMismatchError: the scene's features or the task
            embedding come from another model than the memory's. PipelineError: empty memory,
            nothing left after the filters, a retrieved entry without features.
        """
        cfg = self.config
        clock = _Clock()
        task, viewpoint = _checked_query(scene_cloud, task, candidates, viewpoint)
        index = self.index()
        if len(index) == 0:
            raise PipelineError(
                "the memory is empty: add entries first (e.g. `grim-studio memory add ...`)"
            )
        scene = self._scene_with_features(scene_cloud, index, clock)  # 1. featurize
        emb, text_model = self._task_embedding(task, task_embedding, clock)  # 2. embed
        with clock("retrieval"):  # 3. retrieve
            retrieval = retrieve(
                index,
                None if scene.features is None else scene.mean_feature(),
                emb,
                alpha=cfg.alpha,
                exclude_objects=exclude_objects,
                exclude_tasks=exclude_tasks,
                feature_model=scene.feature_model,
                text_model=text_model,
            )
        with clock("entry"):
            entry = self._entry(retrieval, entry_id)
        with clock("align"):  # 4. align
            alignment = align(entry.cloud, scene, cfg.align)
        clock.take(alignment.trace.timings_ms, ("pca", "coarse", "icp"))
        with clock("transfer"):  # 5. transfer
            memory_grasp = Grasp(alignment.memory_grasp_pose(entry.grasp.pose), entry.grasp.width)
            transferred = transfer_grasp(memory_grasp, alignment.T_scene_from_memory)
        notes: list[str] = []
        memory_points = alignment.memory_points_in_scene(entry.cloud.points)
        cands, estimate = self._candidates(  # 6. candidates
            scene, transferred, candidates, viewpoint, notes, clock, memory_points
        )
        if estimate is not None:
            viewpoint = estimate.centre
        ranked = None
        if cands is not None:
            with clock("rerank"):  # 7. re-rank
                ranked = rerank(
                    transferred, cands, sigma=cfg.sigma, w_task=cfg.w_task, w_geo=cfg.w_geo
                )
        chosen, chosen_from, chosen_index = _choose(transferred, cands, ranked, cfg.refine, notes)
        return Prediction(
            task=task,
            scene=scene,
            retrieval=retrieval,
            entry=entry,
            alignment=alignment,
            transferred=transferred,
            candidates=cands,
            ranked=ranked,
            chosen=chosen,
            chosen_from=chosen_from,
            chosen_index=chosen_index,
            notes=tuple(notes),
            timings_ms=clock.total(),
            config=cfg,
            viewpoint=viewpoint,
            viewpoint_estimate=estimate,
        )

    # -- the steps of predict ------------------------------------------------------------------

    def _scene_with_features(
        self, scene: FeatureCloud, index: MemoryIndex, clock: _Clock
    ) -> FeatureCloud:
        """The scene cloud, featurized with the memory's backbone when it has no features and
        the configuration needs them; its features must come from the memory's model."""
        cfg = self.config
        if scene.features is None and (cfg.align.use_features or cfg.alpha > 0):
            with clock("featurize"):
                from grim.features import featurize_cloud

                scene = featurize_cloud(scene, self.backbone, n_virtual_views=cfg.n_virtual_views)
        if scene.features is not None and index.feature_model not in (None, scene.feature_model):
            raise FeatureMismatchError(
                f"the scene's features come from {scene.feature_model!r} but the memory's from "
                f"{index.feature_model!r}; featurize the scene with {index.feature_model!r} "
                "(or refeaturize the memory)"
            )
        return scene

    def _task_embedding(
        self, task: str, task_embedding: np.ndarray | None, clock: _Clock
    ) -> tuple[np.ndarray, str]:
        """The task's embedding and the id of the text model it comes from."""
        if task_embedding is not None:
            emb = as_array(task_embedding, "task_embedding", shape=(None,))
            encoder = self._text_encoder
            return emb, str(encoder.id) if encoder is not None else self.config.text_model
        with clock("embed"):
            enc = self.text_encoder
            emb = np.asarray(enc.encode([task])[0], dtype=np.float64)
        return emb, str(enc.id)

    def _entry(self, retrieval: RetrievalResult, entry_id: str | None) -> MemoryEntry:
        """The retrieval's best entry, or ``entry_id`` when it is among the hits; it must carry
        features when the alignment uses them."""
        if entry_id is None:
            hit_id = retrieval.best.entry_id
        else:
            kept = set(retrieval.entry_ids)
            if entry_id not in kept:
                raise InputError(
                    f"entry_id {entry_id!r} is not among the {len(kept)} entries left by the "
                    "filters"
                )
            hit_id = entry_id
        entry = self._get(hit_id)
        if not isinstance(entry, MemoryEntry):
            raise PipelineError(f"the memory returned no entry for id {hit_id!r}")
        if self.config.align.use_features and entry.cloud.features is None:
            raise PipelineError(
                f"memory entry {entry.id!r} has no features, so it cannot be aligned "
                "semantically; run `grim-studio memory refeaturize` (or align geometry only)"
            )
        return entry

    def _candidates(
        self,
        scene: FeatureCloud,
        transferred: Grasp,
        candidates: GraspSet | None,
        viewpoint: np.ndarray | None,
        notes: list[str],
        clock: _Clock,
        memory_points: np.ndarray,
    ) -> tuple[GraspSet | None, ViewpointEstimate | None]:
        """The given candidates, or (with refinement on) candidates sampled on the scene,
        plus the fitted ``G_S`` when ``include_transferred`` is set and the local candidates
        around ``G_S`` when ``local_candidates`` is (timed as the stage ``local``); and the
        sampler's camera estimate when no ``viewpoint`` was given. The estimate serves the
        global sampler only (its yield on a bare single view); the local candidates and the
        fitted ``G_S`` use a given camera alone, since an estimate on the wrong side of the
        surface would put every grasp near ``G_S`` in "unseen" space (the hammer scene). The
        aligned memory object (``memory_points``) fills in the unseen side for the local
        candidates."""
        cfg = self.config
        if candidates is not None or not cfg.refine:
            return candidates, None
        with clock("candidates"):
            from grim.candidates import sample_candidates_with_view

            cands, estimate = sample_candidates_with_view(
                scene,
                gripper=self.gripper,
                n_candidates=cfg.n_candidates,
                seed=cfg.seed,
                viewpoint=viewpoint,
            )
            if estimate is not None:
                notes.append(
                    f"no viewpoint given: the sampler estimated the camera ({estimate.reason})"
                )
            if cfg.include_transferred:
                cands, note = _with_transferred(scene, cands, transferred, self.gripper, viewpoint)
                notes.append(note)
        if cfg.local_candidates and cfg.n_candidates > 0:
            with clock("local"):
                cands, note = _with_local(
                    scene, cands, transferred, self.gripper, viewpoint, memory_points
                )
            notes.append(note)
        return cands, estimate

    # -- one RGB-D frame -----------------------------------------------------------------------

    def predict_frame(
        self,
        frame: SceneFrame,
        task: str,
        *,
        pick: np.ndarray | None = None,
        **predict_kwargs: Any,
    ) -> Prediction:
        """:meth:`predict` on the target object of one RGB-D frame, the operating case.

        The target is chosen by :func:`grim.segmentation.select_target` (the frame's mask, else
        the cluster nearest ``pick``, else the largest object); its features are lifted from the
        frame's own image (the memory's come from camera images too; no virtual renders); the
        camera centre (``frame.viewpoint``) is the sampler's viewpoint. ``predict_kwargs`` go to
        :meth:`predict`, except ``viewpoint`` (the frame's camera is it). The prediction's
        ``target`` and ``viewpoint`` say what was used; ``timings_ms`` gains ``select_target``
        and ``featurize``, and its ``total`` counts them.

        Raises:
            InputError: ``frame`` is not a :class:`~grim.io.SceneFrame`, a ``viewpoint`` was
            passed, or the target cannot be found (:func:`~grim.segmentation.select_target`);
            else what :meth:`predict` raises.
        """
        from dataclasses import replace

        from grim.io.scenes import SceneFrame
        from grim.segmentation import select_target

        if not isinstance(frame, SceneFrame):
            raise InputError(f"frame: expected a SceneFrame, got {type(frame).__name__}")
        if "viewpoint" in predict_kwargs:
            raise InputError(
                "viewpoint: predict_frame uses the frame's camera (frame.viewpoint); "
                "call predict to give another"
            )
        _checked_query(frame.cloud, task, predict_kwargs.get("candidates"), None)  # before work
        clock = _Clock()
        with clock("select_target"):
            choice = select_target(frame, pick)
        target = self._frame_features(frame, frame.cloud.subset(choice.indices), clock)
        pred = self.predict(target, task, viewpoint=frame.viewpoint, **predict_kwargs)
        timings = {**clock.timings, **pred.timings_ms}
        timings["total"] = clock.total()["total"]  # from select_target to the answer
        return replace(pred, target=choice, timings_ms=timings)

    def _frame_features(
        self, frame: SceneFrame, target: FeatureCloud, clock: _Clock
    ) -> FeatureCloud:
        """``target`` with features lifted from ``frame.view`` (when the configuration uses
        features at all)."""
        cfg = self.config
        if not (cfg.align.use_features or cfg.alpha > 0):
            return target
        with clock("featurize"):
            from grim.features import featurize_cloud

            return featurize_cloud(target, self.backbone, views=[frame.view])


# ---- helpers of Grim.predict -------------------------------------------------------------------


class _Clock:
    """Wall-clock milliseconds of each named step of one query, and of the whole query."""

    def __init__(self) -> None:
        self._start = time.perf_counter()
        self.timings: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[name] = (time.perf_counter() - t0) * 1e3

    def take(self, timings: Mapping[str, float], names: Iterable[str]) -> None:
        """Copy a stage's own sub-timings (e.g. the alignment's pca/coarse/icp)."""
        self.timings.update({k: timings[k] for k in names if k in timings})

    def total(self) -> dict[str, float]:
        self.timings["total"] = (time.perf_counter() - self._start) * 1e3
        return self.timings


def _checked_query(
    scene_cloud: object, task: object, candidates: object, viewpoint: object
) -> tuple[str, np.ndarray | None]:
    """The stripped task and the viewpoint as an array; raises InputError on bad arguments."""
    if not isinstance(scene_cloud, FeatureCloud):
        raise InputError(f"scene_cloud: expected a FeatureCloud, got {type(scene_cloud).__name__}")
    if not isinstance(task, str) or not task.strip():
        raise InputError(f"task: must be a non-empty string, got {task!r}")
    if candidates is not None and not isinstance(candidates, GraspSet):
        raise InputError(f"candidates: expected a GraspSet, got {type(candidates).__name__}")
    checked_viewpoint = None if viewpoint is None else as_array(viewpoint, "viewpoint", shape=(3,))
    return task.strip(), checked_viewpoint


def _choose(
    transferred: Grasp,
    candidates: GraspSet | None,
    ranked: RankedGrasps | None,
    refine: bool,
    notes: list[str],
) -> tuple[Grasp, ChosenFrom, int | None]:
    """The answer: the best re-ranked candidate, else ``G_S`` itself (with a note saying why)."""
    if not refine:
        notes.append("refinement is off: the transferred grasp is the answer")
        return transferred, "transferred", None
    if ranked is None or ranked.is_empty or ranked.best is None:
        notes.append("no grasp candidates on the scene object: the transferred grasp is chosen")
        return transferred, "transferred", None
    index = ranked.best_index
    kind = None if candidates is None else candidates.fields.get("kind")
    if kind is not None and index is not None:
        from grim.candidates import GRASP_KINDS

        if kind[index] == GRASP_KINDS.index("transferred"):
            notes.append("the chosen candidate is the transferred grasp, fitted to the scene")
        elif kind[index] == GRASP_KINDS.index("local"):
            notes.append("the chosen candidate is a local candidate around the transferred grasp")
    return ranked.best, "candidate", index
