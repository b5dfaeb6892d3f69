"""Comparison of two SfM models: robust alignment (:mod:`.alignment`), per-image and
alignment-free pair errors (:mod:`.metrics`), text and thresholds (:mod:`.report`), and
``mvs sfm --check`` (:mod:`.check`)."""

from mvs_cli.eval.sfm.alignment import angle_between_deg, rotation_angle_deg
from mvs_cli.eval.sfm.metrics import (
    AUC_THRESHOLDS_DEG,
    ImageError,
    ModelComparison,
    PairStats,
    compare_models,
    pose_auc,
    relative_pose_errors,
)
from mvs_cli.eval.sfm.report import exceeds, format_comparison

__all__ = [
    "AUC_THRESHOLDS_DEG",
    "ImageError",
    "ModelComparison",
    "PairStats",
    "angle_between_deg",
    "compare_models",
    "exceeds",
    "format_comparison",
    "pose_auc",
    "relative_pose_errors",
    "rotation_angle_deg",
]
