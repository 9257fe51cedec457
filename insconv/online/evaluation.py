"""Evaluation of online predictions: per-scene and data-set metrics (:class:`SceneEvaluator`:
mIoU / mAcc / per-class IoU from one confusion matrix, ScanNet instance AP), the per-frame
curve's scalars, and the transfer of voxel predictions to mesh vertices for the ScanNet
benchmark files."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from insconv.data.labels import NUM_CLASSES, SCANNET20_CLASSES, THING_CLASSES
from insconv.metrics.instance_ap import InstanceAPEvaluator
from insconv.metrics.semantic import confusion_matrix, scores_from_confusion
from insconv.metrics.submission import write_instance_submission, write_semantic_submission
from insconv.online.pipeline import (
    ScenePrediction,
)
from insconv.online.records import SequenceResult


def _nan_to_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


class SceneEvaluator:
    """Semantic and instance metrics over one or more predicted scenes, on their voxels
    (:meth:`add`) or on their scan meshes' vertices (:meth:`add_on_vertices`, the ScanNet
    benchmark's protocol with ``min_region_size`` :data:`BENCHMARK_MIN_REGION_VERTICES`).

    Args:
        num_classes: semantic classes (ScanNet-20).
        min_region_size: smallest evaluated instance, in the points scored (ScanNet: 100 mesh
            vertices; voxels at 5 cm are much coarser).
        class_names: names by class id.
    """

    def __init__(self, num_classes: int = NUM_CLASSES, min_region_size: int = 10,
                 class_names: Sequence[str] = SCANNET20_CLASSES) -> None:
        self.num_classes = num_classes
        self.class_names = list(class_names)
        self.confmat = torch.zeros(num_classes, num_classes, dtype=torch.int64)
        self.ap = InstanceAPEvaluator(
            thing_classes=THING_CLASSES, min_region_size=min_region_size, class_names=self.class_names
        )
        # class-agnostic: every thing class counts as one, so masks are scored apart from labels
        self.ap_any = InstanceAPEvaluator(thing_classes=THING_CLASSES[:1], min_region_size=min_region_size)

    def add(self, pred: ScenePrediction) -> None:
        """Add one scene's predictions (``pred.semantic`` / ``pred.instance`` over its voxels)."""
        self._add(pred.semantic, pred.gt_semantic, pred.gt_instance, pred.instance_masks(), pred.instance_labels,
                  pred.instance_scores)  # fmt: skip

    def add_on_vertices(self, pred: ScenePrediction, vertices: np.ndarray, gt_semantic: np.ndarray,
                        gt_instance: np.ndarray, voxel_size: float) -> None:  # fmt: skip
        """Add one scene's predictions transferred to its mesh vertices ``[V, 3]`` (nearest voxel
        centre, as the submission export writes them: every vertex, observed or not, carries a
        label) against the vertices' ground truth ``gt_semantic`` / ``gt_instance`` ``[V]``."""
        sem, masks, labels, scores = prediction_on_vertices(pred, vertices, voxel_size)
        self._add(sem, np.asarray(gt_semantic, np.int64), np.asarray(gt_instance, np.int64), masks, labels, scores)

    def _add(self, semantic: np.ndarray, gt_semantic: np.ndarray, gt_instance: np.ndarray, masks: np.ndarray,
             labels: np.ndarray, scores: np.ndarray) -> None:  # fmt: skip
        self.confmat += confusion_matrix(torch.from_numpy(semantic), torch.from_numpy(gt_semantic), self.num_classes)
        self.ap.add_scene(gt_semantic, gt_instance, masks, labels, scores)
        gt_any, pred_any = (np.where(np.isin(lab, THING_CLASSES), THING_CLASSES[0], lab)
                            for lab in (gt_semantic, labels))
        self.ap_any.add_scene(gt_any, gt_instance, masks, pred_any, scores)

    def compute(self) -> dict[str, Any]:
        """``miou``, ``macc``, ``oacc``, ``ap``, ``ap50``, ``ap25``, their class-agnostic
        ``ap_any``, ``ap50_any``, ``ap25_any`` (every thing class as one: mask quality apart
        from labels) (percent, None when undefined), ``iou`` / ``acc`` / ``ap_per_class``:
        {class name: percent or None}."""
        s = scores_from_confusion(self.confmat)
        a = self.ap.compute()
        a_any = self.ap_any.compute()
        pct = lambda v: _nan_to_none(100.0 * float(v))  # noqa: E731
        return {
            "miou": pct(s["miou"]),
            "macc": pct(s["macc"]),
            "oacc": pct(s["oacc"]),
            "ap": pct(a["ap"]),
            "ap50": pct(a["ap50"]),
            "ap25": pct(a["ap25"]),
            "ap_any": pct(a_any["ap"]),
            "ap50_any": pct(a_any["ap50"]),
            "ap25_any": pct(a_any["ap25"]),
            "iou": {n: pct(v) for n, v in zip(self.class_names, s["iou"].tolist())},
            "acc": {n: pct(v) for n, v in zip(self.class_names, s["acc"].tolist())},
            "ap_per_class": {v["name"]: {k: pct(v[k]) for k in ("ap", "ap50", "ap25")}
                             for v in a["per_class"].values()},
        }


CURVE_SCALARS = ("miou", "macc", "ap", "ap50", "ap25")
"""Scalar metrics of a per-frame curve point (each point also has the per-class ``iou``)."""


def mean_defined(values: Iterable[float | None]) -> float | None:
    """Mean of the values that are not None (None when there are none)."""
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate_prediction(pred: ScenePrediction, min_region_size: int = 10) -> dict[str, Any]:
    """Metrics of one scene (see :meth:`SceneEvaluator.compute`)."""
    ev = SceneEvaluator(min_region_size=min_region_size)
    ev.add(pred)
    return ev.compute()


def prediction_on_vertices(pred: ScenePrediction, vertices: np.ndarray, voxel_size: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Transfer voxel predictions to mesh vertices ``[V, 3]`` (nearest voxel centre), as the
    submission export writes them.

    Returns ``(semantic int64 [V], masks bool [K, V], labels int64 [K], scores float64 [K])`` for
    the ``K`` predicted instances that keep at least one vertex.
    """
    if len(pred.grid) == 0:
        raise ValueError("prediction has no voxels to transfer to the mesh")
    tree = cKDTree(pred.grid.astype(np.float64) * voxel_size)
    _, idx = tree.query(np.asarray(vertices, dtype=np.float64), k=1)
    masks = pred.instance[idx][None, :] == pred.instance_ids[:, None]
    keep = masks.any(axis=1)
    return pred.semantic[idx], masks[keep], pred.instance_labels[keep], pred.instance_scores[keep]


def export_submission(res: SequenceResult, vertices: np.ndarray, voxel_size: float, out_dir: Path) -> dict[str, str]:
    """ScanNet benchmark files for one scene: ``semantic/<scene>.txt`` and
    ``instance/<scene>.txt`` + masks. Returns the written paths."""
    if res.prediction is None:
        raise ValueError(f"{res.name}: no prediction to export")
    sem, masks, labels, scores = prediction_on_vertices(res.prediction, vertices, voxel_size)
    sem_path = write_semantic_submission(Path(out_dir) / "semantic", res.name, sem)
    inst_path = write_instance_submission(Path(out_dir) / "instance", res.name, masks, labels, scores)
    return {"semantic": str(sem_path), "instance": str(inst_path)}
