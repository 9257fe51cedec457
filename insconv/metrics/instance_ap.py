"""ScanNet instance-segmentation AP (protocol of ScanNet's ``evaluate_semantic_instance.py``).

Protocol, per class and per overlap threshold t in ``np.arange(0.5, 0.95, 0.05)`` and 0.25:

* ground-truth instances are the distinct (instance id > 0, thing label) pairs of a scene;
  those with fewer than ``min_region_size`` points are not evaluated (but a prediction
  overlapping them is not penalised for it); points not in any thing instance (stuff,
  ignored, instance 0) are *void*;
* predictions with a non-thing label or fewer than ``min_region_size`` points are dropped;
  the rest are visited in order of decreasing confidence;
* each ground truth takes, among the predictions of its class with IoU > t that no earlier
  ground truth took, the first (= most confident) one as a true positive; further such
  predictions are false positives (duplicates); ground truths without a match are misses;
* an unmatched prediction (IoU <= t with every ground truth of its class) is a false
  positive unless more than a fraction t of its points are void or belong to small
  ground truths of its class;
* AP integrates the precision-recall curve of all scenes as the benchmark does (one point
  per distinct confidence plus (recall 0, precision 1), trapezoid-like step widths);
  AP = 0 for a class with ground truth but no prediction, NaN for a class without
  ground truth (excluded from the means).

``ap`` averages over classes and the thresholds 0.5:0.95, ``ap50`` / ``ap25`` over classes
at 0.5 / 0.25. With the default arguments the numbers equal the official script's when its
prediction files list the masks by decreasing confidence (the official script visits them
in file order).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from insconv.data.labels import SCANNET20_CLASSES, THING_CLASSES

SCANNET_OVERLAPS = tuple(float(x) for x in np.append(np.arange(0.5, 0.95, 0.05), 0.25))


def _np(x: Any, name: str, dtype=None) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x)
    except Exception as e:  # pragma: no cover - defensive
        raise ValueError(f"{name}: not array-like ({e})") from e
    return arr if dtype is None else arr.astype(dtype, copy=False)


@dataclass
class _Scene:
    gt_label: np.ndarray  # [G]
    gt_count: np.ndarray  # [G]
    pred_label: np.ndarray  # [P] sorted by decreasing score
    pred_score: np.ndarray  # [P]
    pred_count: np.ndarray  # [P]
    pred_void: np.ndarray  # [P] points on void ground truth
    inter: np.ndarray  # [P, G] intersection counts


def average_precision(y_true: np.ndarray, y_score: np.ndarray, hard_false_negatives: int) -> float:
    """The benchmark's AP of scored detections.

    Args:
        y_true: [E] 1 = true positive, 0 = false positive; y_score: [E] confidences.
        hard_false_negatives: ground truths without any match.
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    y_score = np.asarray(y_score, dtype=np.float64)
    if y_true.size == 0:
        return 0.0
    order = np.argsort(y_score, kind="stable")
    y_score_sorted = y_score[order]
    cumsum = np.cumsum(y_true[order])
    _, unique_idx = np.unique(y_score_sorted, return_index=True)
    num_pr = len(unique_idx) + 1
    num_examples = len(y_score_sorted)
    num_true = cumsum[-1]
    precision = np.zeros(num_pr)
    recall = np.zeros(num_pr)
    cumsum = np.append(cumsum, 0.0)  # cumsum[-1] -> 0 for the lowest threshold
    for i, idx in enumerate(unique_idx):
        below = cumsum[idx - 1]  # true positives scored strictly below this threshold
        tp = num_true - below
        fp = num_examples - idx - tp
        fn = below + hard_false_negatives
        precision[i] = tp / (tp + fp)
        recall[i] = tp / (tp + fn) if tp + fn > 0 else 0.0
    precision[-1] = 1.0
    recall[-1] = 0.0
    r = np.concatenate([[recall[0]], recall, [0.0]])
    step = np.convolve(r, [-0.5, 0.0, 0.5], "valid")
    return float(np.dot(precision, step))


