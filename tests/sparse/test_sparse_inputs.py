"""Bad input raises ValueError naming the problem; empty tensors give documented empty outputs."""

import pytest
import torch
from sparse.sparsekit import DEVICES, random_coords, surface_coords

from insconv.sparse import (
    CoordIndex,
    SparseDownConv3d,
    SparseTensor,
    SparseUpConv3d,
    SubMConv3d,
    downsample,
    sparse_conv,
    submanifold_map,
)


@pytest.mark.parametrize(
    "coords,match",
    [
        (torch.zeros(4, 4, dtype=torch.float32), "integer dtype"),
        (torch.zeros(4, 4, dtype=torch.bool), "integer dtype"),
        (torch.zeros(4, 3, dtype=torch.int32), r"shape \[N, 4\]"),
        (torch.zeros(4, dtype=torch.int32), r"shape \[N, 4\]"),
        (torch.tensor([[-1, 0, 0, 0]], dtype=torch.int32), "batch index"),
        (torch.tensor([[0, 40000, 0, 0]], dtype=torch.int64), "spatial values"),
        ([[0, 0, 0, 0]], "torch.Tensor"),
    ],
)
def test_bad_coords_raise(coords, match):
    n = coords.shape[0] if isinstance(coords, torch.Tensor) else 1
    with pytest.raises(ValueError, match=match):
        SparseTensor(coords, torch.zeros(n, 2))


def test_feats_must_match_coords():
    coords = random_coords(10, 4)
    with pytest.raises(ValueError, match="lengths must match"):
        SparseTensor(coords, torch.zeros(coords.shape[0] + 1, 2))
    with pytest.raises(ValueError, match=r"feats must have shape \[N, C\]"):
        SparseTensor(coords, torch.zeros(coords.shape[0]))
    with pytest.raises(ValueError, match="feats must be a torch.Tensor"):
        SparseTensor(coords, [[0.0]] * coords.shape[0])


def test_duplicate_coordinates_raise():
    coords = torch.tensor([[0, 1, 2, 3], [0, 0, 0, 0], [0, 1, 2, 3]], dtype=torch.int32)
    with pytest.raises(ValueError, match=r"duplicate rows, e.g. \[0, 1, 2, 3\]"):
        SparseTensor(coords, torch.zeros(3, 1))
    # the same site in another batch is not a duplicate
    ok = torch.tensor([[0, 1, 2, 3], [1, 1, 2, 3]], dtype=torch.int32)
    assert len(SparseTensor(ok, torch.zeros(2, 1))) == 2


def test_unsorted_input_is_sorted_with_its_permutation():
    coords = torch.tensor([[1, 0, 0, 0], [0, 5, 0, 0], [0, -3, 2, 1]], dtype=torch.int32)
    feats = torch.arange(3.0)[:, None]
    t = SparseTensor(coords, feats)
    assert t.coords.tolist() == [[0, -3, 2, 1], [0, 5, 0, 0], [1, 0, 0, 0]]
    assert torch.equal(t.coords, coords[t.input_order]) and torch.equal(t.feats, feats[t.input_order])


