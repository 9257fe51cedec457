import pytest
import torch

from insconv.losses import ConsistencyLoss, consistency_loss


def _group():
    """Scene 0 complete, scenes 1 and 2 partial (rows concatenated)."""
    emb = torch.tensor([
        # scene 0 (complete): instance 1 at (0,0), (2,0) -> u = (1,0); instance 2 at (5,5) x2;
        # a wall voxel with an object id; an instance-0 voxel
        [0.0, 0.0], [2.0, 0.0], [5.0, 5.0], [5.0, 5.0], [9.0, 9.0], [-9.0, 3.0],
        # scene 1 (partial): two voxels of instance 1, one of instance 2, one on the wall,
        # one unmatched
        [1.0, 0.0], [1.5, 0.0], [5.0, 6.0], [0.0, 0.0], [7.0, 7.0],
        # scene 2 (partial): one voxel of instance 1
        [1.0, 1.0],
    ])
    batch = torch.tensor([0] * 6 + [1] * 5 + [2])
    instance = torch.tensor([1, 1, 2, 2, 4, 0, 9, 9, 9, 9, 9, 3])  # partial ids are not used
    semantic = torch.tensor([5, 5, 6, 6, 0, 3, 5, 5, 6, 0, 5, 5])
    corr = torch.tensor([-1] * 6 + [0, 1, 2, 4, -1] + [1])
    return emb, instance, batch, corr, semantic


def test_hand_computed_eq9():
    emb, instance, batch, corr, semantic = _group()
    loss = consistency_loss(emb, instance, batch, corr, semantic, delta_v=0.1)
    # scene 1: instance 1 -> (0 + (0.5-0.1)^2) / 2 = 0.08 ; instance 2 -> (1-0.1)^2 = 0.81
    #          -> 0.445 ; scene 2: instance 1 -> (1-0.1)^2 = 0.81 ; group: (0.445+0.81)/2
    assert loss.item() == pytest.approx((0.445 + 0.81) / 2)


def test_groups_are_averaged():
    emb, instance, batch, corr, semantic = _group()
    n = emb.shape[0]
    # second group: complete scene 3 (one instance at (0,0), (0,0)), partial scene 4 at (0,2)
    emb2 = torch.cat([emb, torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0]])])
    instance2 = torch.cat([instance, torch.tensor([1, 1, 1])])
    batch2 = torch.cat([batch, torch.tensor([3, 3, 4])])
    semantic2 = torch.cat([semantic, torch.tensor([8, 8, 8])])
    corr2 = torch.cat([corr, torch.tensor([-1, -1, n])])
    loss = ConsistencyLoss(delta_v=0.1)(emb2, instance2, batch2, corr2, semantic2)
    assert loss.item() == pytest.approx(((0.445 + 0.81) / 2 + 1.9**2) / 2)


def test_detach_complete_mean():
    emb, instance, batch, corr, semantic = _group()
    e = emb.clone().requires_grad_()
    consistency_loss(e, instance, batch, corr, semantic, detach_complete=True).backward()
    assert torch.equal(e.grad[:6], torch.zeros(6, 2))
    assert e.grad[6:].abs().sum() > 0
    e = emb.clone().requires_grad_()
    consistency_loss(e, instance, batch, corr, semantic).backward()  # default: symmetric
    assert e.grad[:4].abs().sum() > 0  # the complete instance voxels move too
    assert torch.equal(e.grad[4:6], torch.zeros(2, 2))  # wall / instance-0 voxels never do


def test_symmetric_loss_does_not_push_a_common_offset():
    # a shift applied to every embedding (e.g. the head's bias) changes no distance: the
    # symmetric loss gives it zero gradient, the detached one keeps pushing it (embedding drift)
    emb, instance, batch, corr, semantic = _group()
    for detach, drifts in ((False, False), (True, True)):
        shift = torch.zeros(1, 2, requires_grad=True)
        consistency_loss(emb + shift, instance, batch, corr, semantic, detach_complete=detach).backward()
        assert (shift.grad.abs().max() > 1e-3) == drifts


def test_no_partial_and_empty_partial():
    emb, instance, batch, _, semantic = _group()
    e = emb.clone().requires_grad_()
    loss = consistency_loss(e, instance, batch, torch.full((emb.shape[0],), -1), semantic)
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(e.grad, torch.zeros_like(e))
    # partial voxels that only map onto stuff
    corr = torch.tensor([-1] * 6 + [4, 4, 4, 4, -1] + [5])
    assert consistency_loss(emb, instance, batch, corr, semantic).item() == 0.0


def test_bad_corr_raises():
    emb, instance, batch, corr, semantic = _group()
    bad = corr.clone()
    bad[6] = 7  # own scene
    with pytest.raises(ValueError, match="corr"):
        consistency_loss(emb, instance, batch, bad, semantic)
    bad = corr.clone()
    bad[11] = 6  # points to a partial voxel
    with pytest.raises(ValueError, match="corr"):
        consistency_loss(emb, instance, batch, bad, semantic)
    bad = corr.clone()
    bad[6] = 11  # scene 1 points into scenes 0 and 2
    with pytest.raises(ValueError, match="corr"):
        consistency_loss(emb, instance, batch, bad, semantic)


def test_gradcheck_symmetric_and_detached():
    emb, instance, batch, corr, semantic = _group()
    g = torch.Generator().manual_seed(0)
    e = (emb.double() + 0.1 * torch.randn(emb.shape, generator=g, dtype=torch.float64))
    full = e.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x: consistency_loss(x, instance, batch, corr, semantic, detach_complete=False), (full,)
    )
    complete_rows = e[:6]
    partial = e[6:].clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p: consistency_loss(torch.cat([complete_rows, p]), instance, batch, corr, semantic),
        (partial,),
    )
