"""Coordinate keys and CoordIndex: the dense-grid and binary-search paths agree."""

import numpy as np
import pytest
import torch
from sparse.sparsekit import DEVICES, random_coords

import insconv.sparse.coords as coords_module
from insconv.sparse import (
    CoordIndex,
    SparseTensor,
    check_coords,
    pack_keys,
    submanifold_map,
    unpack_keys,
)
from insconv.sparse.coords import GRID_OFFSET, pack_grid, unpack_grid
from insconv.sparse.kernel_map import kernel_offsets


def _binary_index(coords, monkeypatch, pad=2):
    monkeypatch.setattr(coords_module, "DENSE_GRID_MAX_CELLS", 0)
    index = CoordIndex(coords, pad=pad)
    monkeypatch.undo()
    assert not index.uses_dense_grid
    return index


@pytest.mark.parametrize("device", DEVICES)
def test_pack_unpack_round_trip_and_order(device):
    c = torch.tensor([[0, -32768, 0, 5], [0, 32767, -1, 0], [3, 0, 0, 0], [0, 0, 0, -32768]],
                     dtype=torch.int32, device=device)
    assert torch.equal(unpack_keys(pack_keys(c)), c)
    order = torch.argsort(pack_keys(c))
    rows = [tuple(r) for r in c[order].tolist()]
    assert rows == sorted(rows)  # key order == lexicographic row order


@pytest.mark.parametrize("device", DEVICES)
def test_dense_and_binary_search_lookups_agree(device, monkeypatch):
    coords = random_coords(400, 9, batch=3, low=-5).to(device)
    dense = CoordIndex(coords, pad=2)
    assert dense.uses_dense_grid
    binary = _binary_index(coords, monkeypatch)
    g = torch.Generator().manual_seed(1)
    query = torch.cat([
        coords,  # all present
        random_coords(300, 13, batch=4, low=-7, generator=g).to(device),  # mixed, outside bbox too
    ])
    a, b = dense.lookup(query), binary.lookup(query)
    assert torch.equal(a, b)
    assert torch.equal(a[: coords.shape[0]], torch.arange(coords.shape[0], device=device))
    truth = {tuple(r): i for i, r in enumerate(coords.tolist())}
    expect = [truth.get(tuple(r), -1) for r in query.tolist()]
    assert a.tolist() == expect
    offs = kernel_offsets(5, device=device)
    assert torch.equal(dense.neighbours(coords, offs), binary.neighbours(coords, offs))


@pytest.mark.parametrize("device", DEVICES)
def test_kernel_maps_identical_on_both_index_paths(device, monkeypatch):
    raw = random_coords(300, 8, batch=2, low=-4)
    coords = SparseTensor(raw, torch.zeros(raw.shape[0], 1)).coords.to(device)
    dense = CoordIndex(coords, pad=2)
    binary = _binary_index(coords, monkeypatch)
    for k, dil in [(3, 1), (3, 2), (5, 1), (1, 1)]:
        a = submanifold_map(dense, coords, k, dil)
        b = submanifold_map(binary, coords, k, dil)
        assert a.counts == b.counts
        assert torch.equal(a.in_idx, b.in_idx) and torch.equal(a.out_idx, b.out_idx)
    rows = torch.arange(0, coords.shape[0], 3, device=device)
    mask = torch.arange(coords.shape[0], device=device) % 2 == 0
    a = submanifold_map(dense, coords, 3, out_rows=rows, in_mask=mask)
    b = submanifold_map(binary, coords, 3, out_rows=rows, in_mask=mask)
    assert a.counts == b.counts and torch.equal(a.in_idx, b.in_idx) and torch.equal(a.out_idx, b.out_idx)


def test_binary_search_never_aliases_across_packed_fields(monkeypatch):
    """x = 32767 + 1 would carry into the batch field of the packed key if left unchecked."""
    coords = torch.tensor([[0, 32767, 5, 5], [1, -32768, 5, 5], [0, 0, 0, 32767], [0, 0, 1, -32768]],
                          dtype=torch.int32)
    t = SparseTensor(coords, torch.zeros(4, 1))
    for index in (CoordIndex(t.coords), _binary_index(t.coords, monkeypatch)):
        query = torch.tensor([[0, 32768, 5, 5], [0, 0, 0, 32768], [-1, 0, 0, 0], [1 << 15, 0, 0, 0]])
        assert index.lookup(query).tolist() == [-1, -1, -1, -1]
        assert index.lookup(t.coords).tolist() == [0, 1, 2, 3]


def test_empty_index_finds_nothing():
    index = CoordIndex(torch.zeros(0, 4, dtype=torch.int32))
    assert index.lookup(torch.zeros(3, 4, dtype=torch.int32)).tolist() == [-1, -1, -1]
    assert index.neighbours(torch.zeros(2, 4, dtype=torch.int32), kernel_offsets(3)).shape == (27, 2)


def test_check_coords_returns_contiguous_int32():
    c = torch.tensor([[0, 1, 2, 3], [1, -4, 5, 6]], dtype=torch.int64).t().contiguous().t()
    out = check_coords(c)
    assert out.dtype == torch.int32 and out.is_contiguous() and out.tolist() == c.tolist()


def test_grid_keys_round_trip_and_sort_lexicographically():
    rng = np.random.default_rng(0)
    lo, hi = -GRID_OFFSET, GRID_OFFSET
    grid = rng.integers(lo, hi, size=(2000, 3)).astype(np.int64)
    grid[:4] = [[lo, lo, lo], [hi - 1, hi - 1, hi - 1], [0, 0, 0], [-1, 0, 1]]
    keys = pack_grid(grid)
    np.testing.assert_array_equal(unpack_grid(keys), grid)
    assert unpack_grid(keys).dtype == np.int32
    np.testing.assert_array_equal(np.argsort(keys, kind="stable"), np.lexsort(grid.T[::-1]))
