"""Kernel-map structure: CSR by offset, one output per offset, transposes, restriction."""

import pytest
import torch
from sparse.sparsekit import DEVICES, parents_of, random_coords, surface_coords

from insconv.sparse import (
    CoordIndex,
    KernelMap,
    SparseTensor,
    downsample,
    kernel_offsets,
    submanifold_map,
)


def _assert_csr(kmap: KernelMap):
    assert sum(kmap.counts) == kmap.num_pairs == kmap.out_idx.numel()
    assert kmap.in_idx.dtype == kmap.out_idx.dtype == torch.int64
    for _, s, e in kmap.offset_slices():
        o = kmap.out_idx[s:e]
        assert bool((o[1:] > o[:-1]).all())  # sorted, so unique within the offset
        assert int(o.min()) >= 0 and int(o.max()) < kmap.n_out
        i = kmap.in_idx[s:e]
        assert int(i.min()) >= 0 and int(i.max()) < kmap.n_in
        assert torch.unique(i).numel() == i.numel()  # transposed scatters never collide either


def _brute_pairs(coords, kernel_size, dilation):
    rows = {tuple(r): i for i, r in enumerate(coords.tolist())}
    pairs = []
    for k, (dx, dy, dz) in enumerate(kernel_offsets(kernel_size, dilation).tolist()):
        for o, (b, x, y, z) in enumerate(coords.tolist()):
            i = rows.get((b, x + dx, y + dy, z + dz))
            if i is not None:
                pairs.append((k, o, i))
    return pairs


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel_size,dilation", [(3, 1), (3, 2), (5, 1), (1, 1)])
def test_submanifold_map_equals_brute_force(device, kernel_size, dilation):
    raw = random_coords(120, 6, batch=2, low=-3)
    t = SparseTensor(raw.to(device), torch.zeros(raw.shape[0], 1, device=device))
    kmap = t.submanifold_map(kernel_size, dilation)
    _assert_csr(kmap)
    k_of_pair = kmap.offset_of_pairs()
    got = sorted(zip(k_of_pair.tolist(), kmap.out_idx.tolist(), kmap.in_idx.tolist()))
    assert got == sorted(_brute_pairs(t.coords.cpu(), kernel_size, dilation))
    assert kmap.identity == kernel_size**3 // 2
    c = kmap.identity
    s = sum(kmap.counts[:c])
    assert torch.equal(kmap.in_idx[s : s + len(t)], torch.arange(len(t), device=device))


def test_symmetric_build_matches_the_general_build():
    """The full map mirrors half of the offsets; a restriction that keeps everything does not."""
    coords = surface_coords(12, batch=2)
    t = SparseTensor(coords, torch.zeros(coords.shape[0], 1))
    full = t.submanifold_map(3)
    everything = torch.ones(len(t), dtype=torch.bool)
    general = submanifold_map(t.index, t.coords, 3, in_mask=everything)
    assert full.counts == general.counts
    assert torch.equal(full.in_idx, general.in_idx) and torch.equal(full.out_idx, general.out_idx)


def test_unsorted_coordinates_still_give_sorted_pairs():
    raw = random_coords(150, 6, batch=1)
    perm = torch.randperm(raw.shape[0], generator=torch.Generator().manual_seed(2))
    coords = raw[perm]
    kmap = submanifold_map(CoordIndex(coords), coords, 3)
    _assert_csr(kmap)
    got = sorted(zip(kmap.offset_of_pairs().tolist(), kmap.out_idx.tolist(), kmap.in_idx.tolist()))
    assert got == sorted(_brute_pairs(coords, 3, 1))


@pytest.mark.parametrize("device", DEVICES)
def test_downsample_map(device):
    fine = random_coords(200, 8, batch=2, low=-4).to(device)
    parents, kmap = downsample(fine)
    _assert_csr(kmap)
    assert torch.equal(parents.cpu(), parents_of(fine.cpu()))
    assert kmap.n_in == fine.shape[0] and kmap.n_out == parents.shape[0]
    assert torch.equal(torch.sort(kmap.in_idx).values, torch.arange(fine.shape[0], device=device))
    k = kmap.offset_of_pairs()
    f, p = fine[kmap.in_idx].long(), parents[kmap.out_idx].long()
    o = f[:, 1:] - 2 * p[:, 1:]
    assert torch.equal(k, o[:, 0] * 4 + o[:, 1] * 2 + o[:, 2]) and bool((f[:, 0] == p[:, 0]).all())
    up = kmap.transpose()
    assert (up.n_in, up.n_out) == (kmap.n_out, kmap.n_in)
    assert torch.equal(up.in_idx, kmap.out_idx) and torch.equal(up.out_idx, kmap.in_idx)


def test_transpose_is_cached_without_a_reference_cycle():
    import gc
    import weakref

    raw = random_coords(50, 5)
    kmap = SparseTensor(raw, torch.zeros(raw.shape[0], 1)).submanifold_map(3)
    t = kmap.transpose()
    assert kmap.transpose() is t and t.transpose() is kmap
    ref = weakref.ref(kmap)
    gc.disable()
    try:
        del kmap
        assert ref() is None  # freed by reference counting alone
    finally:
        gc.enable()
    assert t.n_in == t.n_out


def test_restrict_semantics():
    raw = random_coords(150, 6)
    t = SparseTensor(raw, torch.zeros(raw.shape[0], 1))
    kmap = t.submanifold_map(3)
    rows = torch.tensor([5, 0, 17])
    mask = torch.arange(len(t)) % 2 == 1
    sub = kmap.restrict(out_rows=rows, in_mask=mask)
    _assert_csr(sub)
    assert sub.n_out == 3 and sub.n_in == len(t) and sub.identity is None
    expect = sorted((k, j, i) for k, o, i in zip(kmap.offset_of_pairs().tolist(), kmap.out_idx.tolist(),
                                                  kmap.in_idx.tolist())
                    for j, r in enumerate(rows.tolist()) if o == r and i % 2 == 1)
    got = sorted(zip(sub.offset_of_pairs().tolist(), sub.out_idx.tolist(), sub.in_idx.tolist()))
    assert got == expect
    same = kmap.restrict()
    assert same.counts == kmap.counts and same.identity == kmap.identity
