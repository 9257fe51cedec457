"""Bitwise determinism across thread counts, and the bf16 path against fp32."""

import pytest
import torch
from sparse.sparsekit import DEVICES, surface_coords

import insconv.sparse.conv as conv_module
from insconv.sparse import SparseTensor, sparse_conv
from insconv.sparse.conv import conv_plan


def _run_all(kmap, dmap, x, w, wd, gy, xb, wb):
    xr, wr = x.clone().requires_grad_(), w.clone().requires_grad_()
    y = sparse_conv(xr, wr, kmap)
    y.backward(gy)
    xd, wdr = x.clone().requires_grad_(), wd.clone().requires_grad_()
    yd = sparse_conv(xd, wdr, dmap)
    yd.backward(torch.ones_like(yd))
    with torch.no_grad():
        yb = sparse_conv(xb, wb, kmap)
    return [y.detach(), xr.grad, wr.grad, yd.detach(), xd.grad, wdr.grad, yb]


@pytest.mark.parametrize(
    "cin,cout,per_offset", [(32, 32, False), (96, 48, False), (3, 16, False), (32, 32, True)]
)
def test_bitwise_equal_with_one_and_two_threads(cin, cout, per_offset, monkeypatch):
    """Grouped plan (wide GEMMs whose reductions MKL would split by thread) and per-offset plan."""
    if per_offset:
        monkeypatch.setattr(conv_module, "MIN_PLAN_PAIRS", 1 << 62)
    coords = surface_coords(32, batch=2)  # ~8k sites: large enough for the BLAS to thread
    g = torch.Generator().manual_seed(0)
    x = torch.randn(coords.shape[0], cin, generator=g)
    t = SparseTensor(coords, x)
    kmap = t.submanifold_map(3)
    _, dmap = t.down()
    assert bool(conv_plan(kmap).groups) != per_offset
    w = torch.randn(27, cin, cout, generator=g) / (27 * cin) ** 0.5
    wd = torch.randn(8, cin, cout, generator=g)
    gy = torch.randn(coords.shape[0], cout, generator=g)
    xb, wb = x.bfloat16(), w.bfloat16()
    results = []
    for threads in (1, 2, 1):
        torch.set_num_threads(threads)
        results.append(_run_all(kmap, dmap, x, w, wd, gy, xb, wb))
    for a, b, c in zip(*results):
        assert torch.equal(a, b) and torch.equal(a, c)


@pytest.mark.parametrize("device", DEVICES)
def test_bf16_close_to_fp32(device):
    coords = surface_coords(24, device=device)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(coords.shape[0], 32, generator=g).to(device)
    w = (torch.randn(27, 32, 32, generator=g) / (27 * 32) ** 0.5).to(device)
    kmap = SparseTensor(coords, x).submanifold_map(3)
    ref = sparse_conv(x, w, kmap)
    out = sparse_conv(x.bfloat16(), w.bfloat16(), kmap)
    assert out.dtype == torch.bfloat16
    err = (out.float() - ref).abs().max() / ref.abs().max()
    assert float(err) < 2e-2
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        auto = sparse_conv(x, w, kmap)
    assert auto.dtype == torch.bfloat16
    assert float((auto.float() - ref).abs().max() / ref.abs().max()) < 2e-2
    # bf16 weights with fp32 features follow the features
    assert sparse_conv(x, w.bfloat16(), kmap).dtype == torch.float32


def test_bf16_backward_runs_and_is_close():
    coords = surface_coords(16)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(coords.shape[0], 16, generator=g)
    w = torch.randn(27, 16, 8, generator=g) / 20
    kmap = SparseTensor(coords, x).submanifold_map(3)
    gy = torch.randn(coords.shape[0], 8, generator=g)
    ref = []
    for dt in (torch.float32, torch.bfloat16):
        xr = x.to(dt).detach().clone().requires_grad_()
        wr = w.to(dt).detach().clone().requires_grad_()
        sparse_conv(xr, wr, kmap).backward(gy.to(dt))
        ref.append((xr.grad.float(), wr.grad.float()))
    for a, b in zip(*ref):
        assert float((a - b).abs().max() / a.abs().max()) < 3e-2
