"""GRIM: Grasp Re-alignment via Iterative Matching -- training-free task-oriented grasping.

The algorithm library. It imports no UI and no CLI code.
"""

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
    "BundleError",
    "FeatureCloud",
    "FeatureMismatchError",
    "Grasp",
    "GraspSet",
    "GrimError",
    "GripperModel",
    "InputError",
    "LoadError",
    "MemoryEntry",
    "MemoryIndex",
    "MemoryStoreError",
    "ModelUnavailableError",
    "PipelineError",
    "RGBDView",
]
