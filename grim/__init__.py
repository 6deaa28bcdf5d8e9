"""GRIM: Grasp Re-alignment via Iterative Matching -- training-free task-oriented grasping.

The algorithm library. It imports no UI and no CLI code. The stages, in data-flow order:
:mod:`grim.io` (files -> records), :mod:`grim.features` (backbones, lifting, text, PCA),
:mod:`grim.memory` (the store and bundles), :func:`retrieve`, :func:`align`,
:func:`sample_candidates`, :func:`transfer_grasp` / :func:`rerank`, and :class:`Grim`, which wires
them and returns a :class:`Prediction`. Heavy models (torch) load only when a backbone or text
encoder is first used.
"""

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
    read_bundle,
)
from grim.pipeline import Grim, GrimConfig, Prediction, index_from_entries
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

__version__ = "0.1.0"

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
