import math

import pytest
import torch

from insconv.metrics import ApproxErrorTracker, approx_error, feature_error, semantic_error


def test_identical_is_zero():
    x = torch.randn(10, 4)
    e = approx_error(x, x.clone(), x, x.clone())
    assert all(v == 0.0 for v in e.values())


def test_feature_error_hand_values():
    full = torch.tensor([[1.0, 2.0], [0.0, -4.0]])
    inc = torch.tensor([[1.0, 2.5], [0.3, -4.0]])
    e = feature_error(inc, full)
    assert e["max_abs"] == pytest.approx(0.5)
    assert e["max_rel"] == pytest.approx(0.5 / 4.0)
    assert e["max_row_rel"] == pytest.approx(0.5 / math.sqrt(5.0))
    assert e["mean_abs"] == pytest.approx(0.8 / 4)
    assert e["mse"] == pytest.approx((0.25 + 0.09) / 4)


def test_semantic_error_hand_values():
    full = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    inc = torch.tensor([[0.0, math.log(3.0)], [2.0, 0.0]])
    e = semantic_error(inc, full)
    # row 0: KL((1/2, 1/2) || (1/4, 3/4)) ; row 1: 0 ; argmax changes on row 0 (tie -> 0 vs 1)
    kl0 = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    assert e["kl"] == pytest.approx(kl0 / 2)
    assert e["changed_argmax"] == pytest.approx(0.5)


def test_tracker_means_and_max():
    t = ApproxErrorTracker()
    full = torch.zeros(2, 1)
    t.update(torch.tensor([[1.0], [0.0]]), full)
    t.update(torch.tensor([[3.0], [3.0]]), full, torch.zeros(2, 2), torch.zeros(2, 2))
    r = t.compute()
    assert r["frames"] == 2
    assert r["mse"] == pytest.approx((0.5 + 9.0) / 2)
    assert r["max_mse"] == pytest.approx(9.0)
    assert r["kl"] == 0.0  # averaged over the one frame that had logits


def test_empty_and_bad_shapes():
    assert feature_error(torch.zeros(0, 3), torch.zeros(0, 3))["mse"] == 0.0
    with pytest.raises(ValueError, match="features"):
        feature_error(torch.zeros(3, 2), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="logits"):
        approx_error(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3, 4), None)