def test_mixed_devices_raise_meta():
    """The meta device is a real second device: mixing it in must be refused before any compute."""
    coords = random_coords(20, 4)
    with pytest.raises(ValueError, match="coords are on cpu but feats on meta"):
        SparseTensor(coords, torch.empty(coords.shape[0], 2, device="meta"))
    with pytest.raises(ValueError, match="meta device"):
        SparseTensor(coords.to("meta"), torch.empty(coords.shape[0], 2, device="meta"))
    t = SparseTensor(coords, torch.zeros(coords.shape[0], 2))
    kmap = t.submanifold_map(3)
    w = torch.zeros(27, 2, 3)
    with pytest.raises(ValueError, match="must be on one device"):
        sparse_conv(torch.empty(coords.shape[0], 2, device="meta"), w, kmap)
    with pytest.raises(ValueError, match="must be on one device"):
        sparse_conv(t.feats, w.to("meta"), kmap)
    with pytest.raises(ValueError, match="bias is on meta"):
        sparse_conv(t.feats, w, kmap, torch.zeros(3, device="meta"))
    with pytest.raises(ValueError, match="in_mask is on meta"):
        submanifold_map(t.index, t.coords, 3, in_mask=torch.ones(len(t), dtype=torch.bool, device="meta"))
    with pytest.raises(ValueError, match="out_rows is on meta"):
        submanifold_map(t.index, t.coords, 3, out_rows=torch.zeros(1, dtype=torch.int64, device="meta"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mixed_devices_raise_cuda():
    coords = random_coords(20, 4)
    with pytest.raises(ValueError, match="coords are on cpu but feats on cuda"):
        SparseTensor(coords, torch.zeros(coords.shape[0], 2, device="cuda"))
    t = SparseTensor(coords, torch.zeros(coords.shape[0], 2))
    kmap = t.submanifold_map(3)
    with pytest.raises(ValueError, match="must be on one device"):
        sparse_conv(t.feats.cuda(), torch.zeros(27, 2, 3, device="cuda"), kmap)
    with pytest.raises(ValueError, match="must be on one device"):
        sparse_conv(t.feats, torch.zeros(27, 2, 3, device="cuda"), kmap)


def test_bad_conv_arguments_raise():
    coords = random_coords(30, 4)
    t = SparseTensor(coords, torch.zeros(coords.shape[0], 2))
    kmap = t.submanifold_map(3)
    with pytest.raises(ValueError, match=r"weight must have shape \[K=27"):
        sparse_conv(t.feats, torch.zeros(8, 2, 3), kmap)
    with pytest.raises(ValueError, match=r"weight must have shape"):
        sparse_conv(t.feats, torch.zeros(27, 6), kmap)
    with pytest.raises(ValueError, match=r"C_in=4"):
        sparse_conv(t.feats, torch.zeros(27, 4, 3), kmap)
    with pytest.raises(ValueError, match="rows but the kernel map expects"):
        sparse_conv(t.feats[:-1], torch.zeros(27, 2, 3), kmap)
    with pytest.raises(ValueError, match="floating point"):
        sparse_conv(t.feats.long(), torch.zeros(27, 2, 3).long(), kmap)
    with pytest.raises(ValueError, match=r"bias must have shape \[3\]"):
        sparse_conv(t.feats, torch.zeros(27, 2, 3), kmap, torch.zeros(2))


def test_bad_map_arguments_raise():
    coords = random_coords(30, 4)
    index = CoordIndex(coords)
    n = coords.shape[0]
    with pytest.raises(ValueError, match="odd size"):
        submanifold_map(index, coords, 2)
    with pytest.raises(ValueError, match="dilation"):
        submanifold_map(index, coords, 3, 0)
    with pytest.raises(ValueError, match="out_rows values must lie"):
        submanifold_map(index, coords, 3, out_rows=torch.tensor([n]))
    with pytest.raises(ValueError, match="integer dtype"):
        submanifold_map(index, coords, 3, out_rows=torch.tensor([0.0]))
    with pytest.raises(ValueError, match="in_mask must be a bool tensor"):
        submanifold_map(index, coords, 3, in_mask=torch.ones(n))
    with pytest.raises(ValueError, match="in_mask must be a bool tensor"):
        submanifold_map(index, coords, 3, in_mask=torch.ones(n + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="index holds"):
        submanifold_map(index, coords[:-1], 3)
    _, dmap = downsample(coords)
    with pytest.raises(ValueError, match="duplicates"):
        dmap.restrict(out_rows=torch.tensor([0, 0]))


def test_up_conv_refuses_a_coarse_tensor_of_other_sites():
    fine = SparseTensor(random_coords(60, 6), torch.randn(60, 2)[: random_coords(60, 6).shape[0]])
    coarse = SparseDownConv3d(2, 3)(fine)
    other = SparseTensor(coarse.coords + torch.tensor([0, 50, 0, 0], dtype=torch.int32),
                         coarse.feats, stride=coarse.stride, cache=coarse.cache)
    up = SparseUpConv3d(3, 2)
    assert up(coarse, fine).feats.shape == (len(fine), 2)
    with pytest.raises(ValueError, match="does not match the downsampling"):
        up(other, fine)
    with pytest.raises(ValueError, match="needs a fine tensor of stride"):
        up(coarse, coarse)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_tensor_through_every_conv(device):
    """Documented behaviour: an empty tensor gives an empty output with the right channels."""
    empty = SparseTensor(torch.zeros(0, 4, dtype=torch.int32, device=device),
                         torch.zeros(0, 3, device=device, requires_grad=True))
    subm = SubMConv3d(3, 5, bias=True).to(device)
    y = subm(empty)
    assert y.feats.shape == (0, 5) and y.coords.shape == (0, 4)
    for k in (1, 5):
        assert SubMConv3d(3, 2, kernel_size=k).to(device)(empty).feats.shape == (0, 2)
    down = SparseDownConv3d(5, 4).to(device)
    c = down(y)
    assert c.feats.shape == (0, 4) and c.coords.shape == (0, 4) and c.stride == 2
    up = SparseUpConv3d(4, 6).to(device)
    u = up(c, y)
    assert u.feats.shape == (0, 6) and u.stride == 1
    u.feats.sum().backward()
    for m in (subm, down, up):
        assert torch.equal(m.weight.grad, torch.zeros_like(m.weight))
    assert empty.feats.grad.shape == (0, 3)


@pytest.mark.parametrize("device", DEVICES)
def test_map_without_pairs_gives_zero_or_bias(device):
    coords = random_coords(40, 5).to(device)
    t = SparseTensor(coords, torch.randn(coords.shape[0], 2, device=device))
    none = torch.zeros(len(t), dtype=torch.bool, device=device)
    kmap = submanifold_map(t.index, t.coords, 3, in_mask=none)
    assert kmap.num_pairs == 0 and kmap.n_out == len(t)
    w = torch.randn(27, 2, 3, device=device, requires_grad=True)
    out = sparse_conv(t.feats, w, kmap)
    assert torch.equal(out, torch.zeros(len(t), 3, device=device))
    b = torch.tensor([1.0, 2.0, 3.0], device=device)
    assert torch.equal(sparse_conv(t.feats, w, kmap, b), b.expand(len(t), 3))
    out.sum().backward()
    assert torch.equal(w.grad, torch.zeros_like(w))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dense", [True, False])
def test_low_level_functions_refuse_duplicate_coordinates(device, dense, monkeypatch):
    """CoordIndex (both lookup paths, hence submanifold_map) and downsample name the first
    repeated row, for a few rows and for more than the 4096 pairs where scatter paths change."""
    import insconv.sparse.coords as coords_module
    from insconv.sparse import CoordIndex
    from insconv.sparse.kernel_map import downsample

    if not dense:
        monkeypatch.setattr(coords_module, "DENSE_GRID_MAX_CELLS", 0)
    small = torch.tensor([[0, 1, 2, 3], [0, 0, 0, 0], [0, 5, 5, 5], [0, 1, 2, 3]], dtype=torch.int32, device=device)
    big = surface_coords(32, batch=2).to(device)  # ~8k rows
    big = torch.cat([big, big[7:8]])  # row len(big) - 1 repeats row 7
    for coords, row, first in ((small, 3, 0), (big, len(big) - 1, 7)):
        msg = rf"coords: row {row} \[.*\] repeats row {first}; coordinates must be unique"
        with pytest.raises(ValueError, match=msg):
            CoordIndex(coords)
        with pytest.raises(ValueError, match=msg):
            downsample(coords)
    unique = big[:-1]
    assert CoordIndex(unique).uses_dense_grid == dense and downsample(unique)[1].num_pairs == len(unique)
