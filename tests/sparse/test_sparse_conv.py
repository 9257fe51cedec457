"""Sparse convolution against dense conv3d / conv_transpose3d (float64, forward and gradients)."""

import pytest
import torch
from sparse.sparsekit import (
    DEVICES,
    dense_down,
    dense_subm,
    dense_up,
    parents_of,
    random_coords,
    surface_coords,
)

import insconv.sparse.conv as conv_module
from insconv.sparse import (
    CoordIndex,
    SparseTensor,
    downsample,
    sparse_conv,
    submanifold_map,
)
from insconv.sparse.conv import conv_plan, gather_gemm_scatter, weight_gradient

TOL = {"atol": 1e-10, "rtol": 1e-10}


def _grads(out, inputs, seed=1):
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return torch.autograd.grad(out, inputs, g.to(out.device))


def _leaf(t):
    return t.detach().clone().requires_grad_(True)


def _case(device, n=160, extent=7, batch=2, low=-3, cin=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    coords = random_coords(n, extent, batch=batch, low=low, generator=g).to(device)
    feats = torch.randn(coords.shape[0], cin, dtype=torch.float64, generator=g).to(device)
    return coords, feats


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel_size,dilation", [(3, 1), (1, 1), (5, 1), (3, 2)])
def test_submanifold_conv_matches_dense(device, kernel_size, dilation, plan_mode):
    coords, feats = _case(device)
    weight = torch.randn(kernel_size**3, 3, 4, dtype=torch.float64, device=device)
    t = SparseTensor(coords, feats)
    kmap = t.submanifold_map(kernel_size, dilation)
    x, w = _leaf(t.feats), _leaf(weight)
    out = sparse_conv(x, w, kmap)
    xr, wr = _leaf(t.feats), _leaf(weight)
    ref = dense_subm(t.coords, xr, wr, kernel_size, dilation)
    torch.testing.assert_close(out, ref, **TOL)
    for a, b in zip(_grads(out, (x, w)), _grads(ref, (xr, wr))):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_down_conv_matches_dense(device, plan_mode):
    coords, feats = _case(device, n=200, extent=8)
    weight = torch.randn(8, 3, 5, dtype=torch.float64, device=device)
    parents, kmap = downsample(coords)
    assert torch.equal(parents.cpu(), parents_of(coords.cpu()))
    x, w = _leaf(feats), _leaf(weight)
    out = sparse_conv(x, w, kmap)
    xr, wr = _leaf(feats), _leaf(weight)
    ref = dense_down(coords, xr, wr)
    torch.testing.assert_close(out, ref, **TOL)
    for a, b in zip(_grads(out, (x, w)), _grads(ref, (xr, wr))):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_transposed_conv_matches_dense_and_restores_fine_sites(device, plan_mode):
    fine, _ = _case(device, n=200, extent=8)
    parents, kmap = downsample(fine)
    up = kmap.transpose()
    assert (up.n_in, up.n_out) == (parents.shape[0], fine.shape[0])
    coarse = torch.randn(parents.shape[0], 4, dtype=torch.float64, device=device)
    weight = torch.randn(8, 4, 3, dtype=torch.float64, device=device)
    x, w = _leaf(coarse), _leaf(weight)
    out = sparse_conv(x, w, up)
    xr, wr = _leaf(coarse), _leaf(weight)
    ref = dense_up(parents, xr, wr, fine)
    torch.testing.assert_close(out, ref, **TOL)
    for a, b in zip(_grads(out, (x, w)), _grads(ref, (xr, wr))):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_restricted_submanifold_map_matches_masked_dense(device, plan_mode):
    coords, feats = _case(device, n=220)
    n = coords.shape[0]
    g = torch.Generator().manual_seed(3)
    out_rows = torch.randperm(n, generator=g)[: n // 3].to(device)  # any order
    in_mask = (torch.rand(n, generator=g) < 0.6).to(device)
    weight = torch.randn(27, 3, 2, dtype=torch.float64, device=device)
    index = CoordIndex(coords, pad=2)
    kmap = submanifold_map(index, coords, 3, 1, out_rows=out_rows, in_mask=in_mask)
    assert kmap.n_out == out_rows.numel() and kmap.identity is None
    x, w = _leaf(feats), _leaf(weight)
    out = sparse_conv(x, w, kmap)
    xr, wr = _leaf(feats), _leaf(weight)
    ref = dense_subm(coords, xr * in_mask[:, None], wr, out_coords=coords[out_rows])
    torch.testing.assert_close(out, ref, **TOL)
    gx, gw = _grads(out, (x, w))
    rx, rw = _grads(ref, (xr, wr))
    torch.testing.assert_close(gx, rx, **TOL)
    torch.testing.assert_close(gw, rw, **TOL)
    assert torch.all(gx[~in_mask] == 0)


@pytest.mark.parametrize("device", DEVICES)
def test_restricted_submanifold_map_equals_restrict_of_full_map(device):
    coords, _ = _case(device, n=220)
    n = coords.shape[0]
    g = torch.Generator().manual_seed(4)
    out_rows = torch.sort(torch.randperm(n, generator=g)[: n // 2]).values.to(device)
    in_mask = (torch.rand(n, generator=g) < 0.5).to(device)
    index = CoordIndex(coords, pad=2)
    direct = submanifold_map(index, coords, 3, 1, out_rows=out_rows, in_mask=in_mask)
    via = submanifold_map(index, coords, 3).restrict(out_rows=out_rows, in_mask=in_mask)
    assert direct.counts == via.counts
    assert torch.equal(direct.in_idx, via.in_idx) and torch.equal(direct.out_idx, via.out_idx)


@pytest.mark.parametrize("device", DEVICES)
def test_restricted_down_and_up_maps_match_masked_dense(device, plan_mode):
    fine, feats = _case(device, n=240, extent=8)
    parents, kmap = downsample(fine)
    g = torch.Generator().manual_seed(5)
    w = torch.randn(8, 3, 3, dtype=torch.float64, device=device)
    # down: outputs on a subset of parents, inputs from a subset of fine sites
    sub = torch.randperm(parents.shape[0], generator=g)[: parents.shape[0] // 2].to(device)
    fmask = (torch.rand(fine.shape[0], generator=g) < 0.7).to(device)
    out = sparse_conv(feats, w, kmap.restrict(out_rows=sub, in_mask=fmask))
    ref = dense_down(fine, feats * fmask[:, None], w, out_coords=parents[sub])
    torch.testing.assert_close(out, ref, **TOL)
    # up: outputs on a subset of fine sites, inputs from a subset of parents
    coarse = torch.randn(parents.shape[0], 3, dtype=torch.float64, device=device)
    fsub = torch.randperm(fine.shape[0], generator=g)[: fine.shape[0] // 3].to(device)
    pmask = (torch.rand(parents.shape[0], generator=g) < 0.5).to(device)
    out = sparse_conv(coarse, w, kmap.transpose().restrict(out_rows=fsub, in_mask=pmask))
    ref = dense_up(parents, coarse * pmask[:, None], w, fine)
    full_rows = {tuple(r): i for i, r in enumerate(fine.tolist())}
    pick = torch.tensor([full_rows[tuple(r)] for r in fine[fsub].tolist()], device=device)
    torch.testing.assert_close(out, ref[pick], **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_batches_never_mix(device, plan_mode):
    base = random_coords(90, 6, batch=1, low=-2).to(device)
    twin = base.clone()
    twin[:, 0] = 1
    coords = torch.cat([base, twin])
    feats = torch.randn(coords.shape[0], 3, dtype=torch.float64, device=device)
    weight = torch.randn(27, 3, 2, dtype=torch.float64, device=device)
    wd = torch.randn(8, 3, 2, dtype=torch.float64, device=device)
    t = SparseTensor(coords, feats)
    n0 = base.shape[0]
    changed = feats.clone()
    changed[n0:] = torch.randn(n0, 3, dtype=torch.float64, device=device) * 100
    kmap = t.submanifold_map(3)
    a, b = sparse_conv(feats, weight, kmap), sparse_conv(changed, weight, kmap)
    assert torch.equal(a[:n0], b[:n0]) and not torch.equal(a[n0:], b[n0:])
    # identical sites in the two batches with identical features give identical outputs
    same = torch.cat([feats[:n0], feats[:n0]])
    c = sparse_conv(same, weight, kmap)
    torch.testing.assert_close(c[:n0], c[n0:], **TOL)
    parents, dmap = t.down()
    assert int((parents[:, 0] == 0).sum()) * 2 == parents.shape[0]
    da, db = sparse_conv(feats, wd, dmap), sparse_conv(changed, wd, dmap)
    m0 = int((parents[:, 0] == 0).sum())
    assert torch.equal(da[:m0], db[:m0])


@pytest.mark.parametrize("device", DEVICES)
def test_negative_coordinates(device, plan_mode):
    coords = random_coords(150, 6, batch=1, low=-6).to(device)  # all spatial values < 0
    assert int(coords[:, 1:].max()) < 0
    feats = torch.randn(coords.shape[0], 2, dtype=torch.float64, device=device)
    w = torch.randn(27, 2, 2, dtype=torch.float64, device=device)
    t = SparseTensor(coords, feats)
    torch.testing.assert_close(sparse_conv(feats, w, t.submanifold_map(3)), dense_subm(coords, feats, w), **TOL)
    wd = torch.randn(8, 2, 2, dtype=torch.float64, device=device)
    parents, dmap = t.down()
    torch.testing.assert_close(sparse_conv(feats, wd, dmap), dense_down(coords, feats, wd), **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_surface_map_uses_grouped_plan_and_matches_dense(device):
    """A realistic (surface) map above the plan threshold: most rows go through dense GEMMs."""
    coords = surface_coords(24, batch=2, device=device)
    feats = torch.randn(coords.shape[0], 6, dtype=torch.float64, device=device)
    w = torch.randn(27, 6, 5, dtype=torch.float64, device=device)
    t = SparseTensor(coords, feats)
    kmap = t.submanifold_map(3)
    assert kmap.num_pairs >= conv_module.MIN_PLAN_PAIRS
    plan = conv_plan(kmap)
    assert len(plan.groups) > 1 and plan.dense_rows > 0.5 * kmap.n_out and plan.left_slices
    x, wl = _leaf(feats), _leaf(w)
    out = sparse_conv(x, wl, kmap)
    xr, wr = _leaf(feats), _leaf(w)
    ref = dense_subm(coords, xr, wr)
    torch.testing.assert_close(out, ref, **TOL)
    for a, b in zip(_grads(out, (x, wl)), _grads(ref, (xr, wr))):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("device", DEVICES)
def test_public_helpers_match_autograd(device, plan_mode):
    coords, feats = _case(device)
    w = torch.randn(27, 3, 4, dtype=torch.float64, device=device)
    kmap = SparseTensor(coords, feats).submanifold_map(3)
    x, wl = _leaf(feats), _leaf(w)
    out = sparse_conv(x, wl, kmap)
    gy = torch.randn_like(out)
    gx, gw = torch.autograd.grad(out, (x, wl), gy)
    torch.testing.assert_close(gather_gemm_scatter(feats, w, kmap), out.detach(), **TOL)
    torch.testing.assert_close(weight_gradient(feats, gy, kmap, 27), gw, **TOL)
    torch.testing.assert_close(gather_gemm_scatter(gy, w.transpose(1, 2), kmap.transpose()), gx, **TOL)


def test_gradcheck_tiny_cases(plan_mode):
    coords, feats = _case("cpu", n=24, extent=4, batch=2, cin=2)
    t = SparseTensor(coords, feats)
    kmap = t.submanifold_map(3)
    n = len(t)
    sub = submanifold_map(t.index, t.coords, 3, out_rows=torch.arange(0, n, 2),
                          in_mask=torch.arange(n) % 3 != 0)
    parents, dmap = t.down()
    coarse = torch.randn(parents.shape[0], 2, dtype=torch.float64)
    cases = [
        (kmap, _leaf(t.feats), _leaf(torch.randn(27, 2, 3, dtype=torch.float64))),
        (sub, _leaf(t.feats), _leaf(torch.randn(27, 2, 3, dtype=torch.float64))),
        (dmap, _leaf(t.feats), _leaf(torch.randn(8, 2, 3, dtype=torch.float64))),
        (dmap.transpose(), _leaf(coarse), _leaf(torch.randn(8, 2, 3, dtype=torch.float64))),
    ]
    bias = _leaf(torch.randn(3, dtype=torch.float64))
    for m, x, w in cases:
        assert torch.autograd.gradcheck(lambda a, b, c, m=m: sparse_conv(a, b, m, c), (x, w, bias))


def test_plan_is_cached_and_shared_with_the_transpose():
    coords = surface_coords(16)
    t = SparseTensor(coords, torch.randn(coords.shape[0], 4))
    kmap = t.submanifold_map(3)
    assert t.submanifold_map(3) is kmap
    assert conv_plan(kmap) is conv_plan(kmap)
    tr = kmap.transpose()
    assert kmap.transpose() is tr and tr.transpose() is kmap
    assert conv_plan(tr) is conv_plan(kmap.transpose())
