from types import SimpleNamespace

import pytest
import torch

from insconv.losses import (
    InsConvLoss,
    LossTargets,
    consistency_loss,
    discriminative_loss,
    semantic_loss,
    uncertainty_loss,
)


def _batch(dtype=torch.float32, seed=0, sizes=(40, 25, 15), classes=20):
    """One group: complete scene 0, partial scenes 1 and 2 (``sizes`` voxels each)."""
    g = torch.Generator().manual_seed(seed)
    nc, n1, n2 = sizes
    n = nc + n1 + n2
    batch = torch.tensor([0] * nc + [1] * n1 + [2] * n2)
    inst_c = torch.randint(0, 4, (nc,), generator=g)
    sem_c = torch.randint(0, classes, (nc,), generator=g)
    rows1 = torch.randperm(nc, generator=g)[:n1]
    rows2 = torch.randperm(nc, generator=g)[:n2]
    instance = torch.cat([inst_c, inst_c[rows1], inst_c[rows2]])
    semantic = torch.cat([sem_c, sem_c[rows1], sem_c[rows2]])
    semantic[3] = -100
    corr = torch.cat([torch.full((nc,), -1), rows1, rows2])
    corr[nc + 2] = -1  # an unmatched partial voxel
    out = SimpleNamespace(
        logits=torch.randn(n, classes, generator=g, dtype=dtype),
        embedding=torch.randn(n, 3, generator=g, dtype=dtype),
        uncertainty=torch.randn(n, generator=g, dtype=dtype),
    )
    return out, LossTargets(batch=batch, semantic=semantic, instance=instance, corr=corr)


def test_total_is_weighted_sum_of_functional_terms():
    out, tg = _batch()
    for x in (out.logits, out.embedding, out.uncertainty):
        x.requires_grad_()
    crit = InsConvLoss(semantic_weight=1.0, discriminative_weight=0.5, uncertainty_weight=2.0,
                       consistency_weight=3.0, delta_v=0.2, delta_d=1.0)
    total, terms = crit(out, tg)
    sem = semantic_loss(out.logits, tg.semantic)
    disc = discriminative_loss(out.embedding, tg.instance, tg.batch, tg.semantic, 0.2, 1.0)
    rows = torch.nonzero(tg.corr >= 0).squeeze(1)
    unc, _ = uncertainty_loss(out.uncertainty[rows], out.logits[rows], out.embedding[rows],
                              out.logits, out.embedding, tg.corr[rows])
    con = consistency_loss(out.embedding, tg.instance, tg.batch, tg.corr, tg.semantic, 0.1)
    assert terms["semantic"].item() == pytest.approx(sem.item())
    assert terms["discriminative"].item() == pytest.approx(disc.total.item())
    assert terms["disc_push"].item() == pytest.approx(disc.push.item())
    assert terms["uncertainty"].item() == pytest.approx(unc.item())
    assert terms["consistency"].item() == pytest.approx(con.item())
    expected = sem + 0.5 * disc.total + 2.0 * unc + 3.0 * con
    assert total.item() == pytest.approx(expected.item())
    assert terms["total"].item() == pytest.approx(total.item())
    assert terms["uncertainty_voxels"].item() == len(rows)
    assert 0.0 <= terms["uncertainty_pos_rate"].item() <= 1.0
    assert all(not v.requires_grad for v in terms.values())
    assert total.requires_grad


def test_zero_weight_term_is_logged_but_has_no_gradient():
    out, tg = _batch()
    emb = out.embedding.clone().requires_grad_()
    out.embedding = emb
    total, terms = InsConvLoss(semantic_weight=0.0, discriminative_weight=0.0, uncertainty_weight=0.0,
                               consistency_weight=1.0)(out, tg)
    total.backward()
    g_con = emb.grad.clone()
    assert terms["discriminative"].item() > 0
    emb.grad = None
    consistency_loss(emb, tg.instance, tg.batch, tg.corr, tg.semantic).backward()
    assert torch.allclose(g_con, emb.grad)


def test_mapping_inputs_and_complete_only_batch():
    out, tg = _batch()
    crit = InsConvLoss()
    t1, _ = crit(vars(out), {"batch": tg.batch, "semantic": tg.semantic, "instance": tg.instance,
                             "corr": tg.corr})
    t2, _ = crit(out, tg)
    assert t1.item() == pytest.approx(t2.item())
    total, terms = crit(out, LossTargets(tg.batch, tg.semantic, tg.instance, corr=None))
    assert terms["uncertainty"].item() == 0.0 and terms["consistency"].item() == 0.0
    assert total.item() == pytest.approx((terms["semantic"] + terms["discriminative"]).item())


def test_missing_uncertainty_and_bad_weights_raise():
    out, tg = _batch()
    out.uncertainty = None
    with pytest.raises(ValueError, match="uncertainty"):
        InsConvLoss()(out, tg)
    _, terms = InsConvLoss(uncertainty_weight=0.0)(out, tg)
    assert terms["uncertainty"].item() == 0.0
    with pytest.raises(ValueError, match="consistency_weight"):
        InsConvLoss(consistency_weight=-1.0)


def test_gradcheck_total():
    out, tg = _batch(dtype=torch.float64, seed=1, sizes=(12, 8, 6), classes=4)
    crit = InsConvLoss(detach_complete=False, class_weights=[1.0, 1.5, 0.5, 2.0])
    tensors = (out.logits.requires_grad_(), out.embedding.requires_grad_(), out.uncertainty.requires_grad_())

    def f(logits, emb, unc):
        return crit(SimpleNamespace(logits=logits, embedding=emb, uncertainty=unc), tg)[0]

    assert torch.autograd.gradcheck(f, tensors)