BENCHMARK_MIN_REGION_VERTICES = 100
"""The ScanNet benchmark's smallest evaluated instance (evaluate_semantic_instance.py
``min_region_sizes``), in mesh vertices, for ground truth and predictions alike."""


class InstanceAPEvaluator:
    """Accumulates scenes, then computes ScanNet AP / AP50 / AP25 overall and per class.

    Args:
        thing_classes: evaluated class ids (default ScanNet-20 ids 2..19, 18 classes).
        min_region_size: minimum points of an evaluated instance (ScanNet: 100 vertices;
            use fewer for 5 cm voxels).
        overlaps: IoU thresholds (default 0.5:0.05:0.9 and 0.25).
        class_names: names indexed by class id (default the ScanNet-20 names; None -> ids).
    """

    def __init__(
        self,
        thing_classes: Sequence[int] = THING_CLASSES,
        min_region_size: int = BENCHMARK_MIN_REGION_VERTICES,
        overlaps: Sequence[float] = SCANNET_OVERLAPS,
        class_names: Sequence[str] | None = SCANNET20_CLASSES,
    ) -> None:
        self.thing_classes = tuple(int(c) for c in thing_classes)
        if len(self.thing_classes) == 0:
            raise ValueError("thing_classes: empty")
        if min_region_size < 1:
            raise ValueError(f"min_region_size: must be >= 1, got {min_region_size}")
        self.min_region_size = int(min_region_size)
        self.overlaps = tuple(float(o) for o in overlaps)
        if len(self.overlaps) == 0 or not all(0.0 <= o < 1.0 for o in self.overlaps):
            raise ValueError(f"overlaps: expected thresholds in [0, 1), got {self.overlaps}")
        if class_names is not None and len(class_names) <= max(self.thing_classes):
            raise ValueError("class_names: must cover every thing class id")
        self.class_names = None if class_names is None else [str(n) for n in class_names]
        self._scenes: list[_Scene] = []

    def reset(self) -> None:
        self._scenes = []

    def __len__(self) -> int:
        return len(self._scenes)

    def summaries(self) -> list:
        """The added scenes' match summaries (picklable), e.g. to gather them from several processes."""
        return list(self._scenes)

    def add_summaries(self, summaries: Sequence) -> None:
        """Add scenes summarised by another evaluator's :meth:`summaries`."""
        if not all(isinstance(s, _Scene) for s in summaries):
            raise TypeError("add_summaries: expected the items of InstanceAPEvaluator.summaries()")
        self._scenes.extend(summaries)

    def add_scene(
        self,
        gt_semantic: Any,
        gt_instance: Any,
        pred_masks: Any,
        pred_labels: Any,
        pred_scores: Any,
    ) -> None:
        """Add one scene.

        Args:
            gt_semantic: int [N] labels (any label outside ``thing_classes``, e.g. the ignore
                label -100, is void); gt_instance: int [N]
                (0 = none, ids per scene).
            pred_masks: bool [P, N] (or a sequence of P bool [N] masks); may be P = 0.
            pred_labels: int [P] class ids; pred_scores: float [P] confidences.
        """
        sem = _np(gt_semantic, "gt_semantic", np.int64).reshape(-1)
        inst = _np(gt_instance, "gt_instance", np.int64).reshape(-1)
        n = sem.shape[0]
        if inst.shape[0] != n:
            raise ValueError(f"gt_instance: expected {n} entries like gt_semantic, got {inst.shape[0]}")
        if isinstance(pred_masks, (list, tuple)):
            pred_masks = (np.stack([_np(m, "pred_masks", bool) for m in pred_masks]) if pred_masks
                          else np.zeros((0, n), bool))
        masks = _np(pred_masks, "pred_masks")
        if masks.ndim != 2 or masks.shape[1] != n:
            raise ValueError(f"pred_masks: expected shape [P, {n}], got {masks.shape}")
        masks = masks.astype(bool, copy=False)
        labels = _np(pred_labels, "pred_labels", np.int64).reshape(-1)
        scores = _np(pred_scores, "pred_scores", np.float64).reshape(-1)
        if labels.shape[0] != masks.shape[0] or scores.shape[0] != masks.shape[0]:
            raise ValueError(
                f"pred_labels / pred_scores: expected {masks.shape[0]} entries, got "
                f"{labels.shape[0]} / {scores.shape[0]}"
            )
        if not np.all(np.isfinite(scores)):
            raise ValueError("pred_scores: must be finite")

        things = np.asarray(self.thing_classes, dtype=np.int64)
        is_inst = (inst > 0) & np.isin(sem, things)
        if np.any(inst < 0):
            raise ValueError("gt_instance: ids must be >= 0")
        # ground-truth instances: distinct (label, instance) pairs, label-major like ScanNet
        stride = int(inst.max(initial=0)) + 1
        key = np.where(is_inst, sem * stride + inst, -1)
        uniq, gidx = np.unique(key, return_inverse=True)
        gidx = gidx.reshape(-1)
        if uniq.size and uniq[0] == -1:
            uniq, gidx = uniq[1:], gidx - 1
        gt_label = uniq // stride
        gt_count = np.bincount(gidx[gidx >= 0], minlength=uniq.size)
        num_gt = uniq.size

        count = masks.sum(1)
        keep = np.isin(labels, things) & (count >= self.min_region_size)
        order = np.flatnonzero(keep)
        order = order[np.argsort(-scores[order], kind="stable")]
        masks, labels, scores, count = masks[order], labels[order], scores[order], count[order]
        void = ~(gidx >= 0)
        pred_void = (masks & void[None, :]).sum(1)
        p_idx, pt = np.nonzero(masks & (gidx >= 0)[None, :])
        inter = np.bincount(p_idx * num_gt + gidx[pt], minlength=len(order) * num_gt)
        inter = inter.reshape(len(order), num_gt)
        self._scenes.append(_Scene(gt_label, gt_count, labels, scores, count, pred_void, inter))

    def add_clusters(self, gt_semantic: Any, gt_instance: Any, clusters: Any) -> None:
        """Add one scene from a clustering result: any object with ``instance_ids`` [N]
        (0 = none, else 1..K), ``labels`` [K] and ``scores`` [K] (e.g. ``Clusters``)."""
        ids = _np(clusters.instance_ids, "instance_ids", np.int64).reshape(-1)
        k = int(_np(clusters.labels, "labels", np.int64).size)
        masks = ids[None, :] == np.arange(1, k + 1)[:, None]
        self.add_scene(gt_semantic, gt_instance, masks, clusters.labels, clusters.scores)

    def _class_ap(self, cls: int, th: float) -> float:
        y_true: list[float] = []
        y_score: list[float] = []
        hard_fn = 0
        has_gt = has_pred = False
        for s in self._scenes:
            g_cls = np.flatnonzero(s.gt_label == cls)
            p_cls = np.flatnonzero(s.pred_label == cls)
            big = s.gt_count[g_cls] >= self.min_region_size
            gts, small = g_cls[big], g_cls[~big]
            has_gt |= gts.size > 0
            has_pred |= p_cls.size > 0
            inter = s.inter[np.ix_(p_cls, g_cls)].astype(np.float64)  # [Pc, Gc]
            union = s.pred_count[p_cls, None] + s.gt_count[None, g_cls] - inter
            iou = np.where(inter > 0, inter / np.maximum(union, 1), 0.0)
            col = {int(g): j for j, g in enumerate(g_cls)}
            visited = np.zeros(p_cls.size, dtype=bool)
            for g in gts:
                j = col[int(g)]
                matched, score = False, -np.inf
                for i in np.flatnonzero(inter[:, j] > 0):  # decreasing confidence
                    if visited[i] or not iou[i, j] > th:
                        continue
                    conf = float(s.pred_score[p_cls[i]])
                    if matched:  # duplicate: the lower score is a false positive
                        y_true.append(0.0)
                        y_score.append(min(score, conf))
                        score = max(score, conf)
                    else:
                        matched, score = True, conf
                        visited[i] = True
                if matched:
                    y_true.append(1.0)
                    y_score.append(score)
                else:
                    hard_fn += 1
            # unmatched predictions: false positives unless mostly on void / small ground truth
            found_gt = (iou > th).any(1) if g_cls.size else np.zeros(p_cls.size, bool)
            small_cols = [col[int(g)] for g in small]
            ignored = s.pred_void[p_cls] + inter[:, small_cols].sum(1)
            is_fp = ~found_gt & (ignored / s.pred_count[p_cls] <= th)
            y_true.extend([0.0] * int(is_fp.sum()))
            y_score.extend(s.pred_score[p_cls][is_fp].tolist())
        if has_gt and has_pred:
            return average_precision(np.asarray(y_true), np.asarray(y_score), hard_fn)
        return 0.0 if has_gt else float("nan")

    def compute(self) -> dict[str, Any]:
        """Returns a dict:

        ``ap``, ``ap50``, ``ap25`` (floats, NaN when undefined); ``per_class``: {class id:
        {"name", "ap", "ap50", "ap25"}}; ``table``: float [K, O] AP per class and overlap;
        ``overlaps``: the O thresholds; ``classes``: the K class ids.
        """
        ov = np.asarray(self.overlaps)
        table = np.array([[self._class_ap(c, t) for t in ov] for c in self.thing_classes]).reshape(
            len(self.thing_classes), len(ov)
        )
        i25 = np.isclose(ov, 0.25)
        i50 = np.isclose(ov, 0.5)
        main = ~i25

        def nanmean(a: np.ndarray) -> float:
            a = a[~np.isnan(a)]
            return float(a.mean()) if a.size else float("nan")

        per_class = {}
        for k, c in enumerate(self.thing_classes):
            per_class[c] = {
                "name": self.class_names[c] if self.class_names else str(c),
                "ap": nanmean(table[k, main]),
                "ap50": nanmean(table[k, i50]),
                "ap25": nanmean(table[k, i25]),
            }
        return {
            "ap": nanmean(table[:, main]),
            "ap50": nanmean(table[:, i50]),
            "ap25": nanmean(table[:, i25]),
            "per_class": per_class,
            "table": table,
            "overlaps": [float(o) for o in ov],
            "classes": list(self.thing_classes),
        }


