"""Voxelize (average pooling, inverse map) and devoxelize round trip; majority labels."""

import pytest
import torch
from sparse.sparsekit import DEVICES

from insconv.sparse import devoxelize, voxel_majority, voxelize


@pytest.mark.parametrize("device", DEVICES)
def test_voxelize_round_trip(device):
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(2000, 3, generator=g) * 0.5 - 0.25).to(device)  # includes negative coords
    feats = torch.randn(2000, 3, generator=g).to(device)
    batch = (torch.arange(2000) % 2).to(device)
    t, inverse = voxelize(pts, feats, 0.05, batch=batch)
    # every point maps to the voxel that contains it, in its own batch
    cell = torch.floor(pts / 0.05).to(torch.int32)
    assert torch.equal(t.coords[inverse, 1:], cell)
    assert torch.equal(t.coords[inverse, 0], batch.to(torch.int32))
    # voxel features are the mean of their points
    expect = {}
    for i, v in enumerate(inverse.tolist()):
        expect.setdefault(v, []).append(feats[i].cpu())
    assert len(expect) == len(t)  # no empty voxels
    for v, rows in expect.items():
        torch.testing.assert_close(t.feats[v].cpu(), torch.stack(rows).mean(0))
    # sites are unique and sorted; devoxelize maps back per point
    keys = [tuple(r) for r in t.coords.tolist()]
    assert keys == sorted(set(keys))
    back = devoxelize(t.feats, inverse)
    assert back.shape == feats.shape and torch.equal(back, t.feats[inverse])
    # one point per voxel: the round trip is the identity
    t1, inv1 = voxelize(t.coords[:, 1:].float() * 0.05 + 0.025, t.feats, 0.05, batch=t.coords[:, 0])
    assert torch.equal(t1.coords, t.coords) and torch.equal(devoxelize(t1.feats, inv1), t.feats)


def test_voxelize_is_bitwise_deterministic_across_threads():
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(50000, 3, generator=g)
    feats = torch.randn(50000, 8, generator=g)
    outs = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        outs.append(voxelize(pts, feats, 0.02)[0].feats)
    assert torch.equal(outs[0], outs[1])


def test_voxel_majority_labels():
    inverse = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])
    labels = torch.tensor([4, 4, 7, 5, 2, -100, -100, 9, -100, -100])
    out = voxel_majority(labels, inverse, 5)
    # voxel 1 is a tie (5 vs 2): the smaller label wins; voxels 3 and 4 have no valid label
    assert out.tolist() == [4, 2, 9, -100, -100]
    assert out.dtype == labels.dtype
    assert voxel_majority(torch.full((3,), -100), torch.tensor([0, 1, 1]), 2).tolist() == [-100, -100]


def test_voxelize_bad_input():
    pts, feats = torch.zeros(4, 3), torch.zeros(4, 2)
    with pytest.raises(ValueError, match=r"points must have shape \[N, 3\]"):
        voxelize(torch.zeros(4, 2), feats, 0.1)
    with pytest.raises(ValueError, match="floating-point"):
        voxelize(torch.zeros(4, 3, dtype=torch.int64), feats, 0.1)
    with pytest.raises(ValueError, match="rows but points has"):
        voxelize(pts, torch.zeros(5, 2), 0.1)
    with pytest.raises(ValueError, match=r"feats must be a torch.Tensor \[N, C\]"):
        voxelize(pts, torch.zeros(4), 0.1)
    with pytest.raises(ValueError, match="floating point"):
        voxelize(pts, torch.zeros(4, 2, dtype=torch.int64), 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(pts, feats, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        voxelize(torch.tensor([[0.0, float("nan"), 0.0]]), torch.zeros(1, 1), 0.1)
    with pytest.raises(ValueError, match="batch must be an integer tensor"):
        voxelize(pts, feats, 0.1, batch=torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="batch must be an integer tensor"):
        voxelize(pts, feats, 0.1, batch=torch.zeros(4))
    with pytest.raises(ValueError, match="on meta"):
        voxelize(pts, torch.zeros(4, 2, device="meta"), 0.1)
