import math

import numpy as np
import pytest
import torch

from insconv.metrics import (
    SCANNET_OVERLAPS,
    InstanceAPEvaluator,
    average_precision,
    instance_ap,
    predictions_from_ids,
)

CHAIR, TABLE = 4, 6
OV = np.asarray(SCANNET_OVERLAPS)


def _mask(n, *ranges):
    m = np.zeros(n, bool)
    for a, b in ranges:
        m[a:b] = True
    return m


def _room(n=400):
    """Chairs A = 0..99 (id 1) and B = 100..199 (id 2), wall 200..299, table C = 300..399 (id 3)."""
    sem = np.zeros(n, np.int64)
    sem[:200] = CHAIR
    sem[300:] = TABLE
    inst = np.zeros(n, np.int64)
    inst[:100], inst[100:200], inst[300:] = 1, 2, 3
    return sem, inst


def test_overlaps_are_the_benchmarks():
    assert len(OV) == 10 and OV[-1] == 0.25
    assert np.allclose(OV[:9], [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9])


def test_two_gt_three_preds_exact_ap():
    sem, inst = _room()
    sem[300:] = 0  # no table here: wall instead (void)
    # P1 (0.9): IoU 1 with A ; P2 (0.8): IoU 0.6 with B ; P3 (0.7): IoU 0.4 with B
    masks = np.stack([_mask(400, (0, 100)), _mask(400, (100, 160)), _mask(400, (160, 200))])
    r = instance_ap([(sem, inst, masks, [CHAIR] * 3, [0.9, 0.8, 0.7])], min_region_size=1)
    row = r["table"][r["classes"].index(CHAIR)]
    # t = 0.5, 0.55: TP 0.9, TP 0.8, FP 0.7 -> AP 1 ; t >= 0.6: TP 0.9, FP 0.8, FP 0.7, 1 miss -> 0.5
    # t = 0.25: P3 (IoU 0.4) duplicates B after P2 -> TP, TP, FP -> 1
    assert row.tolist() == pytest.approx([1.0, 1.0] + [0.5] * 7 + [1.0])
    assert r["ap"] == pytest.approx(5.5 / 9)
    assert r["ap50"] == pytest.approx(1.0) and r["ap25"] == pytest.approx(1.0)
    assert r["per_class"][CHAIR]["name"] == "chair"
    assert r["per_class"][CHAIR]["ap"] == pytest.approx(5.5 / 9)
    assert math.isnan(r["per_class"][TABLE]["ap"])  # no ground truth: NaN, not in the mean


def test_false_positive_between_true_positives():
    sem, inst = _room()
    sem[300:] = 0
    # the middle prediction covers A and B: IoU 0.5 with each, so no match at t >= 0.5
    masks = np.stack([_mask(400, (0, 100)), _mask(400, (0, 200)), _mask(400, (100, 200))])
    r = instance_ap([(sem, inst, masks, [CHAIR] * 3, [0.9, 0.85, 0.8])], min_region_size=1)
    row = r["table"][r["classes"].index(CHAIR)]
    # ascending scores: 0.8 TP, 0.85 FP, 0.9 TP -> precision (2/3, 1/2, 1, 1), recall (1, .5, .5, 0)
    # steps (.25, .25, .25, .25) -> 1/6 + 1/8 + 1/4 + 1/4
    assert row[:9].tolist() == pytest.approx([19 / 24] * 9)


def test_duplicates_are_false_positives_in_confidence_order():
    sem, inst = _room()
    sem[300:] = 0
    p_exact = _mask(400, (0, 100))
    p_part = _mask(400, (0, 78))  # IoU 0.78 with A
    r = instance_ap([(sem, inst, np.stack([p_exact, p_part]), [CHAIR, CHAIR], [0.9, 0.95])],
                    min_region_size=1)
    row = r["table"][r["classes"].index(CHAIR)]
    # t <= 0.75: the more confident partial mask takes A, the exact one is a duplicate FP, B missed
    #   -> 0.5 ; t >= 0.8: exact TP at 0.9, partial FP at 0.95 -> precision .5 at recall .5 -> 0.125
    assert row.tolist() == pytest.approx([0.5] * 6 + [0.125] * 3 + [0.5])