def predictions_from_ids(
    pred_instance: Any, pred_semantic: Any, confidence: Any | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted instances from per-point ids (e.g. clustering output).

    Args:
        pred_instance: int [N] (0 / negative = no instance); pred_semantic: int [N];
        confidence: optional float [N] per-point confidence (instance score = its mean), else 1.
    Returns: masks bool [P, N], labels int64 [P] (majority label), scores float64 [P].
    """
    ids = _np(pred_instance, "pred_instance", np.int64).reshape(-1)
    sem = _np(pred_semantic, "pred_semantic", np.int64).reshape(-1)
    if sem.shape != ids.shape:
        raise ValueError(f"pred_semantic: expected {ids.shape[0]} entries, got {sem.shape[0]}")
    uniq = np.unique(ids[ids > 0])
    masks = ids[None, :] == uniq[:, None]
    labels = np.zeros(uniq.size, np.int64)
    scores = np.ones(uniq.size, np.float64)
    conf = None if confidence is None else _np(confidence, "confidence", np.float64).reshape(-1)
    if conf is not None and conf.shape != ids.shape:
        raise ValueError(f"confidence: expected {ids.shape[0]} entries, got {conf.shape[0]}")
    for k in range(uniq.size):
        vals, cnt = np.unique(sem[masks[k]], return_counts=True)
        labels[k] = vals[np.argmax(cnt)]
        if conf is not None:
            scores[k] = conf[masks[k]].mean()
    return masks, labels, scores


def instance_ap(scenes: Sequence[tuple], **kwargs: Any) -> dict[str, Any]:
    """AP of a list of scenes ``(gt_semantic, gt_instance, pred_masks, pred_labels,
    pred_scores)``; keyword arguments go to :class:`InstanceAPEvaluator`."""
    ev = InstanceAPEvaluator(**kwargs)
    for scene in scenes:
        ev.add_scene(*scene)
    return ev.compute()
