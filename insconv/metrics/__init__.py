"""Evaluation metrics: semantic mIoU / mAcc, ScanNet instance AP, incremental approximation error."""

from insconv.metrics.approx_error import (
    ApproxErrorTracker,
    approx_error,
    feature_error,
    semantic_error,
)
from insconv.metrics.instance_ap import (
    SCANNET_OVERLAPS,
    InstanceAPEvaluator,
    average_precision,
    instance_ap,
    predictions_from_ids,
)
from insconv.metrics.semantic import SemanticMetrics, confusion_matrix, scores_from_confusion

__all__ = [
    "SCANNET_OVERLAPS",
    "ApproxErrorTracker",
    "InstanceAPEvaluator",
    "SemanticMetrics",
    "approx_error",
    "average_precision",
    "confusion_matrix",
    "feature_error",
    "instance_ap",
    "predictions_from_ids",
    "scores_from_confusion",
    "semantic_error",
]
