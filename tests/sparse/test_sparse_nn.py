"""Sparse modules: weights only, maps from the tensor cache, results equal to dense layers."""

import pytest
import torch
from sparse.sparsekit import DEVICES, dense_down, dense_subm, dense_up, random_coords

from insconv.sparse import (
    SparseBatchNorm,
    SparseDownConv3d,
    SparseLeakyReLU,
    SparseLinear,
    SparseReLU,
    SparseTensor,
    SparseUpConv3d,
    SubMConv3d,
    add,
    cat,
    same_sites,
)

TOL = {"atol": 1e-10, "rtol": 1e-10}


def _tensor(device, c=3):
    raw = random_coords(160, 7, batch=2, low=-3)
    g = torch.Generator().manual_seed(1)
    return SparseTensor(raw.to(device), torch.randn(raw.shape[0], c, dtype=torch.float64, generator=g).to(device))


@pytest.mark.parametrize("device", DEVICES)
def test_unet_step_matches_dense_layers(device):
    x = _tensor(device)
    subm = SubMConv3d(3, 4, bias=True).double().to(device)
    down = SparseDownConv3d(4, 5).double().to(device)
    up = SparseUpConv3d(5, 4).double().to(device)
    with torch.no_grad():
        subm.bias.normal_()
    h = subm(x)
    torch.testing.assert_close(h.feats, dense_subm(x.coords, x.feats, subm.weight) + subm.bias, **TOL)
    c = down(h)
    assert c.stride == 2 and c.cache is x.cache
    torch.testing.assert_close(c.feats, dense_down(h.coords, h.feats, down.weight), **TOL)
    u = up(c, h)
    assert same_sites(u, h)
    torch.testing.assert_close(u.feats, dense_up(c.coords, c.feats, up.weight, h.coords), **TOL)
    # maps are built once per stride and shared by every layer
    n_cached = len(x.cache)
    SubMConv3d(4, 4).double().to(device)(h)
    down(h)
    assert len(x.cache) == n_cached
    assert h.submanifold_map(3) is x.submanifold_map(3)
    # gradients reach every weight
    u.feats.sum().backward()
    for m in (subm, down, up):
        assert m.weight.grad is not None and torch.isfinite(m.weight.grad).all()


@pytest.mark.parametrize("device", DEVICES)
def test_pointwise_layers(device):
    x = _tensor(device, c=4)
    lin = SparseLinear(4, 2).double().to(device)
    assert torch.equal(lin(x).feats, lin.linear(x.feats))
    bn = SparseBatchNorm(4).double().to(device)
    y = bn(x).feats
    torch.testing.assert_close(y.mean(0), torch.zeros(4, dtype=torch.float64, device=device), atol=1e-9, rtol=0)
    assert torch.equal(SparseReLU()(x).feats, x.feats.clamp(min=0))
    assert torch.equal(SparseLeakyReLU(0.1)(x).feats, torch.nn.functional.leaky_relu(x.feats, 0.1))
    assert same_sites(bn(x), x) and bn(x).cache is x.cache


def test_cat_and_add_need_equal_sites():
    x = _tensor("cpu")
    y = x.replace(x.feats * 2)
    assert torch.equal(cat([x, y]).feats, torch.cat([x.feats, y.feats], 1))
    assert torch.equal(add(x, y).feats, x.feats * 3)
    other = SparseTensor(x.coords + torch.tensor([0, 1, 0, 0], dtype=torch.int32), x.feats)
    with pytest.raises(ValueError, match="identical coordinates"):
        cat([x, other])
    with pytest.raises(ValueError, match="identical coordinates"):
        add(x, other)
    with pytest.raises(ValueError, match="replacement feats"):
        x.replace(x.feats[:-1])