def test_void_and_other_class_overlap():
    sem, inst = _room()
    on_wall = _mask(400, (200, 300))
    on_table = _mask(400, (300, 400))
    tp_a = _mask(400, (0, 100))
    tp_b = _mask(400, (100, 200))
    r = instance_ap([(sem, inst, np.stack([tp_a, tp_b, on_wall]), [CHAIR] * 3, [0.5, 0.4, 0.99])],
                    min_region_size=1)
    assert r["per_class"][CHAIR]["ap"] == pytest.approx(1.0)  # the wall prediction is ignored
    r = instance_ap([(sem, inst, np.stack([tp_a, tp_b, on_table]), [CHAIR] * 3, [0.5, 0.4, 0.99])],
                    min_region_size=1)
    # the chair prediction on the table is a false positive with the highest score
    # ascending: .4 TP, .5 TP, .99 FP -> P (2/3, 1/2, 0, 1), R (1, 1/2, 0, 0),
    # steps (.25, .5, .25, 0) -> 1/6 + 1/4
    assert r["per_class"][CHAIR]["ap"] == pytest.approx(5 / 12)
    # TABLE has ground truth but no prediction -> 0, counted in the mean
    assert r["per_class"][TABLE]["ap"] == 0.0
    assert r["ap"] == pytest.approx(5 / 24)


def test_min_region_size_on_ground_truth_and_predictions():
    sem, inst = _room()
    sem[300:] = 0
    inst[195:200] = 9  # a 5-point chair C carved out of B
    tp_a = _mask(400, (0, 100))
    tp_b = _mask(400, (100, 195))
    tiny = _mask(400, (195, 200))  # 5 points: dropped
    around_c = _mask(400, (195, 200), (200, 215))  # C (small) + wall: ignored, not FP
    ev = InstanceAPEvaluator(min_region_size=10)
    ev.add_scene(sem, inst, np.stack([tp_a, tp_b, tiny, around_c]), [CHAIR] * 4, [0.5, 0.4, 0.99, 0.98])
    r = ev.compute()
    assert r["per_class"][CHAIR]["ap"] == pytest.approx(1.0)  # C not evaluated, no miss
    ev = InstanceAPEvaluator(min_region_size=1)
    ev.add_scene(sem, inst, np.stack([tp_a, tp_b, tiny, around_c]), [CHAIR] * 4, [0.5, 0.4, 0.99, 0.98])
    # now C is evaluated and 'tiny' matches it (IoU 1); 'around_c' (IoU 5/20 with C, 15 of its
    # 20 points on the wall) is ignored while t < 0.75 and a false positive (0.98) from t = 0.75:
    # ascending .4 TP, .5 TP, .98 FP, .99 TP -> P (3/4, 2/3, 1/2, 1, 1), R (1, 2/3, 1/3, 1/3, 0)
    r = ev.compute()
    row = r["table"][r["classes"].index(CHAIR)]
    assert row.tolist() == pytest.approx([1.0] * 5 + [55 / 72] * 4 + [1.0])


def test_scenes_do_not_share_instance_ids():
    sem = np.full(200, CHAIR)
    inst = np.zeros(200, np.int64)
    inst[:100] = 1
    inst[100:] = 2
    hit = _mask(200, (0, 100))
    miss = _mask(200, (100, 200))  # on instance 2, but ground truth id 1 is what scene 2 asks for
    ev = InstanceAPEvaluator(min_region_size=1)
    ev.add_scene(sem, inst, hit[None], [CHAIR], [0.9])
    inst2 = np.where(inst == 1, 1, 0)
    sem2 = np.where(inst2 == 1, CHAIR, 0)
    ev.add_scene(sem2, inst2, miss[None], [CHAIR], [0.8])
    r = ev.compute()
    # scene 1: instance 2 missed ; scene 2: FP 0.8, instance 1 missed
    # ascending: .8 FP, .9 TP ; 2 misses -> P (1/2, 1, 1), R (1/3, 1/3, 0), steps (0, 1/6, 1/6)
    assert r["per_class"][CHAIR]["ap50"] == pytest.approx(1 / 3)
    assert len(ev) == 2


