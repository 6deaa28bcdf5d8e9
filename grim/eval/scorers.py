"""Pipeline scorers for the TaskGrasp runner: GRIM and its ablations on the annotated grasps.

:class:`GrimScorer` scores one scan's annotated grasps for one task with
:meth:`grim.pipeline.Grim.predict`, the grasps being the candidates (no sampling) and
``w_geo = 0`` (they carry no quality), as in the paper's protocol. Methods:

* ``grim`` -- the full pipeline; a grasp's score is ``s_final`` (= ``0.95 * S_task``).
* ``no-semantic`` -- "w/o semantic alignment": the coarse alignment uses geometry only
  (``AlignConfig(use_features=False)``); retrieval is unchanged.
* ``no-refine`` -- "w/o grasp refinement": the transferred grasp is the answer; a grasp's score
  is its nearness to it (``s_position``), see :attr:`grim.pipeline.Prediction.scores`.

The scene is the scan's ``fused_pc_clean`` moved into the object-centred frame of its annotated
grasps (:meth:`grim.io.TaskGraspScan.object_centred_cloud`), optionally subsampled, featurized once
per object with the memory's backbone from rendered views (TaskGrasp stores no camera poses).
Features and task embeddings can be cached on disk (``cache_dir``) so that the four methods and
three splits featurize each object once.

Held-out settings: the memory's own object names and task texts that the held-out class/task
matches (:meth:`grim.eval.taskgrasp.HeldOut.excluded_names`) are excluded from retrieval.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping
from dataclasses import asdict, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from grim._atomic import atomic_write
from grim.errors import InputError, LoadError
from grim.eval.records import PIPELINE_METHODS, PairScore
from grim.eval.taskgrasp import HeldOut
from grim.features.backbones import DEFAULT_BACKBONE
from grim.features.text import DEFAULT_TEXT_ENCODER
from grim.types import FeatureCloud

FEATURE_CACHE_VERSION = 1


def method_config(method: str, **overrides: Any) -> Any:
    """The :class:`grim.pipeline.GrimConfig` of a method (``w_geo = 0``)."""
    from grim.pipeline import GrimConfig

    if method not in PIPELINE_METHODS:
        raise InputError(f"method {method!r}: use one of {', '.join(PIPELINE_METHODS)}")
    cfg = GrimConfig(w_geo=0.0, **overrides)
    if method == "no-semantic":
        cfg = replace(cfg, align=replace(cfg.align, use_features=False))
    elif method == "no-refine":
        cfg = replace(cfg, refine=False)
    return cfg


@lru_cache(maxsize=4)
def shared_backbone(name: str) -> Any:
    """The image backbone ``name``, built once per process (evaluation workers score many
    objects with one model; building it costs seconds)."""
    from grim.features import get_backbone

    return get_backbone(name)


@lru_cache(maxsize=4)
def shared_text_encoder(name: str) -> Any:
    """The text encoder ``name``, built once per process."""
    from grim.features import get_text_encoder

    return get_text_encoder(name)


def memory_fingerprint(memory_dir: Path) -> str:
    """sha256 over the live entries' (id, revision, object, task, models) -- changes whenever an
    entry is added, corrected or deleted."""
    from grim.memory import MemoryStore

    store = MemoryStore(memory_dir, create=False)
    rows = sorted(
        (s.id, s.revision, s.object_name, s.task, s.feature_model, s.text_model)
        for s in store.summaries()
    )
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def _points_key(points: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(points, dtype=np.float32).tobytes()).hexdigest()


class GrimScorer:
    """GRIM (or an ablation) as a :class:`grim.eval.records.PairScorer`.

    Args:
        memory_dir: the memory store folder.
        method: ``grim``, ``no-semantic`` or ``no-refine``.
        backbone: image backbone id for the scenes; default: the memory index's
            ``feature_model`` (scenes must match the memory's features).
        text_model: text encoder id; default: the memory index's ``text_model``.
        max_points: subsample each scene cloud to at most this many points (seeded); ``None``
            keeps all (TaskGrasp clouds hold ~50k points; alignment subsamples anyway).
        n_virtual_views: rendered views when featurizing a scene.
        image_size: side of the rendered views / backbone crops.
        cache_dir: folder for cached scene features and task embeddings (``None``: none).
        config: extra :class:`grim.pipeline.GrimConfig` fields (``alpha``, ``sigma`` ...).

    Models are built on first use and shared within a process (one backbone and one text
    encoder per id), so a worker loads each once whatever the number of runs.
    """

    needs_scan = True

    def __init__(
        self,
        memory_dir: Path | str,
        method: str = "grim",
        *,
        backbone: str | None = None,
        text_model: str | None = None,
        max_points: int | None = 4096,
        n_virtual_views: int = 6,
        image_size: int = 448,
        cache_dir: Path | str | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        from grim.memory import MemoryStore

        self.memory_dir = Path(memory_dir)
        self.method = method
        self.store = MemoryStore(self.memory_dir, create=False)
        index = self.store.index()
        if len(index) == 0:
            raise LoadError(f"{self.memory_dir}: the memory is empty; nothing to retrieve from")
        self.backbone_id = backbone or index.feature_model or DEFAULT_BACKBONE
        self.text_model_id = text_model or index.text_model or DEFAULT_TEXT_ENCODER
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            raise InputError(f"max_points: must be a positive integer or None, got {max_points!r}")
        self.max_points = max_points
        self.n_virtual_views = int(n_virtual_views)
        self.image_size = int(image_size)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.config = method_config(
            method,
            n_virtual_views=self.n_virtual_views,
            text_model=self.text_model_id,
            **dict(config or {}),
        )
        self._memory_fp = memory_fingerprint(self.memory_dir)
        self._grim: Any = None
        self._scene_for: tuple[str, FeatureCloud] | None = None

    def fingerprint(self) -> dict[str, Any]:
        cfg = asdict(self.config)
        cfg.pop("backbone", None)
        return {
            "method": self.method,
            "memory": self._memory_fp,
            "backbone": self.backbone_id,
            "text_model": self.text_model_id,
            "max_points": self.max_points,
            "image_size": self.image_size,
            "config": json.loads(json.dumps(cfg, default=str)),
        }

    # -- models and caches ---------------------------------------------------------------------

    @property
    def grim(self) -> Any:
        if self._grim is None:
            from grim.pipeline import Grim

            self._grim = Grim(
                self.store,
                backbone=None,  # built lazily below only when a scene needs features
                text_encoder=None,
                config=self.config,
            )
        return self._grim

    def _cache_file(self, kind: str, key: str) -> Path | None:
        if self.cache_dir is None:
            return None
        safe = hashlib.sha256(key.encode()).hexdigest()[:24]
        return self.cache_dir / kind / f"{safe}.npz"

    def _cached(self, path: Path | None, expect: str) -> tuple[np.ndarray, str] | None:
        """``(value, model id)`` from a cache file written for key ``expect``, else ``None``
        (absent, unreadable or written for another key: then it is recomputed)."""
        if path is None or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != expect:
                    return None
                return np.asarray(z["value"]), str(z["model"])
        except (OSError, ValueError, KeyError):
            return None

    def _store_cache(self, path: Path | None, key: str, value: np.ndarray, model: str) -> None:
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, key=np.array(key), value=value, model=np.array(model))
        atomic_write(path, buf.getvalue(), durable=False)  # a cache, validated on read

    def scene(self, scan: Any) -> FeatureCloud:
        """The scan's object-centred cloud (subsampled), with features of the backbone."""
        if self._scene_for is not None and self._scene_for[0] == scan.object_id:
            return self._scene_for[1]
        cloud = scan.object_centred_cloud()
        if self.max_points is not None and len(cloud) > self.max_points:
            rng = np.random.default_rng(0)
            cloud = cloud.subset(np.sort(rng.choice(len(cloud), self.max_points, replace=False)))
        needs = self.config.align.use_features or self.config.alpha > 0
        if needs:
            key = (
                f"v{FEATURE_CACHE_VERSION}|{self.backbone_id}|{self.n_virtual_views}|"
                f"{self.image_size}|{_points_key(cloud.points)}"
            )
            path = self._cache_file("scene_features", key)
            hit = self._cached(path, key)
            if hit is not None and hit[0].shape[0] == len(cloud):
                cloud = cloud.with_features(hit[0], hit[1])
            else:
                from grim.features import featurize_cloud

                cloud = featurize_cloud(
                    cloud,
                    shared_backbone(self.backbone_id),
                    n_virtual_views=self.n_virtual_views,
                    image_size=self.image_size,
                )
                assert cloud.features is not None and cloud.feature_model is not None
                self._store_cache(path, key, cloud.features, cloud.feature_model)
        self._scene_for = (scan.object_id, cloud)
        return cloud

    def task_embedding(self, task: str) -> np.ndarray:
        key = f"v{FEATURE_CACHE_VERSION}|{self.text_model_id}|{task}"
        path = self._cache_file("task_embeddings", key)
        hit = self._cached(path, key)
        if hit is not None:
            return hit[0]
        encoder = shared_text_encoder(self.text_model_id)
        emb = np.asarray(encoder.encode([task])[0], np.float32)
        self._store_cache(path, key, emb, str(encoder.id))
        return emb

    # -- scoring -------------------------------------------------------------------------------

    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> PairScore:
        scene = self.scene(scan)
        index = self.grim.index()
        objs, tasks = held_out.excluded_names(index.object_names, index.tasks)
        pred = self.grim.predict(
            scene,
            task,
            task_embedding=self.task_embedding(task),
            candidates=scan.grasps,
            exclude_objects=objs,
            exclude_tasks=tasks,
        )
        hit = pred.retrieval.best
        trace = pred.alignment
        info = {
            "retrieved_id": pred.retrieved_id,
            "retrieved_object": pred.entry.object_name,
            "retrieved_task": pred.entry.task,
            "joint": hit.joint,
            "excluded_entries": pred.retrieval.excluded,
            "fitness": float(trace.fitness),
            "total_ms": float(pred.timings_ms.get("total", float("nan"))),
        }
        return PairScore(pred.scores, info)
