"""TSDF reconstruction: coverage, fixed grid, partial subsets, change sets, labels, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from data.roomkit import (
    FLOOR,
    TABLE,
    WALL,
    BoxRenderer,
    intrinsic_for,
    look_at,
    tiny_room,
    tiny_sequence,
)

from insconv.data.recon.tsdf import (
    MeshLabeler,
    ReconstructionConfig,
    TSDFReconstructor,
    grid_coverage,
    is_subset,
    prefix_lengths,
    reconstruct_sequence,
    visible_surface_voxels,
    voxelize_points,
)
from insconv.sparse.coords import pack_grid, unpack_grid


@pytest.fixture(scope="module")
def room():
    return tiny_room(1)


@pytest.fixture(scope="module")
def seq(room):
    return tiny_sequence(room, 40, 120, 90)


def _labeler(room, vs):
    return MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=2 * vs)


@pytest.mark.parametrize("vs", [0.05, 0.02])
def test_coverage_of_visible_surface(room, seq, vs):
    cfg = ReconstructionConfig(voxel_size=vs)
    res = reconstruct_sequence(seq, cfg, _labeler(room, vs), levels=(0.5, 1.0))
    gt = visible_surface_voxels(room.vertices, room.faces, seq.intrinsic, seq.poses(), seq.width, seq.height,
                                vs, cfg.depth_min, cfg.depth_max)  # fmt: skip
    cov = grid_coverage(res.complete.grid, gt)
    assert cov >= 0.9, cov
    # not a blob: the surface shell stays close to the ground-truth voxel count and the mesh
    assert len(res.complete) < 1.6 * len(gt)
    _, _, dist = _labeler(room, vs)(res.complete.coords)
    assert np.median(dist) < 0.5 * vs and np.percentile(dist, 95) <= 1.05 * vs


def test_grid_and_labels(room, seq):
    vs = 0.05
    s = reconstruct_sequence(seq, ReconstructionConfig(voxel_size=vs), _labeler(room, vs)).complete
    np.testing.assert_array_equal(s.coords, (s.grid * vs).astype(np.float32))
    assert s.voxel_size == vs and s.grid.dtype == np.int32
    keys = pack_grid(s.grid)
    assert (np.diff(keys) > 0).all()  # sorted, unique
    np.testing.assert_array_equal(unpack_grid(keys), s.grid)
    # labels: low walls are wall, the floor is floor, the table top voxels are table
    assert (s.semantic[(s.coords[:, 2] < 0.03) & (np.abs(s.coords[:, 0]) < 1.2) & (np.abs(s.coords[:, 1]) < 1.0)]
            == FLOOR).mean() > 0.95  # fmt: skip
    top = np.abs(s.coords[:, 2] - 0.75) < 0.03
    assert (s.semantic[top] == TABLE).any() and (s.instance[s.semantic == TABLE] == 1).all()
    assert (s.instance[s.semantic == WALL] == 0).all()
    # colours come from the frames: wall voxels are wall-coloured
    wall_rgb = s.colors[s.semantic == WALL].astype(int)
    assert np.abs(np.median(wall_rgb, axis=0) - [195, 200, 195]).max() < 12
    # normals: floor voxels point up
    fl = s.semantic == FLOOR
    assert np.median(s.normals[fl, 2]) > 0.9


def test_partial_scenes_are_subsets_on_one_grid(room, seq):
    vs = 0.05
    res = reconstruct_sequence(seq, ReconstructionConfig(voxel_size=vs), None, levels=(0.1, 0.25, 0.5, 1.0))
    assert res.prefix == {0.1: 4, 0.25: 10, 0.5: 20, 1.0: 40}
    sizes = [len(res.partials[lv]) for lv in (0.1, 0.25, 0.5, 1.0)]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1]
    assert res.partials[1.0] is res.complete
    for lv in (0.1, 0.25, 0.5):
        p = res.partials[lv]
        assert is_subset(p.grid, res.complete.grid)
        np.testing.assert_array_equal(p.coords, (p.grid * vs).astype(np.float32))
    # an independent reconstruction of the first 10 frames gives the level-0.25 scene exactly
    rec = TSDFReconstructor(ReconstructionConfig(voxel_size=vs))
    for i in range(10):
        f = seq.frame(i)
        rec.integrate(f.depth, f.color, seq.intrinsic, seq.pose(i))
    q = rec.extract()
    np.testing.assert_array_equal(q.grid, res.partials[0.25].grid)
    np.testing.assert_array_equal(q.tsdf, res.partials[0.25].tsdf)


def test_change_sets_track_the_reconstruction(room, seq):
    cfg = ReconstructionConfig(voxel_size=0.05, color_threshold=3.0, tsdf_threshold=0.1)
    rec = TSDFReconstructor(cfg, _labeler(room, 0.05))
    cache: dict[int, tuple[np.ndarray, float]] = {}
    seen = set()
    for i in range(len(seq)):
        f = seq.frame(i)
        cs = rec.integrate(f.depth, f.color, seq.intrinsic, seq.pose(i))
        assert cs.frame == i
        k = pack_grid(cs.grid)
        assert (np.diff(k) > 0).all()
        new, old = set(pack_grid(cs.new).tolist()), set(pack_grid(cs.changed).tolist())
        assert not (new & seen), "a voxel is new twice"
        assert old <= seen, "a changed voxel was never new"
        seen |= new
        for key, c, t in zip(k, cs.colors, cs.tsdf):
            cache[int(key)] = (c.astype(int), float(t))
        assert len(cs.blocks) > 0
    s = rec.extract()
    assert set(pack_grid(s.grid).tolist()) == seen and rec.num_voxels == len(s)
    # the input cache maintained from change sets stays within the thresholds of the truth
    for key, c, t in zip(pack_grid(s.grid), s.colors.astype(int), s.tsdf):
        cc, ct = cache[int(key)]
        assert np.abs(cc - c).max() <= cfg.color_threshold + 1
        assert abs(ct - t) <= cfg.tsdf_threshold + 1e-6
    # change-set labels equal the final labels
    lab = {int(k): (a, b) for k, a, b in zip(pack_grid(s.grid), s.semantic, s.instance)}
    cs = rec.integrate(seq.frame(0).depth, seq.frame(0).color, seq.intrinsic, seq.pose(0))
    for key, a, b in zip(pack_grid(cs.grid), cs.semantic, cs.instance):
        if int(key) in lab:
            assert lab[int(key)] == (a, b)


def test_repeated_frame_changes_little(room, seq):
    rec = TSDFReconstructor(ReconstructionConfig(voxel_size=0.05, tsdf_threshold=None))
    f = seq.frame(0)
    first = rec.integrate(f.depth, f.color, seq.intrinsic, seq.pose(0))
    again = rec.integrate(f.depth, f.color, seq.intrinsic, seq.pose(0))
    assert first.is_new.all() and len(first) > 100
    # same view again: averaging identical measurements changes no colour, adds few voxels
    assert (~again.is_new).sum() == 0 and again.is_new.sum() < 0.2 * len(first)


def test_determinism(room, seq):
    cfg = ReconstructionConfig(voxel_size=0.05)
    a = reconstruct_sequence(seq, cfg, _labeler(room, 0.05), levels=(0.5,))
    b = reconstruct_sequence(seq, cfg, _labeler(room, 0.05), levels=(0.5,))
    for name, x in a.complete.arrays().items():
        np.testing.assert_array_equal(x, b.complete.arrays()[name], err_msg=name)
    np.testing.assert_array_equal(a.new_counts, b.new_counts)
    np.testing.assert_array_equal(a.partials[0.5].grid, b.partials[0.5].grid)


def test_generated_room_coverage():
    """A room from the room generator (procedural content only) with its own trajectory."""
    from insconv.data.scene import InMemorySequence
    from insconv.data.synth.render import RoomRenderer
    from insconv.data.synth.rooms import generate_room
    from insconv.data.synth.trajectory import generate_trajectory

    room = generate_room(5, "office", use_catalog=False, size=(3.5, 3.0))
    tr = generate_trajectory(room, 50, seed=5, width=128, height=96)
    r = RoomRenderer(room, tr.intrinsic, 128, 96)
    frames = [r.render(p) for p in tr.poses]
    seq = InMemorySequence(tr.intrinsic, tr.poses, frames, 128, 96, name=room.name)
    vs = 0.05
    cfg = ReconstructionConfig(voxel_size=vs)
    lab = MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=2 * vs)
    res = reconstruct_sequence(seq, cfg, lab, levels=(0.3,))
    gt = visible_surface_voxels(room.vertices, room.faces, tr.intrinsic, tr.poses, 128, 96, vs)
    assert grid_coverage(res.complete.grid, gt) >= 0.9
    assert is_subset(res.partials[0.3].grid, res.complete.grid)
    # per-voxel labels agree with the per-pixel labels of the frames that saw them
    f = frames[10]
    pose = tr.poses[10]
    v = f.depth > 0
    vv, uu = np.nonzero(v)
    z = f.depth[v]
    k = tr.intrinsic
    pc = np.stack([(uu - k[0, 2]) * z / k[0, 0], (vv - k[1, 2]) * z / k[1, 1], z], 1)
    pw = pc @ pose[:3, :3].T + pose[:3, 3]
    g = np.round(pw / vs).astype(np.int32)
    idx = np.searchsorted(pack_grid(res.complete.grid), pack_grid(g))
    idx = np.clip(idx, 0, len(res.complete) - 1)
    hit = pack_grid(res.complete.grid)[idx] == pack_grid(g)
    agree = res.complete.semantic[idx[hit]] == f.semantic[v][hit]
    assert hit.mean() > 0.8 and agree.mean() > 0.85


def test_mesh_labeler_faces_vertices_and_tolerance():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    lab = MeshLabeler(v, f, np.array([3, 4]), np.array([7, 8]), tolerance=0.1)
    sem, inst, d = lab(np.array([[0.2, 0.2, 0.05], [0.8, 0.8, -0.05], [0.5, 0.5, 0.5]]))
    np.testing.assert_array_equal(sem, [3, 4, -100])
    np.testing.assert_array_equal(inst, [7, 8, 0])
    np.testing.assert_allclose(d, [0.05, 0.05, 0.5], atol=1e-6)
    labv = MeshLabeler(v, f, np.array([0, 1, 2, 6]), np.array([0, 1, 2, 3]), tolerance=0.1, per_vertex=True)
    sem, inst, _ = labv(np.array([[0.1, 0.1, 0], [0.9, 0.1, 0], [0.9, 0.95, 0]]))
    np.testing.assert_array_equal(sem, [0, 1, 6])
    np.testing.assert_array_equal(inst, [0, 1, 3])
    with pytest.raises(ValueError, match="'semantic'/'instance' must have length 2"):
        MeshLabeler(v, f, np.zeros(4), np.zeros(4), tolerance=0.1)
    with pytest.raises(ValueError, match="'faces' indexes outside"):
        MeshLabeler(v, f + 5, np.zeros(2), np.zeros(2), tolerance=0.1)


def test_visible_surface_voxels_of_a_plane():
    v = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    pose = look_at(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.01, 0.0]))
    k = intrinsic_for(64, 48)
    g = visible_surface_voxels(v, f, k, pose[None], 64, 48, 0.05)
    assert (g[:, 2] == 0).all() and len(g) > 100
    # the footprint matches the field of view at 2 m
    half_w = 2.0 * (64 / 2) / k[0, 0]
    assert abs(np.abs(g[:, 0]).max() * 0.05 - half_w) < 0.1
    np.testing.assert_array_equal(voxelize_points(g * 0.05 + 0.01, 0.05), g)


def test_prefix_lengths():
    assert prefix_lengths(300, (0.1, 0.5, 1.0)) == {0.1: 30, 0.5: 150, 1.0: 300}
    assert prefix_lengths(7, (0.01,)) == {0.01: 1}
    with pytest.raises(ValueError, match="levels"):
        prefix_lengths(10, (1.5,))


def test_bad_input(room):
    k = intrinsic_for(40, 30)
    r = BoxRenderer(room, k, 40, 30)
    pose = look_at(np.array([0.0, 0.0, 1.5]), np.array([1.0, 0.0, 0.5]))
    f = r.render(pose)
    rec = TSDFReconstructor()
    with pytest.raises(ValueError, match="frame 0: field 'depth' size mismatch"):
        rec.integrate(f.depth[:, :20], f.color, k, pose)
    bad = pose.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="seq frame 3: field 'pose' contains non-finite values"):
        rec.integrate(f.depth, f.color, k, bad, where="seq frame 3")
    with pytest.raises(ValueError, match="not a rigid transform"):
        rec.integrate(f.depth, f.color, k, pose * 2)
    with pytest.raises(ValueError, match="'intrinsic'"):
        rec.integrate(f.depth, f.color, np.zeros((3, 3)), pose)
    with pytest.raises(ValueError, match="voxel_size"):
        ReconstructionConfig(voxel_size=0)
    # invalid depth (NaN / 0) is ignored, not integrated
    d = f.depth.copy()
    d[:, :] = np.nan
    assert len(rec.integrate(d, f.color, k, pose)) == 0
    assert len(rec.extract()) == 0
