import math

import pytest
import torch

from insconv.losses import UncertaintyLoss, uncertainty_loss, uncertainty_targets


def _pair():
    """Complete scene (4 voxels) and a partial scene (5 voxels, the last one unmatched)."""
    complete_logits = torch.tensor([[3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 3.0], [3.0, 0.0, 0.0]])
    complete_emb = torch.zeros(4, 2)
    partial_logits = torch.tensor([
        [2.0, 1.0, 0.0],   # same argmax (0), emb dist 0.1 -> certain
        [2.0, 1.0, 0.0],   # argmax 0 vs complete 1 -> uncertain
        [0.0, 1.0, 5.0],   # same argmax (2), emb dist 0.9 -> uncertain
        [1.0, 0.0, 0.0],   # same argmax (0), emb dist 0.7 -> certain
        [0.0, 9.0, 0.0],   # no complete counterpart -> excluded
    ])
    partial_emb = torch.tensor([[0.1, 0.0], [0.0, 0.0], [0.0, 0.9], [0.7, 0.0], [5.0, 5.0]])
    corr = torch.tensor([0, 1, 2, 3, -1])
    return partial_logits, partial_emb, complete_logits, complete_emb, corr


def test_labels_on_constructed_pair():
    t = uncertainty_targets(*_pair())
    assert t.target.tolist() == [0.0, 1.0, 1.0, 0.0, 0.0]
    assert t.valid.tolist() == [True, True, True, True, False]


def test_threshold_is_configurable():
    t = uncertainty_targets(*_pair(), embedding_threshold=0.95)
    assert t.target.tolist() == [0.0, 1.0, 0.0, 0.0, 0.0]
    t = uncertainty_targets(*_pair(), embedding_threshold=0.5)
    assert t.target.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0]


def test_bce_value_and_only_uncertainty_gets_gradient():
    pl, pe, cl, ce, corr = _pair()
    pl, pe, cl, ce = (x.clone().requires_grad_() for x in (pl, pe, cl, ce))
    unc = torch.tensor([0.0, 0.0, math.log(3.0), 0.0, 7.0], requires_grad=True)
    loss, t = uncertainty_loss(unc, pl, pe, cl, ce, corr)
    # valid: rows 0..3 ; BCE(0, y) = log 2 ; row 2 positive with p = 3/4 -> -log(3/4)
    expected = (3 * math.log(2.0) - math.log(0.75)) / 4
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert unc.grad[4].item() == 0.0 and unc.grad[:4].abs().sum() > 0
    for x in (pl, pe, cl, ce):
        assert x.grad is None


def test_pos_weight():
    unc = torch.zeros(5)
    loss, _ = UncertaintyLoss(pos_weight=3.0)(unc, *_pair())
    # two positives weighted 3, two negatives weight 1, all log 2, mean over 4
    assert loss.item() == pytest.approx((3 * 2 + 2) * math.log(2.0) / 4, rel=1e-6)


def test_empty_partial_scene():
    unc = torch.zeros(0, requires_grad=True)
    loss, t = uncertainty_loss(
        unc, torch.zeros(0, 3), torch.zeros(0, 2), torch.randn(4, 3), torch.randn(4, 2),
        torch.zeros(0, dtype=torch.long),
    )
    loss.backward()
    assert loss.item() == 0.0 and t.target.numel() == 0


def test_no_match_is_zero_with_zero_grad():
    pl, pe, cl, ce, _ = _pair()
    unc = torch.randn(5, requires_grad=True)
    loss, _ = uncertainty_loss(unc, pl, pe, cl, ce, torch.full((5,), -1))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(unc.grad, torch.zeros(5))


def test_bad_corr_raises():
    pl, pe, cl, ce, _ = _pair()
    with pytest.raises(ValueError, match="corr"):
        uncertainty_targets(pl, pe, cl, ce, torch.tensor([0, 1, 2, 4, -1]))
    with pytest.raises(ValueError, match="corr"):
        uncertainty_targets(pl, pe, cl, ce, torch.tensor([0, 1, 2]))


def test_gradcheck():
    pl, pe, cl, ce, corr = _pair()
    unc = torch.randn(5, dtype=torch.float64, requires_grad=True)
    args = [x.double() for x in (pl, pe, cl, ce)]
    assert torch.autograd.gradcheck(lambda u: uncertainty_loss(u, *args, corr, pos_weight=2.0)[0], (unc,))
