"""GRIM: Grasp Re-alignment via Iterative Matching -- training-free task-oriented grasping.

The algorithm library. It imports no UI and no CLI code. The stages, in data-flow order:
:mod:`grim.io` (files -> records), :mod:`grim.features` (backbones, lifting, text, PCA),
:mod:`grim.memory` (the store and bundles), :func:`retrieve`, :func:`align`,
:func:`sample_candidates`, :func:`transfer_grasp` / :func:`rerank`, and :class:`Grim`, which wires
them and returns a :class:`Prediction`. Heavy models (torch) load only when a backbone or text
encoder is first used, and ``import grim`` itself loads only the version: each name below is
imported from its module on first use (PEP 562), so the CLI's ``--help`` and tools that need one
function do not pay for scipy, open3d or the pipeline.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

from grim._version import __version__ as __version__

if TYPE_CHECKING:  # the same names, eagerly, for type checkers and IDEs
    from grim._atomic import atomic_write
    from grim.align import AlignConfig, AlignmentResult, AlignmentTrace, IcpRun, align
    from grim.candidates import (
        SamplerConfig,
        candidates_from_graspnet_rows,
        candidates_from_poses,
        candidates_from_set,
        sample_candidates,
    )
    from grim.errors import (
        BundleError,
        FeatureMismatchError,
        GrimError,
        InputError,
        LoadError,
        MemoryStoreError,
        ModelUnavailableError,
        PipelineError,
    )
    from grim.gripper import DEFAULT_GRIPPER, GripperModel
    from grim.hand import hand_keypoints_to_grasp, hand_mesh_to_grasp
    from grim.memory import (
        BundleManifest,
        EntrySummary,
        MemoryStore,
        export_bundle,
        import_bundle,
        index_from_entries,
        read_bundle,
    )
    from grim.pipeline import Grim, GrimConfig, Prediction
    from grim.retrieve import RetrievalHit, RetrievalResult, retrieve
    from grim.segmentation import Segmentation, segment_objects
    from grim.transfer import RankedGrasps, rerank, transfer_grasp
    from grim.types import (
        SOURCES,
        FeatureCloud,
        Grasp,
        GraspSet,
        MemoryEntry,
        MemoryIndex,
        RGBDView,
    )

_LAZY: dict[str, str] = {
    "atomic_write": "grim._atomic",
    "AlignConfig": "grim.align",
    "AlignmentResult": "grim.align",
    "AlignmentTrace": "grim.align",
    "IcpRun": "grim.align",
    "align": "grim.align",
    "SamplerConfig": "grim.candidates",
    "candidates_from_graspnet_rows": "grim.candidates",
    "candidates_from_poses": "grim.candidates",
    "candidates_from_set": "grim.candidates",
    "sample_candidates": "grim.candidates",
    "BundleError": "grim.errors",
    "FeatureMismatchError": "grim.errors",
    "GrimError": "grim.errors",
    "InputError": "grim.errors",
    "LoadError": "grim.errors",
    "MemoryStoreError": "grim.errors",
    "ModelUnavailableError": "grim.errors",
    "PipelineError": "grim.errors",
    "DEFAULT_GRIPPER": "grim.gripper",
    "GripperModel": "grim.gripper",
    "hand_keypoints_to_grasp": "grim.hand",
    "hand_mesh_to_grasp": "grim.hand",
    "BundleManifest": "grim.memory",
    "EntrySummary": "grim.memory",
    "MemoryStore": "grim.memory",
    "export_bundle": "grim.memory",
    "import_bundle": "grim.memory",
    "index_from_entries": "grim.memory",
    "read_bundle": "grim.memory",
    "Grim": "grim.pipeline",
    "GrimConfig": "grim.pipeline",
    "Prediction": "grim.pipeline",
    "RetrievalHit": "grim.retrieve",
    "RetrievalResult": "grim.retrieve",
    "retrieve": "grim.retrieve",
    "Segmentation": "grim.segmentation",
    "segment_objects": "grim.segmentation",
    "RankedGrasps": "grim.transfer",
    "rerank": "grim.transfer",
    "transfer_grasp": "grim.transfer",
    "SOURCES": "grim.types",
    "FeatureCloud": "grim.types",
    "Grasp": "grim.types",
    "GraspSet": "grim.types",
    "MemoryEntry": "grim.types",
    "MemoryIndex": "grim.types",
    "RGBDView": "grim.types",
}
"""Public name -> the module that defines it."""


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'grim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


_SHADOWED = frozenset(n for n, m in _LAZY.items() if m == f"grim.{n}")
"""Functions named like the subpackage that defines them (``align``, ``retrieve``)."""


class _Package(types.ModuleType):
    """``grim`` itself: importing ``grim.align`` must not turn ``grim.align`` (the function, as
    the eager imports made it) into the subpackage."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


__all__ = [
    "DEFAULT_GRIPPER",
    "SOURCES",
    "align",
    "atomic_write",
    "AlignConfig",
    "AlignmentResult",
    "AlignmentTrace",
    "BundleError",
    "BundleManifest",
    "candidates_from_graspnet_rows",
    "candidates_from_poses",
    "candidates_from_set",
    "EntrySummary",
    "export_bundle",
    "FeatureCloud",
    "FeatureMismatchError",
    "Grasp",
    "GraspSet",
    "Grim",
    "GrimConfig",
    "GrimError",
    "GripperModel",
    "hand_keypoints_to_grasp",
    "hand_mesh_to_grasp",
    "IcpRun",
    "import_bundle",
    "index_from_entries",
    "InputError",
    "LoadError",
    "MemoryEntry",
    "MemoryIndex",
    "MemoryStore",
    "MemoryStoreError",
    "ModelUnavailableError",
    "PipelineError",
    "Prediction",
    "RankedGrasps",
    "read_bundle",
    "rerank",
    "RetrievalHit",
    "RetrievalResult",
    "retrieve",
    "RGBDView",
    "sample_candidates",
    "segment_objects",
    "SamplerConfig",
    "Segmentation",
    "transfer_grasp",
]
