"""Per-point semantic features and task embeddings.

* :mod:`~grim.features.backbones` -- image backbones (dense feature maps), by name.
* :mod:`~grim.features.lifting` -- features onto points from real or rendered RGB-D views;
  camera pose recovery for TaskGrasp views.
* :mod:`~grim.features.scan_views` -- the views of a TaskGrasp-layout scan folder, posed.
* :mod:`~grim.features.text` -- task text encoders, by name.
* :mod:`~grim.features.pca` -- joint PCA of two feature sets; PCA colours.
* :mod:`~grim.features.integration` -- compatibility checks and memory featurization.

Models load lazily (torch and transformers are imported when a model is built).
"""

from grim.features._hf import check_device
from grim.features.backbones import (
    DEFAULT_BACKBONE,
    DINOV2_DEFAULT_HUB_ID,
    ImageBackbone,
    available_backbones,
    backbone_names,
    get_backbone,
)
from grim.features.integration import (
    RefeaturizeReport,
    check_same_feature_model,
    featurize_for_memory,
    refeaturize_store,
    strip_features,
)
from grim.features.lifting import (
    LiftResult,
    correspondence_share,
    featurize_cloud,
    lift_cloud,
    lift_features,
    recover_camera_pose,
    render_views,
    visible_in_view,
)
from grim.features.pca import PCABasis, joint_pca, pca_colors
from grim.features.scan_views import ScanView, load_scan_views
from grim.features.text import (
    CLIP_DEFAULT_HUB_ID,
    DEFAULT_TEXT_ENCODER,
    TextEncoder,
    available_text_encoders,
    get_text_encoder,
    text_encoder_names,
)

__all__ = [
    "CLIP_DEFAULT_HUB_ID",
    "DEFAULT_BACKBONE",
    "DEFAULT_TEXT_ENCODER",
    "DINOV2_DEFAULT_HUB_ID",
    "ImageBackbone",
    "LiftResult",
    "PCABasis",
    "RefeaturizeReport",
    "ScanView",
    "TextEncoder",
    "available_backbones",
    "available_text_encoders",
    "backbone_names",
    "check_device",
    "check_same_feature_model",
    "correspondence_share",
    "featurize_cloud",
    "featurize_for_memory",
    "get_backbone",
    "get_text_encoder",
    "joint_pca",
    "lift_cloud",
    "lift_features",
    "load_scan_views",
    "pca_colors",
    "recover_camera_pose",
    "refeaturize_store",
    "render_views",
    "strip_features",
    "text_encoder_names",
    "visible_in_view",
]
