"""Convolution over position tables: every path of ``table_conv`` equals a float64 reference,
and ``ConvWeight``'s layouts follow in-place changes of the weight."""

from __future__ import annotations

import pytest
import torch

from insconv.sparse import table_conv as tc
from insconv.sparse.table_conv import ConvWeight, table_conv

DT = torch.float64
TOL = 1e-10


DENSE = {"DENSE_WASTE_LIMIT": 1 << 60, "ABSENT_WEIGHT_LIMIT": 1 << 60}


@pytest.mark.parametrize("path", [{**DENSE, "FEW_ROWS": -1},
                                  {**DENSE, "FEW_ROWS": 1 << 30},
                                  {"DENSE_WASTE_LIMIT": -1},
                                  {"ABSENT_WEIGHT_LIMIT": -1},
                                  {"DENSE_WASTE_LIMIT": -1, "PAIR_CONV_MAX_PAIRS": -1}],
                         ids=["dense", "dense_few_rows", "pairs", "pairs_absent_offsets", "engine"])
@pytest.mark.parametrize("identity", [None, 13])
@pytest.mark.parametrize("n_out", [40, 3])
@pytest.mark.parametrize("dtype, cin, cout, tol", [(DT, 5, 3, TOL), (torch.float32, 8, 4, 1e-5)],
                         ids=["float64", "float32_grouped_mm"])  # pair path: mm per offset / one grouped_mm
def test_table_conv_paths_equal_reference(path, identity, n_out, dtype, cin, cout, tol, monkeypatch):
    for name, value in path.items():
        monkeypatch.setattr(tc, name, value)
    torch.manual_seed(0)
    n_in, k = 55, 27
    z, w = torch.randn(n_in, cin, dtype=dtype), torch.randn(k, cin, cout, dtype=dtype)
    density = 0.3 if n_out > 3 else 0.05  # few rows: most offsets empty
    tables = [torch.where(torch.rand(n_out, k) < density, torch.randint(0, n_in, (n_out, k)), -1) for _ in range(2)]
    if identity is not None:
        tables[0][:, identity] = torch.arange(n_out)
    ref = torch.zeros(n_out, cout, dtype=DT)
    for t in tables:
        for o, kk in (t >= 0).nonzero().tolist():
            ref[o] += z[t[o, kk]].to(DT) @ w[kk].to(DT)
    cache, cw = {}, ConvWeight(w)
    assert tc._one_grouped_mm(z, w) == (dtype == torch.float32)
    for _ in range(2):  # built, then from the cache
        assert torch.allclose(table_conv(z, w, tables, identity, cache).to(DT), ref, atol=tol)
        assert torch.allclose(table_conv(z, cw, tables, identity, cache).to(DT), ref, atol=tol)


def test_conv_weight_layouts_follow_in_place_changes():
    w = torch.randn(27, 4, 6, dtype=DT)
    cw = ConvWeight(w)
    want = w.permute(2, 0, 1).reshape(6, 27 * 4).clone()
    assert torch.equal(cw.transposed(DT), want)
    assert cw.transposed(DT) is cw.transposed(DT)  # kept
    assert len(cw.offsets(DT)) == 27 and torch.equal(cw.offsets(DT)[5], w[5])
    with torch.no_grad():
        w.mul_(2)
    assert torch.equal(cw.transposed(DT), 2 * want)  # rebuilt after the in-place change
    assert torch.equal(cw.offsets(DT)[5], 2 * want.view(6, 27, 4)[:, 5].t())
    assert cw.transposed(torch.float32).dtype == torch.float32
    assert cw.offsets(torch.float32)[0].dtype == torch.float32
