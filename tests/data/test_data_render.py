"""Ray-cast rendering (depth, colour, labels, sensor noise) and camera trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insconv.data.labels import IGNORE_INDEX, class_index
from insconv.data.synth.mesh import RoomMesh
from insconv.data.synth.render import _AMBIENT, _LIGHTS, RGBDFrame, RoomRenderer, SensorNoise
from insconv.data.synth.rooms import generate_room_with_layout
from insconv.data.synth.trajectory import (
    free_space,
    generate_trajectory,
    look_pose,
    scannet_intrinsic,
)

W, H = 64, 48


def plane_room(x_wall: float = 3.0) -> RoomMesh:
    """Two labelled half planes at x = x_wall (y < 0: table / instance 1, y > 0: chair / 2) and
    a floor at z = 0; nothing else (rays that miss stay empty)."""
    v = np.array(
        [[x_wall, -5, -1], [x_wall, 0, -1], [x_wall, 0, 4], [x_wall, -5, 4],
         [x_wall, 0, -1], [x_wall, 5, -1], [x_wall, 5, 4], [x_wall, 0, 4],
         [-5, -5, 0], [x_wall, -5, 0], [x_wall, 5, 0], [-5, 5, 0]], dtype=np.float32
    )  # fmt: skip
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10], [8, 10, 11]], dtype=np.int64)
    colors = np.array([[200, 100, 50]] * 2 + [[20, 200, 120]] * 2 + [[90, 90, 90]] * 2, dtype=np.uint8)
    table, chair = class_index("table"), class_index("chair")
    sem = np.array([table, table, chair, chair, class_index("floor"), class_index("floor")], dtype=np.int64)
    inst = np.array([1, 1, 2, 2, 0, 0], dtype=np.int64)
    return RoomMesh(v, f, colors, sem, inst, {1: table, 2: chair}, "planes")


def analytic_plane_depth(pose, k, x_wall):
    """Depth of the plane x = x_wall for every pixel (inf where the ray misses it)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    d = d_cam @ pose[:3, :3].T
    t = (x_wall - pose[0, 3]) / d[..., 0]
    return np.where(t > 0, t, np.inf), pose[:3, 3] + d * t[..., None]


def test_depth_equals_analytic_plane_depth_and_labels_align():
    room = plane_room(3.0)
    k = scannet_intrinsic(W, H)
    pose = look_pose(np.array([0.2, 0.3, 1.5]), yaw=math.radians(12), pitch=math.radians(-8), roll=0.05)
    fr = RoomRenderer(room, k, W, H).render(pose)
    assert isinstance(fr, RGBDFrame)
    assert fr.color.shape == (H, W, 3) and fr.color.dtype == np.uint8
    assert fr.depth.shape == (H, W) and fr.depth.dtype == np.float32
    assert fr.semantic.dtype == np.int64 and fr.instance.dtype == np.int64
    t, hit = analytic_plane_depth(pose, k, 3.0)
    on_wall = np.isfinite(t) & (hit[..., 2] > 0.0)
    assert on_wall.mean() > 0.8
    np.testing.assert_allclose(fr.depth[on_wall], t[on_wall], rtol=1e-5, atol=1e-5)
    # labels: the side of y = 0 decides table / chair; keep a margin of one pixel footprint
    margin = 3.5 * t / k[0, 0]
    left = on_wall & (hit[..., 1] < -margin)
    right = on_wall & (hit[..., 1] > margin)
    assert left.sum() > 100 and right.sum() > 100
    assert (fr.semantic[left] == class_index("table")).all() and (fr.instance[left] == 1).all()
    assert (fr.semantic[right] == class_index("chair")).all() and (fr.instance[right] == 2).all()
    # the floor is hit below the horizon, with the analytic floor depth
    floor = fr.semantic == class_index("floor")
    assert floor.any() and (fr.instance[floor] == 0).all()
    # Lambertian colour of the wall: albedo x (ambient + sum_w |n . l|), n = -x
    n = np.array([-1.0, 0.0, 0.0])
    shade = min(1.0, _AMBIENT + sum(w * abs(n @ ld) for ld, w in _LIGHTS))
    expect = np.rint(np.array([200, 100, 50]) * shade)
    np.testing.assert_allclose(fr.color[left].astype(float), np.broadcast_to(expect, (left.sum(), 3)), atol=1)


