"""Uncertainty-guided input selection and the frustum test on constructed cases."""

import math

import numpy as np
import pytest
import torch

from insconv.online.selection import (
    changed_only,
    frustum_mask,
    project,
    select_inputs,
    voxel_centres,
)

K = np.array([[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])  # 100 x 80 image
W, H = 100, 80


def _pose_looking_down_x() -> np.ndarray:
    """Camera at the origin looking along +x (OpenCV axes: x right = -y world, y down = -z)."""
    p = np.eye(4)
    p[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return p


def test_project_identity_pose_matches_pinhole():
    pts = torch.tensor([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.2, 0.4, 4.0]], dtype=torch.float64)
    uv, z = project(pts, K, np.eye(4))
    assert torch.allclose(z, pts[:, 2])
    assert torch.allclose(uv[:, 0], 100 * pts[:, 0] / pts[:, 2] + 49.5)
    assert torch.allclose(uv[:, 1], 100 * pts[:, 1] / pts[:, 2] + 39.5)


def test_project_uses_camera_to_world_pose():
    pose = _pose_looking_down_x()
    pose[:3, 3] = [1.0, 2.0, 3.0]
    # 2 m in front of the camera, 0.5 m to its right (world -y), on the optical axis height
    uv, z = project(np.array([[3.0, 1.5, 3.0]]), K, pose)
    assert z.item() == pytest.approx(2.0)
    assert uv[0, 0].item() == pytest.approx(49.5 + 100 * 0.5 / 2.0)
    assert uv[0, 1].item() == pytest.approx(39.5)


def test_frustum_mask_depth_and_image_bounds():
    # half-width of the image at depth 2 m: (49.5 + 0.5) / 100 * 2 = 1.0 m
    pts = np.array(
        [
            [0.0, 0.0, 2.0],  # centre: in
            [0.99, 0.0, 2.0],  # just inside the right border
            [1.01, 0.0, 2.0],  # just outside
            [0.0, 0.0, -1.0],  # behind the camera
            [0.0, 0.0, 0.05],  # closer than depth_min
            [0.0, 0.0, 5.0],  # farther than depth_max
            [0.0, 0.79, 2.0],  # inside the bottom border (half-height 0.8 m)
            [0.0, 0.81, 2.0],  # outside
        ]
    )
    m = frustum_mask(pts, K, np.eye(4), W, H, depth_min=0.1, depth_max=4.0)
    assert m.tolist() == [True, True, False, False, False, False, True, False]


def test_frustum_margins_enlarge_the_frustum():
    pts = np.array([[1.2, 0.0, 2.0], [0.0, 0.0, 4.3], [1.6, 0.0, 2.0]])
    plain = frustum_mask(pts, K, np.eye(4), W, H, 0.1, 4.0)
    wide = frustum_mask(pts, K, np.eye(4), W, H, 0.1, 4.0, pixel_margin=0.25, depth_margin=0.5)
    assert plain.tolist() == [False, False, False]
    # 0.25 * 100 px = 25 px = 0.5 m more at 2 m: 1.2 in, 1.6 out; depth up to 4.5 m
    assert wide.tolist() == [True, True, False]


def test_frustum_bad_arguments_raise():
    pts = np.zeros((1, 3))
    with pytest.raises(ValueError, match="depth_min"):
        frustum_mask(pts, K, np.eye(4), W, H, depth_min=2.0, depth_max=1.0)
    bad = np.eye(4)
    bad[0, 3] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        frustum_mask(pts, K, bad, W, H)
    with pytest.raises(ValueError, match="4x4"):
        project(pts, K, np.eye(3))
    with pytest.raises(ValueError, match="fx, fy"):
        project(pts, np.zeros((3, 3)), np.eye(4))


def test_voxel_centres_follow_the_grid():
    c = torch.tensor([[0, 1, 2, 3], [0, -1, 0, 4]], dtype=torch.int32)
    out = voxel_centres(c, 0.05, origin=(1.0, 0.0, 0.0))
    assert torch.allclose(out, torch.tensor([[1.05, 0.10, 0.15], [0.95, 0.0, 0.20]], dtype=torch.float64))


def test_selection_drops_confident_changed_and_keeps_new():
    nan = float("nan")
    #            0     1    2    3     4    5
    unc = torch.tensor([0.1, 0.5, nan, 0.39, 0.4, 0.9])
    changed = torch.tensor([True, True, True, True, True, False])
    sel = select_inputs(changed, unc, surround=None, theta=0.4)
    # 0 and 3 (< theta) dropped; 2 never predicted: kept; 4 == theta: kept; 5 unchanged
    assert sel.rows.tolist() == [1, 2, 4]
    assert sel.num_changed == 5 and sel.num_dropped == 2
    assert sel.num_added == 0 and sel.num_selected == 3


def test_selection_adds_uncertain_voxels_around_frustum_only():
    unc = torch.tensor([0.9, 0.9, 0.2, 0.41, 0.4, float("nan")])
    changed = torch.tensor([False, False, False, False, False, True])
    surround = torch.tensor([True, False, True, True, True, True])
    sel = select_inputs(changed, unc, surround, theta=0.4)
    # 0 and 3: uncertain and around the frustum -> added; 1 outside; 2 confident; 4 not > theta
    assert sel.rows.tolist() == [0, 3, 5]
    assert sel.added.tolist() == [True, True, False]
    assert sel.num_added == 2


def test_selection_accepts_row_indices_and_validates():
    unc = torch.full((4,), 0.5)
    sel = select_inputs(torch.tensor([3, 1]), unc, torch.tensor([0]), theta=0.4)
    assert sel.rows.tolist() == [0, 1, 3]
    with pytest.raises(ValueError, match="theta"):
        select_inputs(torch.tensor([0]), unc, theta=1.5)
    with pytest.raises(ValueError, match="row indices"):
        select_inputs(torch.tensor([7]), unc)
    with pytest.raises(ValueError, match="shape"):
        select_inputs(torch.ones(3, dtype=torch.bool), unc)
    with pytest.raises(ValueError, match="uncertainty"):
        select_inputs(torch.tensor([0]), torch.zeros(4, dtype=torch.int64))


def test_theta_extremes():
    unc = torch.tensor([0.0, 0.3, 1.0])
    changed = torch.ones(3, dtype=torch.bool)
    assert select_inputs(changed, unc, theta=0.0).rows.tolist() == [0, 1, 2]
    assert select_inputs(changed, unc, theta=1.0).rows.tolist() == [2]


def test_changed_only_keeps_every_changed_voxel():
    sel = changed_only(torch.tensor([False, True, True]), 3)
    assert sel.rows.tolist() == [1, 2]
    assert sel.num_dropped == 0 and sel.num_added == 0
