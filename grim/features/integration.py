"""Where features meet the rest of GRIM: compatibility checks and memory featurization."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np

from grim.errors import FeatureMismatchError, InputError
from grim.features.backbones import ImageBackbone
from grim.features.lifting import featurize_cloud
from grim.features.text import TextEncoder
from grim.retrieve import entry_task_embedding
from grim.types import FeatureCloud, MemoryEntry

__all__ = [
    "RefeaturizeReport",
    "check_same_feature_model",
    "featurize_entry_inputs",
    "featurize_for_memory",
    "refeaturize_store",
    "strip_features",
]


def check_same_feature_model(a: FeatureCloud, b: FeatureCloud) -> str:
    """Raise :class:`FeatureMismatchError` unless both clouds carry features of one model.

    Returns the shared ``feature_model``. Features of different backbones live in different
    spaces (even at equal dimension), so comparing them would be meaningless.
    """
    for name, c in (("first", a), ("second", b)):
        if not isinstance(c, FeatureCloud):
            raise InputError(f"{name} cloud: expected a FeatureCloud, got {type(c).__name__}")
        if c.features is None:
            raise FeatureMismatchError(
                f"the {name} cloud has no features; featurize it first "
                "(grim-studio featurize / memory refeaturize)"
            )
    if a.feature_model != b.feature_model:
        raise FeatureMismatchError(
            f"features come from different models ({a.feature_model!r} vs {b.feature_model!r}); "
            f"refeaturize one side with the other's backbone (grim-studio memory refeaturize "
            f"--backbone NAME)"
        )
    if a.feature_dim != b.feature_dim:
        raise FeatureMismatchError(
            f"features of {a.feature_model!r} have different dimensions "
            f"({a.feature_dim} vs {b.feature_dim}); one of the clouds is corrupt"
        )
    return str(a.feature_model)


def strip_features(cloud: FeatureCloud) -> FeatureCloud:
    """The cloud without features (points, colours and normals kept)."""
    return dataclasses.replace(cloud, features=None, feature_model=None, feature_filled=None)


def featurize_for_memory(
    cloud: FeatureCloud,
    task: str,
    *,
    backbone: ImageBackbone,
    text_encoder: TextEncoder,
    n_virtual_views: int = 6,
    object_name: str | None = None,
) -> tuple[FeatureCloud, np.ndarray]:
    """Everything a new memory entry needs: per-point features and the task embedding.

    The cloud is featurized from ``n_virtual_views`` rendered views (a memory cloud comes
    without posed images) unless it already carries features of ``backbone``. The task is
    embedded with :func:`grim.retrieve.entry_task_embedding` (the task and "<task> the
    <object_name>"), as every writer of a memory entry does. Returns ``(cloud with features,
    task_embedding (E,) float32 unit vector)``; record ``text_encoder.id`` as the entry's
    ``text_model``.
    """
    if not isinstance(task, str) or not task.strip():
        raise InputError(f"task: must be a non-empty string, got {task!r}")
    if cloud.features is None or cloud.feature_model != backbone.id:
        cloud = featurize_cloud(strip_features(cloud), backbone, n_virtual_views=n_virtual_views)
    emb = entry_task_embedding(task.strip(), object_name, text_encoder)
    return cloud, emb


class _Store(Protocol):
    def entries(self) -> list[MemoryEntry]: ...

    def correct(self, entry_id: str, *, cloud: FeatureCloud | None = None) -> MemoryEntry: ...


@dataclasses.dataclass(frozen=True)
class RefeaturizeReport:
    """What :func:`refeaturize_store` did.

    Attributes:
        changed: ids that got a new revision with new features.
        skipped: ids whose features already came from the backbone (unchanged).
        feature_model: the backbone id now on every changed entry.
    """

    changed: tuple[str, ...]
    skipped: tuple[str, ...]
    feature_model: str


def refeaturize_store(
    store: _Store,
    backbone: ImageBackbone,
    *,
    force: bool = False,
    n_virtual_views: int = 6,
    on_entry: Callable[[MemoryEntry], None] | None = None,
) -> RefeaturizeReport:
    """Re-featurize every entry of a memory store with ``backbone``.

    Each changed entry gets a new revision (``store.correct(id, cloud=...)``; the previous
    revision is kept). Entries already featurized by ``backbone`` are skipped unless ``force``.
    ``on_entry`` is called after each entry (a progress bar hook).
    """
    changed: list[str] = []
    skipped: list[str] = []
    for entry in store.entries():
        if force or entry.cloud.feature_model != backbone.id:
            cloud = featurize_cloud(
                strip_features(entry.cloud), backbone, n_virtual_views=n_virtual_views
            )
            store.correct(entry.id, cloud=cloud)
            changed.append(entry.id)
        else:
            skipped.append(entry.id)
        if on_entry is not None:
            on_entry(entry)
    return RefeaturizeReport(tuple(changed), tuple(skipped), str(backbone.id))


def featurize_entry_inputs(
    cloud: FeatureCloud,
    task: str,
    *,
    backbone: ImageBackbone | None = None,
    text_encoder: TextEncoder | None = None,
    object_name: str | None = None,
) -> tuple[FeatureCloud, np.ndarray, str]:
    """``memory add``'s hook: features and task embedding with the default models.

    Builds the default backbone (``efficientnet-lite0``) and text encoder (``minilm``) when not
    given -- a few seconds per call; a long-running caller should build them once and pass
    them. ``object_name`` is the entry's object: the task embedding is
    :func:`grim.retrieve.entry_task_embedding` of the two. Returns ``(cloud with features,
    task_embedding, text_model id)``.
    """
    from grim.features.backbones import get_backbone
    from grim.features.text import get_text_encoder

    bb = backbone if backbone is not None else get_backbone()
    te = text_encoder if text_encoder is not None else get_text_encoder()
    out_cloud, emb = featurize_for_memory(
        cloud, task, backbone=bb, text_encoder=te, object_name=object_name
    )
    return out_cloud, emb, str(te.id)