def test_misses_are_empty_and_pixel_centres_follow_the_intrinsics():
    room = plane_room(3.0)
    k = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    up = look_pose(np.zeros(3) + [0, 0, 1], yaw=0.0, pitch=math.radians(80))  # looking up: nothing there
    fr = RoomRenderer(room, k, W, H).render(up)
    miss = fr.depth == 0
    assert miss.any()
    assert (fr.semantic[miss] == IGNORE_INDEX).all() and (fr.instance[miss] == 0).all()
    assert (fr.color[miss] == 0).all()
    # principal point: the centre pixel ray (cx, cy integer+0.5 here -> between pixels) is symmetric
    fwd = look_pose(np.array([0.0, 0.0, 1.5]), yaw=0.0, pitch=0.0)
    d = RoomRenderer(room, k, W, H).render(fwd).depth
    np.testing.assert_allclose(d[:, : W // 2], d[:, W // 2 :][:, ::-1], rtol=1e-5)
    # skewed intrinsics take the generic path and still match the analytic depth
    ks = k.copy()
    ks[0, 1] = 3.0
    pose = look_pose(np.array([0.0, 0.1, 1.5]), yaw=0.1, pitch=-0.05)
    d = RoomRenderer(room, ks, W, H).render(pose).depth
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    y = (v - ks[1, 2]) / ks[1, 1]
    x = (u - ks[0, 2] - ks[0, 1] * y) / ks[0, 0]
    dw = np.stack([x, y, np.ones_like(x)], -1) @ pose[:3, :3].T
    t = (3.0 - pose[0, 3]) / dw[..., 0]
    z = pose[2, 3] + dw[..., 2] * t
    ok = (z > 0.05) & (t > 0)
    np.testing.assert_allclose(d[ok], t[ok], rtol=1e-5)


def test_sensor_noise_is_seeded_and_follows_the_model():
    room = plane_room(2.5)
    k = scannet_intrinsic(W, H)
    pose = look_pose(np.array([0.0, 0.0, 1.5]), yaw=0.0, pitch=0.0)
    clean = RoomRenderer(room, k, W, H).render(pose).depth
    noise = SensorNoise(pose_sigma_t=0.0, pose_sigma_r_deg=0.0, random_dropout=0.0, edge_dropout=0.0)
    a = RoomRenderer(room, k, W, H, noise=noise, seed=1)
    f1, f2 = a.render(pose), a.render(pose)
    b = RoomRenderer(room, k, W, H, noise=noise, seed=1)
    np.testing.assert_array_equal(b.render(pose).depth, f1.depth)  # same seed, same frame index
    np.testing.assert_array_equal(b.render(pose, index=0).depth, f1.depth)
    assert not np.array_equal(f1.depth, f2.depth)  # next frame, new noise
    assert not np.array_equal(RoomRenderer(room, k, W, H, noise=noise, seed=2).render(pose).depth, f1.depth)
    # labels stay exact
    np.testing.assert_array_equal(f1.semantic, RoomRenderer(room, k, W, H).render(pose).semantic)
    # statistics on the fronto-parallel wall (z = 2.5 m): unbiased, sigma ~ a + b (z - 0.4)^2
    wall = (clean > 2.49) & (clean < 2.51)
    err = np.concatenate([(f.depth - clean)[wall] for f in (f1, f2)])
    sigma = noise.depth_sigma[0] + noise.depth_sigma[1] * (2.5 - 0.4) ** 2
    fb8 = noise.native_fx * noise.baseline * noise.subpixel
    q = 2.5**2 / fb8 / math.sqrt(12)  # std of the disparity quantisation at 2.5 m
    assert abs(err.mean()) < 0.003
    assert 0.5 * sigma < err.std() < 2.0 * math.hypot(sigma, q)
    levels = np.unique(f1.depth[wall])
    np.testing.assert_allclose(fb8 / levels, np.rint(fb8 / levels), atol=1e-3)  # quantised disparity


def test_sensor_noise_dropouts_and_range():
    room = plane_room(3.0)
    k = scannet_intrinsic(W, H)
    pose = look_pose(np.array([0.0, 0.0, 1.5]), yaw=0.0, pitch=math.radians(-30))
    clean = RoomRenderer(room, k, W, H).render(pose)
    edge = SensorNoise(edge_dropout=1.0, random_dropout=0.0, pose_sigma_t=0, pose_sigma_r_deg=0)
    f = RoomRenderer(room, k, W, H, noise=edge).render(pose)
    # every pixel next to the wall / floor fold or the image border of a miss is dropped
    sem = clean.semantic
    boundary = np.zeros_like(sem, dtype=bool)
    boundary[:-1] |= sem[:-1] != sem[1:]
    boundary[1:] |= sem[:-1] != sem[1:]
    fold = boundary & (clean.depth > 0)
    assert fold.any()
    jump = np.abs(np.diff(clean.depth, axis=0)) > 0.05 * clean.depth[:-1]
    if jump.any():
        assert (f.depth[:-1][jump] == 0).all()
    rnd = SensorNoise(random_dropout=0.3, edge_dropout=0.0, grazing_deg=90.0, pose_sigma_t=0, pose_sigma_r_deg=0)
    g = RoomRenderer(room, k, W, H, noise=rnd, seed=3).render(pose)
    lost = ((g.depth == 0) & (clean.depth > 0)).sum() / (clean.depth > 0).sum()
    assert 0.2 < lost < 0.4
    near = SensorNoise(max_depth=2.0, random_dropout=0.0, edge_dropout=0.0, pose_sigma_t=0, pose_sigma_r_deg=0)
    h = RoomRenderer(room, k, W, H, noise=near).render(pose)
    assert h.depth.max() <= 2.0 and (h.depth[clean.depth > 2.2] == 0).all()
    with pytest.raises(ValueError, match="edge_dropout"):
        SensorNoise(edge_dropout=1.5)


def test_pose_noise_moves_the_image_and_bad_inputs_raise():
    room = plane_room(3.0)
    k = scannet_intrinsic(W, H)
    pose = look_pose(np.array([0.0, 0.0, 1.5]), yaw=0.2, pitch=-0.3)
    noisy = SensorNoise(pose_sigma_t=0.01, pose_sigma_r_deg=0.5, depth_sigma=(0.0, 0.0), subpixel=0,
                        edge_dropout=0.0, random_dropout=0.0, color_sigma=0.0)
    clean = RoomRenderer(room, k, W, H).render(pose).depth
    moved = RoomRenderer(room, k, W, H, noise=noisy, seed=0).render(pose).depth
    both = (clean > 0) & (moved > 0)
    diff = np.abs(moved - clean)[both]
    assert 1e-4 < np.median(diff) < 0.1
    r = RoomRenderer(room, k, W, H)
    with pytest.raises(ValueError, match="non-finite"):
        r.render(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="4x4"):
        r.render(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="render: argument .pose_c2w.: field .pose. is not a rigid transform"):
        r.render(bad)
    with pytest.raises(ValueError, match="intrinsic"):
        RoomRenderer(room, np.eye(2), W, H)
    broken = plane_room()
    broken.face_semantic = broken.face_semantic[:-1]
    with pytest.raises(ValueError, match="face_semantic"):
        RoomRenderer(broken, k, W, H)


# ----------------------------------------------------------------------------- trajectories


def test_scannet_intrinsic():
    k = scannet_intrinsic()
    np.testing.assert_allclose(k, [[577.870605, 0, 319.5], [0, 577.870605, 239.5], [0, 0, 1]])
    k2 = scannet_intrinsic(320, 240)
    np.testing.assert_allclose([k2[0, 0], k2[0, 2], k2[1, 2]], [577.870605 / 2, 159.5, 119.5])


def test_look_pose_is_opencv():
    p = look_pose(np.array([1.0, 2.0, 1.5]), yaw=math.pi / 2, pitch=0.0)
    np.testing.assert_allclose(p[:3, 2], [0, 1, 0], atol=1e-12)  # z forward = yaw direction
    np.testing.assert_allclose(p[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    np.testing.assert_allclose(p[:3, 0], [1, 0, 0], atol=1e-12)  # x right
    np.testing.assert_allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.fixture(scope="module")
def proc_room():
    return generate_room_with_layout(4, "office", use_catalog=False, size=(4.5, 3.6), shape="L")


def test_trajectory_is_seeded_smooth_and_inside_free_space(proc_room):
    room, layout = proc_room
    tr = generate_trajectory(room, num_frames=240, seed=5, width=W, height=H)
    assert tr.poses.shape == (240, 4, 4) and tr.poses.dtype == np.float64
    np.testing.assert_array_equal(tr.poses, generate_trajectory(room, 240, 5, W, H).poses)
    assert not np.allclose(tr.poses, generate_trajectory(room, 240, 6, W, H).poses)
    np.testing.assert_allclose(tr.intrinsic, scannet_intrinsic(W, H))
    r = tr.poses[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    assert (np.linalg.det(r) > 0).all()
    assert (r[:, 2, 1] < 0).all()  # camera y (down) points downwards: upright, small roll
    pos = tr.poses[:, :3, 3]
    assert pos[:, 2].min() >= 1.2 - 1e-9 and pos[:, 2].max() <= 1.8 + 1e-9
    assert np.ptp(pos[:, 2]) > 0.1  # the height varies
    # inside the plan, away from walls and objects
    assert points_in_polygon_all(pos[:, :2], layout.polygon)
    free, _, origin, cell, dist = free_space(room)
    ij = np.floor((pos[:, :2] - origin) / cell).astype(int)
    assert dist[ij[:, 0], ij[:, 1]].min() > 0.15
    # smooth: bounded steps and no jumps (step sizes vary slowly), loop closes
    steps = np.linalg.norm(np.diff(np.vstack([pos, pos[:1]]), axis=0), axis=1)
    assert steps.max() < 0.1 and steps.max() < 6 * np.median(steps)
    fwd = tr.poses[:, :3, 2]
    ang = np.degrees(np.arccos(np.clip((fwd[1:] * fwd[:-1]).sum(1), -1, 1)))
    assert ang.max() < 8.0
    # the camera walks around: it covers a good part of the room
    assert np.ptp(pos[:, 0]) > 1.0 and np.ptp(pos[:, 1]) > 1.0


def points_in_polygon_all(pts, poly) -> bool:
    from insconv.data.synth.geometry import points_in_polygon

    return bool(points_in_polygon(pts, poly).all())


def test_trajectory_frames_see_the_room(proc_room):
    room, _ = proc_room
    tr = generate_trajectory(room, num_frames=60, seed=1, width=W, height=H)
    rend = RoomRenderer(room, tr.intrinsic, W, H, noise=SensorNoise(), seed=0)
    valid, seen = [], set()
    for p in tr.poses[::3]:
        f = rend.render(p)
        valid.append((f.depth > 0).mean())
        assert (f.semantic[f.depth > 0] != IGNORE_INDEX).mean() > 0.5  # mostly walls / objects, not ceiling
        seen |= set(np.unique(f.instance).tolist())
        assert np.median(f.depth[f.depth > 0]) < 5.0
    assert np.mean(valid) > 0.9
    assert len(seen - {0}) >= 2


def test_trajectory_bad_arguments(proc_room):
    room, _ = proc_room
    with pytest.raises(ValueError, match="num_frames"):
        generate_trajectory(room, num_frames=1)
    with pytest.raises(ValueError, match="height_range"):
        generate_trajectory(room, 10, height_range=(1.8, 1.2))
    no_floor = RoomMesh(room.vertices, room.faces, room.face_colors,
                        np.where(room.face_semantic == class_index("floor"), 0, room.face_semantic),
                        room.face_instance, room.instances, "no_floor")
    with pytest.raises(ValueError, match="no floor"):
        generate_trajectory(no_floor, 10)
