"""Back-projection of pixels onto voxels against a hand-made camera, and the multi-view aggregate."""

import math

import numpy as np
import pytest
import torch

from insconv.image import ViewAggregate, backproject_pixels

K = np.array([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])  # 5 x 5 image, centre pixel (2, 2)


def test_pixels_hit_the_voxel_their_surface_point_rounds_to():
    depth = np.ones((5, 5), np.float32)
    pix, grid = backproject_pixels(depth, K, np.eye(4), voxel_size=0.1)
    assert pix.tolist() == list(range(25))
    u, v = pix % 5, pix // 5
    # pixel (u, v) at depth 1 m: camera point ((u - 2) / 10, (v - 2) / 10, 1) -> voxel (u - 2, v - 2, 10)
    assert torch.equal(grid, torch.stack([u - 2, v - 2, torch.full_like(u, 10)], 1).to(torch.int32))


def test_the_pose_maps_camera_points_to_the_world():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, [1.0, 2.0, 0.5]
    depth = np.zeros((5, 5), np.float32)
    depth[2, 4] = 2.0  # u = 4, v = 2: camera point (0.4, 0, 2)
    pix, grid = backproject_pixels(depth, K, pose, voxel_size=0.1)
    world = rot @ np.array([0.4, 0.0, 2.0]) + [1.0, 2.0, 0.5]  # (1, 2.4, 2.5)
    assert pix.tolist() == [2 * 5 + 4]
    assert grid.tolist() == [np.floor(world / 0.1 + 0.5).astype(int).tolist()]


def test_invalid_depth_hits_nothing():
    depth = np.array([[0.0, np.nan, 0.05, 5.0, 1.0]], np.float32).repeat(5, 0)
    pix, _ = backproject_pixels(depth, K, np.eye(4), voxel_size=0.1, depth_min=0.1, depth_max=4.0)
    assert sorted(set((pix % 5).tolist())) == [4]
    with pytest.raises(ValueError, match="pose"):
        backproject_pixels(depth, K, np.diag([1.0, 1.0, -1.0, 1.0]), voxel_size=0.1)
    with pytest.raises(ValueError, match="depth must be"):
        backproject_pixels(depth[0], K, np.eye(4), voxel_size=0.1)


def test_a_voxel_gets_the_mean_and_max_of_the_pixels_that_hit_it():
    agg = ViewAggregate(channels=2)
    a, b = [1, 2, 3], [4, 5, 6]
    grid1 = torch.tensor([a, a, b])
    vals1 = torch.tensor([[1.0, 0.0], [3.0, 4.0], [5.0, 5.0]])
    assert agg.add(grid1, vals1).tolist() == [a, b]  # the voxels touched, sorted
    grid2 = torch.tensor([a])
    vals2 = torch.tensor([[8.0, -1.0]])
    assert agg.add(grid2, vals2).tolist() == [a]
    # voxel a: pixels (1, 0), (3, 4), (8, -1): mean (4, 1), max (8, 4)
    out = agg.query(torch.tensor([a, b, [0, 0, 0]]))
    assert out.shape == (3, agg.out_channels) == (3, 5)
    assert out[0].tolist() == pytest.approx([4.0, 1.0, 8.0, 4.0, math.log(4.0)])
    assert out[1].tolist() == pytest.approx([5.0, 5.0, 5.0, 5.0, math.log(2.0)])
    assert out[2].tolist() == [0.0] * 5  # never hit
    assert len(agg) == 2


def test_weights_weigh_the_mean_not_the_max():
    agg = ViewAggregate(channels=1)
    g = torch.tensor([[0, 0, 0], [0, 0, 0]])
    agg.add(g, torch.tensor([[0.0], [1.0]]), weights=torch.tensor([3.0, 1.0]))
    assert agg.query(g[:1])[0, :2].tolist() == pytest.approx([0.25, 1.0])
    with pytest.raises(ValueError, match="weights"):
        agg.add(g, torch.zeros(2, 1), weights=torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"values must be \[2, 1\]"):
        agg.add(g, torch.zeros(2, 3))


def test_many_views_match_a_direct_computation():
    rng = np.random.default_rng(0)
    agg = ViewAggregate(channels=3)
    grids, vals = [], []
    for _ in range(20):
        g = torch.from_numpy(rng.integers(-3, 3, size=(50, 3)).astype(np.int32))
        v = torch.from_numpy(rng.standard_normal((50, 3)).astype(np.float32))
        agg.add(g, v)
        grids.append(g)
        vals.append(v)
    g, v = torch.cat(grids), torch.cat(vals)
    uniq = torch.unique(g, dim=0)
    out = agg.query(uniq)
    for i, cell in enumerate(uniq):
        rows = (g == cell).all(1)
        assert torch.allclose(out[i, :3], v[rows].mean(0), atol=1e-5)
        assert torch.equal(out[i, 3:6], v[rows].amax(0))
        assert math.isclose(float(out[i, 6]), math.log1p(int(rows.sum())), rel_tol=1e-6)


def test_unhit_voxels_can_take_their_hit_neighbours_aggregate():
    agg = ViewAggregate(channels=1)
    agg.add(torch.tensor([[0, 0, 0], [0, 0, 0], [2, 0, 0]]), torch.tensor([[1.0], [3.0], [10.0]]))
    q = torch.tensor([[1, 0, 0], [1, 1, 1], [5, 5, 5], [0, 0, 0]])
    plain, filled = agg.query(q), agg.query(q, fill_radius=1)
    assert plain[:3].abs().sum() == 0 and torch.equal(plain[3], filled[3])  # a hit voxel keeps its own
    # (1, 0, 0): both neighbours, weighted by their pixels: (1 + 3 + 10) / 3; max 10; 0 pixels of its own
    assert filled[0].tolist() == pytest.approx([14.0 / 3.0, 10.0, 0.0])
    assert filled[1].tolist() == pytest.approx([14.0 / 3.0, 10.0, 0.0])  # diagonal neighbours count
    assert filled[2].tolist() == [0.0, 0.0, 0.0]  # nothing within reach
    assert ViewAggregate(channels=1).query(q, fill_radius=1).abs().sum() == 0