def test_prediction_order_and_input_types_do_not_matter():
    rng = np.random.default_rng(0)
    sem, inst = _room()
    masks = rng.random((8, 400)) < 0.3
    masks[:2] = [_mask(400, (0, 90)), _mask(400, (100, 210))]
    labels = rng.choice([CHAIR, TABLE, 0], 8)
    scores = rng.random(8)
    a = instance_ap([(sem, inst, masks, labels, scores)], min_region_size=5)["table"]
    perm = rng.permutation(8)
    b = instance_ap([(torch.as_tensor(sem), torch.as_tensor(inst), list(torch.as_tensor(masks[perm])),
                      torch.as_tensor(labels[perm]), torch.as_tensor(scores[perm]))], min_region_size=5)["table"]
    assert np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(a[~np.isnan(a)], b[~np.isnan(b)])


def test_instance_with_two_labels_is_two_ground_truths():
    sem = np.full(200, CHAIR)
    sem[100:] = TABLE
    inst = np.ones(200, np.int64)  # one id, two labels -> (chair, 1) and (table, 1)
    r = instance_ap([(sem, inst, _mask(200, (0, 100))[None], [CHAIR], [1.0])], min_region_size=1)
    assert r["per_class"][CHAIR]["ap"] == pytest.approx(1.0)
    assert r["per_class"][TABLE]["ap"] == 0.0


def test_no_predictions_and_empty_evaluator():
    sem, inst = _room()
    r = instance_ap([(sem, inst, np.zeros((0, 400), bool), [], [])], min_region_size=1)
    assert r["ap"] == 0.0 and r["ap50"] == 0.0
    r = InstanceAPEvaluator().compute()
    assert math.isnan(r["ap"])


def test_average_precision_direct():
    assert average_precision(np.array([1.0, 1.0]), np.array([0.9, 0.8]), 0) == pytest.approx(1.0)
    assert average_precision(np.array([1.0]), np.array([0.9]), 1) == pytest.approx(0.5)
    assert average_precision(np.array([0.0]), np.array([0.9]), 1) == 0.0
    assert average_precision(np.zeros(0), np.zeros(0), 3) == 0.0


def test_predictions_from_ids():
    ids = np.array([0, 3, 3, 3, 7, 7, -1])
    sem = np.array([0, 4, 4, 6, 6, 6, 4])
    conf = np.array([0.0, 0.2, 0.4, 0.6, 1.0, 0.5, 0.3])
    masks, labels, scores = predictions_from_ids(ids, sem, conf)
    assert masks.tolist() == [[False, True, True, True, False, False, False],
                              [False, False, False, False, True, True, False]]
    assert labels.tolist() == [4, 6]
    assert scores.tolist() == pytest.approx([0.4, 0.75])


def test_bad_inputs_raise():
    sem, inst = _room()
    ev = InstanceAPEvaluator()
    with pytest.raises(ValueError, match="pred_masks"):
        ev.add_scene(sem, inst, np.zeros((1, 399), bool), [CHAIR], [1.0])
    with pytest.raises(ValueError, match="pred_scores"):
        ev.add_scene(sem, inst, np.zeros((1, 400), bool), [CHAIR], [1.0, 2.0])
    with pytest.raises(ValueError, match="gt_instance"):
        ev.add_scene(sem, inst[:10], np.zeros((0, 400), bool), [], [])
    with pytest.raises(ValueError, match="min_region_size"):
        InstanceAPEvaluator(min_region_size=0)
