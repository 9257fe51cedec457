"""Semantic segmentation metrics from a confusion matrix: per-class IoU / accuracy, mIoU, mAcc.

As in ScanNet's ``evaluate_semantic_label.py``: voxels whose ground truth is ``ignore_index``
are dropped; IoU_c = TP / (TP + FP + FN) and Acc_c = TP / (TP + FN); a class with a zero
denominator (absent from ground truth and predictions, or from ground truth for Acc) is
NaN and excluded from the means.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES


def _labels(preds: Tensor, num_classes: int) -> Tensor:
    if preds.dim() == 2:
        if preds.shape[1] != num_classes:
            raise ValueError(f"preds: expected [N, {num_classes}] scores, got {tuple(preds.shape)}")
        return preds.argmax(1)
    if preds.dim() != 1 or preds.dtype.is_floating_point:
        raise ValueError(f"preds: expected int labels [N] or scores [N, C], got {preds.dtype} {tuple(preds.shape)}")
    return preds


def confusion_matrix(
    preds: Tensor, target: Tensor, num_classes: int = NUM_CLASSES, ignore_index: int = IGNORE_INDEX
) -> Tensor:
    """int64 [C, C] confusion (rows = ground truth, cols = prediction).

    Args:
        preds: int64 [N] labels or float [N, C] scores (argmax taken).
        target: int64 [N] labels 0..C-1 or ``ignore_index`` (dropped).
    """
    pred = _labels(preds, num_classes)
    if target.shape != pred.shape:
        raise ValueError(f"target: expected shape {tuple(pred.shape)}, got {tuple(target.shape)}")
    valid = target != ignore_index
    pred, gt = pred[valid].long(), target[valid].long()
    if bool(((gt < 0) | (gt >= num_classes)).any()):
        raise ValueError(f"target: labels must be in 0..{num_classes - 1} or {ignore_index}")
    if bool(((pred < 0) | (pred >= num_classes)).any()):
        raise ValueError(f"preds: labels must be in 0..{num_classes - 1}")
    idx = gt * num_classes + pred
    return torch.bincount(idx, minlength=num_classes * num_classes).view(num_classes, num_classes)


def scores_from_confusion(confmat: Tensor) -> dict[str, Tensor]:
    """Metrics of a [C, C] confusion matrix (rows = ground truth).

    Returns float64 tensors: ``iou`` [C], ``acc`` [C] (NaN where undefined), ``miou``,
    ``macc`` (nan-means over classes), ``oacc`` (overall voxel accuracy; NaN if empty).
    """
    cm = confmat.to(torch.float64)
    tp = cm.diag()
    gt = cm.sum(1)
    pr = cm.sum(0)
    union = gt + pr - tp
    nan = torch.tensor(float("nan"), dtype=torch.float64, device=cm.device)
    iou = torch.where(union > 0, tp / union.clamp_min(1), nan)
    acc = torch.where(gt > 0, tp / gt.clamp_min(1), nan)
    total = cm.sum()
    oacc = tp.sum() / total if total > 0 else nan
    return {"iou": iou, "acc": acc, "miou": iou.nanmean(), "macc": acc.nanmean(), "oacc": oacc}


class SemanticMetrics(Metric):
    """Accumulating (DDP-syncable) confusion matrix; ``compute`` -> :func:`scores_from_confusion`."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, num_classes: int = NUM_CLASSES, ignore_index: int = IGNORE_INDEX, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_classes < 1:
            raise ValueError(f"num_classes: must be >= 1, got {num_classes}")
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        self.add_state(
            "confmat", default=torch.zeros(num_classes, num_classes, dtype=torch.long),
            dist_reduce_fx="sum",
        )

    def update(self, preds: Tensor, target: Tensor) -> None:
        """preds: int64 [N] or float [N, C]; target: int64 [N] (ignore_index dropped)."""
        self.confmat += confusion_matrix(preds, target, self.num_classes, self.ignore_index).to(
            self.confmat.device
        )

    def compute(self) -> dict[str, Tensor]:
        return scores_from_confusion(self.confmat)
