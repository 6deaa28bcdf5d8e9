"""Every file format GRIM reads or writes (except the memory store's own files).

Loaders validate once, at this boundary: shape, dtype, finite values, non-empty, never a
pickle (``allow_pickle=False`` always); every failure is a :class:`grim.errors.LoadError` whose
message names the file and the problem. What a file declares (header counts, a zip's sizes) is
checked against its size and :data:`MAX_POINTS` / :data:`MAX_ARRAY_BYTES` / :data:`MAX_FILE_BYTES`
before anything is allocated. Writers are atomic (temp file, fsync, rename).
"""

from grim.gripper import GRASP_FORMATS, GraspFormat
from grim.io._files import MAX_ARRAY_BYTES, MAX_FILE_BYTES, MAX_POINTS
from grim.io.clouds import CLOUD_SUFFIXES, load_cloud, load_cloud_bytes, save_cloud
from grim.io.grasps import (
    AcronymGrasps,
    grasps_to_format,
    load_acronym_h5,
    load_grasps,
    save_grasps,
)
from grim.io.rgbd import image_shape, load_intrinsics, load_rgbd, rgbd_to_cloud
from grim.io.scenes import SceneFrame, load_scene_folder, view_indices
from grim.io.taskgrasp import (
    TaskGraspScan,
    TaskGraspView,
    load_taskgrasp_scan,
    load_taskgrasp_views,
)

__all__ = [
    "CLOUD_SUFFIXES",
    "GRASP_FORMATS",
    "MAX_ARRAY_BYTES",
    "MAX_FILE_BYTES",
    "MAX_POINTS",
    "AcronymGrasps",
    "GraspFormat",
    "SceneFrame",
    "TaskGraspScan",
    "TaskGraspView",
    "grasps_to_format",
    "image_shape",
    "load_acronym_h5",
    "load_cloud",
    "load_cloud_bytes",
    "load_grasps",
    "load_intrinsics",
    "load_rgbd",
    "load_scene_folder",
    "load_taskgrasp_scan",
    "load_taskgrasp_views",
    "rgbd_to_cloud",
    "save_cloud",
    "save_grasps",
    "view_indices",
]
