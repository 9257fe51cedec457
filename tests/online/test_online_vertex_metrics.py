"""Metrics on the scan mesh's vertices (the ScanNet benchmark protocol) against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from insconv.online.evaluation import SceneEvaluator, prediction_on_vertices
from insconv.online.pipeline import ScenePrediction

FLOOR, CABINET = 1, 2


def _line_prediction() -> ScenePrediction:
    """Four 1 m voxels on the x axis: floor, floor, cabinet, cabinet (one cabinet instance)."""
    return ScenePrediction(
        grid=np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], np.int32),
        semantic=np.array([FLOOR, FLOOR, CABINET, CABINET]), instance=np.array([0, 0, 7, 7]),
        instance_ids=np.array([7]), instance_labels=np.array([CABINET]), instance_scores=np.array([0.9]),
        gt_semantic=np.array([FLOOR, FLOOR, CABINET, CABINET]), gt_instance=np.array([0, 0, 1, 1]),
    )  # fmt: skip


# vertex x: 0.1 and 0.9 and 1.2 -> floor voxels; 2.1, 2.9, 3.1 -> cabinet; 5.0 is far from every
# voxel (never observed) and still takes its nearest voxel's label, as the submission files do
VERTICES = np.array([[x, 0.0, 0.0] for x in (0.1, 0.9, 1.2, 2.1, 2.9, 3.1, 5.0)], np.float32)
GT_SEMANTIC = np.array([FLOOR, FLOOR, FLOOR, CABINET, CABINET, CABINET, FLOOR])
GT_INSTANCE = np.array([0, 0, 0, 1, 1, 1, 0])


def test_vertex_transfer_is_the_nearest_voxel():
    sem, masks, labels, scores = prediction_on_vertices(_line_prediction(), VERTICES, 1.0)
    np.testing.assert_array_equal(sem, [FLOOR, FLOOR, FLOOR, CABINET, CABINET, CABINET, CABINET])
    np.testing.assert_array_equal(masks, [[0, 0, 0, 1, 1, 1, 1]])
    assert labels.tolist() == [CABINET] and scores.tolist() == [0.9]


def test_vertex_metrics_equal_the_hand_computation():
    ev = SceneEvaluator(min_region_size=3)
    ev.add_on_vertices(_line_prediction(), VERTICES, GT_SEMANTIC, GT_INSTANCE, 1.0)
    m = ev.compute()
    # floor: predicted {0,1,2}, true {0,1,2,6} -> IoU 3/4; cabinet: predicted {3,4,5,6}, true {3,4,5} -> 3/4
    assert m["iou"]["floor"] == pytest.approx(75.0) and m["iou"]["cabinet"] == pytest.approx(75.0)
    assert m["miou"] == pytest.approx(75.0)  # classes absent from both sides are not averaged
    assert m["oacc"] == pytest.approx(100 * 6 / 7)
    assert m["acc"]["floor"] == pytest.approx(75.0) and m["acc"]["cabinet"] == pytest.approx(100.0)
    # the one cabinet instance: mask {3,4,5,6} against {3,4,5}, IoU 3/4 -> matched at 0.25 and 0.5
    # .. 0.7, not at 0.75 .. 0.9 (strictly greater IoU needed): AP = 5 of the 9 thresholds 0.5:0.9
    assert m["ap50"] == pytest.approx(100.0) and m["ap25"] == pytest.approx(100.0)
    assert m["ap"] == pytest.approx(100 * 5 / 9)
    # the benchmark's 100-vertex minimum drops this 3-vertex instance from evaluation
    big = SceneEvaluator(min_region_size=100)
    big.add_on_vertices(_line_prediction(), VERTICES, GT_SEMANTIC, GT_INSTANCE, 1.0)
    assert big.compute()["ap50"] is None and big.compute()["miou"] == pytest.approx(75.0)


def test_voxel_and_vertex_figures_differ_where_the_protocols_do():
    """A perfect voxel prediction is perfect on voxels, not on the vertices it never observed."""
    ev_vox, ev_vtx = SceneEvaluator(min_region_size=2), SceneEvaluator(min_region_size=2)
    pred = _line_prediction()
    ev_vox.add(pred)
    ev_vtx.add_on_vertices(pred, VERTICES, GT_SEMANTIC, GT_INSTANCE, 1.0)
    assert ev_vox.compute()["miou"] == pytest.approx(100.0)
    assert ev_vtx.compute()["miou"] == pytest.approx(75.0)
