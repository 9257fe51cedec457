import pytest
import torch

from insconv.losses import DiscriminativeLoss, discriminative_loss


def _hand_case():
    # scene 0: instance 1 at x = 0, 1 (mean 0.5), instance 2 at x = 3, 3 (mean 3);
    # a stuff voxel (wall with an object id), an instance-0 voxel and an ignored voxel far away.
    # scene 1: instance 1 again (a different instance) at x = 10, 10.
    x = torch.tensor([0.0, 1.0, 3.0, 3.0, 50.0, -50.0, 70.0, 10.0, 10.0])
    emb = torch.stack([x, torch.zeros_like(x)], 1)
    instance = torch.tensor([1, 1, 2, 2, 7, 0, 3, 1, 1])
    semantic = torch.tensor([4, 4, 5, 5, 0, 6, -100, 4, 4])
    batch = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1, 1])
    return emb, instance, batch, semantic


def test_hand_computed_terms():
    emb, instance, batch, semantic = _hand_case()
    t = discriminative_loss(emb, instance, batch, semantic, delta_v=0.1, delta_d=1.5)
    # scene 0 pull: instance 1 -> (0.5 - 0.1)^2 = 0.16, instance 2 -> 0 => 0.08 ; scene 1: 0
    assert t.pull.item() == pytest.approx(0.04)
    # push only in scene 0: means 0.5 and 3 -> [3 - 2.5]^2 = 0.25
    assert t.push.item() == pytest.approx(0.25)
    # reg: scene 0 (0.5 + 3) / 2 = 1.75, scene 1: 10 -> 5.875
    assert t.reg.item() == pytest.approx(5.875)
    assert t.total.item() == pytest.approx(0.04 + 0.25 + 0.001 * 5.875)


def test_module_weights_and_margins():
    emb, instance, batch, semantic = _hand_case()
    t = DiscriminativeLoss(delta_v=0.0, delta_d=1.0, pull_weight=2.0, push_weight=3.0, reg_weight=0.5)(
        emb, instance, batch, semantic
    )
    assert t.pull.item() == pytest.approx(0.0625)  # scene 0: (0.25 + 0) / 2, scene 1: 0
    assert t.push.item() == pytest.approx(0.0)  # 2.5 >= 2 * 1.0
    assert t.total.item() == pytest.approx(2 * 0.0625 + 0.5 * 5.875)


def test_without_semantic_only_instance_zero_is_excluded():
    emb, instance, batch, _ = _hand_case()
    t = discriminative_loss(emb, instance, batch)
    # scene 0 now has the wall (x=50) and the ignored voxel (x=70) as instances too
    assert t.reg.item() == pytest.approx(((0.5 + 3 + 50 + 70) / 4 + 10) / 2)


def test_no_instance_zero_and_zero_grad():
    emb = torch.randn(6, 3, requires_grad=True)
    t = discriminative_loss(emb, torch.zeros(6, dtype=torch.long), torch.tensor([0, 0, 0, 1, 1, 1]))
    t.total.backward()
    assert t.total.item() == 0.0 and t.pull.item() == 0.0 and t.push.item() == 0.0
    assert torch.equal(emb.grad, torch.zeros_like(emb))


def test_one_instance_identical_embeddings_finite_grad():
    # zero distances everywhere (norm at 0) and no pair for the push term
    emb = torch.zeros(4, 3, requires_grad=True)
    t = discriminative_loss(emb, torch.ones(4, dtype=torch.long), torch.zeros(4, dtype=torch.long))
    t.total.backward()
    assert t.total.item() == 0.0
    assert torch.isfinite(emb.grad).all() and torch.equal(emb.grad, torch.zeros_like(emb))


def test_empty_batch():
    emb = torch.zeros(0, 3, requires_grad=True)
    e = torch.zeros(0, dtype=torch.long)
    t = discriminative_loss(emb, e, e)
    t.total.backward()
    assert t.total.item() == 0.0


def _reference(emb, instance, batch, delta_v, delta_d, reg_weight):
    """Direct loop implementation of the same definition (for randomised comparison)."""
    pulls, pushes, regs = [], [], []
    for s in batch.unique():
        ids = [i for i in instance[batch == s].unique().tolist() if i > 0]
        if not ids:
            continue
        means, pull = [], 0.0
        for i in ids:
            e = emb[(batch == s) & (instance == i)]
            mu = e.mean(0)
            means.append(mu)
            pull = pull + ((e - mu).norm(dim=1) - delta_v).clamp_min(0).pow(2).mean()
        pulls.append(pull / len(ids))
        regs.append(sum(m.norm() for m in means) / len(ids))
        if len(ids) > 1:
            push, n = 0.0, 0
            for a in range(len(ids)):
                for b in range(len(ids)):
                    if a != b:
                        push = push + (2 * delta_d - (means[a] - means[b]).norm()).clamp_min(0).pow(2)
                        n += 1
            pushes.append(push / n)
    pull = torch.stack(pulls).mean()
    push = torch.stack(pushes).mean() if pushes else torch.zeros(())
    reg = torch.stack(regs).mean()
    return pull + push + reg_weight * reg, pull, push, reg


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_loop_reference(seed):
    g = torch.Generator().manual_seed(seed)
    n = 200
    batch = torch.randint(0, 4, (n,), generator=g).sort().values
    instance = torch.randint(0, 6, (n,), generator=g)
    emb = torch.randn(n, 5, generator=g, dtype=torch.float64)
    got = discriminative_loss(emb, instance, batch, delta_v=0.3, delta_d=1.0, reg_weight=0.01)
    ref = _reference(emb, instance, batch, 0.3, 1.0, 0.01)
    for a, b in zip(got, ref):
        assert a.item() == pytest.approx(b.item(), rel=1e-10, abs=1e-12)


def test_gradcheck():
    g = torch.Generator().manual_seed(3)
    n = 30
    batch = torch.tensor([0] * 18 + [1] * 12)
    instance = torch.randint(0, 4, (n,), generator=g)
    semantic = torch.randint(0, 20, (n,), generator=g)
    centres = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, -1.0], [0.5, 2.0]], dtype=torch.float64)
    emb = (centres[instance] + 0.4 * torch.randn(n, 2, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda e: discriminative_loss(e, instance, batch, semantic, delta_v=0.1, delta_d=1.5).total, (emb,)
    )


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="instance"):
        discriminative_loss(torch.randn(4, 2), torch.zeros(3, dtype=torch.long), torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="batch"):
        discriminative_loss(torch.randn(4, 2), torch.zeros(4, dtype=torch.long), torch.zeros(4))
