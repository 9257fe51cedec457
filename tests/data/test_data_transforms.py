"""Group augmentation: one sampled transform, identical on every member."""

import numpy as np
import pytest

from insconv.data.train.transforms import (
    AugmentConfig,
    GroupTransform,
    identity_transform,
    sample_transform,
)


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([0, 0, 0], [4, 3, 2.5], size=(n, 3))


def test_identity_keeps_positions_and_colours():
    t = sample_transform(None, np.random.default_rng(0), _cloud())
    p = _cloud()
    assert np.allclose(t.coords(p), p, atol=1e-6)
    c = np.array([[0, 128, 255]], np.uint8)
    assert np.array_equal(t.colors(c), c.astype(np.float32))
    assert isinstance(identity_transform(), GroupTransform)


def test_same_transform_on_subset_gives_subset_including_elastic():
    cfg = AugmentConfig(elastic=((0.3, 0.05), (1.0, 0.2)))
    pts = _cloud(800)
    t = sample_transform(cfg, np.random.default_rng(3), pts)
    sub = np.random.default_rng(1).choice(len(pts), 200, replace=False)
    full = t.coords(pts)
    part = t.coords(pts[sub])
    assert np.array_equal(full[sub], part)
    assert not np.allclose(full, pts, atol=1e-2)  # it did move the points


def test_rigid_part_preserves_distances_and_normals_follow():
    cfg = AugmentConfig(scale=(1.0, 1.0), flip_x=1.0, translate=0.0)
    pts = _cloud(50)
    t = sample_transform(cfg, np.random.default_rng(5), pts)
    q = t.coords(pts)
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d1 = np.linalg.norm(q[:, None] - q[None], axis=-1)
    assert np.allclose(d0, d1, atol=1e-4)
    assert np.isclose(np.linalg.det(t.rotation), -1.0)  # flipped
    # a surface normal maps like a direction: n' = R n
    n = np.array([[1.0, 0, 0]], np.float32)
    assert np.allclose(t.normals(n), (t.rotation @ n.T).T, atol=1e-6)
    assert np.allclose(q[:, 2] - q[:, 2].min(), pts[:, 2] - pts[:, 2].min(), atol=1e-5)  # z stays up


def test_scale_and_colour_ranges():
    cfg = AugmentConfig(scale=(1.5, 1.5), rotate_z=0, flip_x=0, translate=0.0,
                        brightness=0.5, contrast=0.5, color_gain=0.2)
    pts = _cloud(20)
    t = sample_transform(cfg, np.random.default_rng(0), pts)
    q = t.coords(pts)
    assert np.allclose(np.ptp(q, 0), 1.5 * np.ptp(pts, 0), atol=1e-5)
    c = np.random.default_rng(0).integers(0, 256, (100, 3)).astype(np.uint8)
    j = t.colors(c)
    assert j.min() >= 0 and j.max() <= 255 and not np.allclose(j, c)
    assert np.array_equal(t.colors(c[:10]), j[:10])  # per-point identical across members


def test_sampling_is_deterministic_by_rng():
    cfg = AugmentConfig(elastic=((0.5, 0.1),))
    pts = _cloud(100)
    a = sample_transform(cfg, np.random.default_rng(7), pts).coords(pts)
    b = sample_transform(cfg, np.random.default_rng(7), pts).coords(pts)
    c = sample_transform(cfg, np.random.default_rng(8), pts).coords(pts)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_translation_varies_the_phase_of_coarse_levels():
    # the floor must not always start a 16-voxel cell (a 5-level UNet at 5 cm learns that phase)
    pts = _cloud(30)
    z0 = []
    for seed in range(64):
        t = sample_transform(AugmentConfig(translate=3.2), np.random.default_rng(seed), pts)
        assert np.all((t.offset >= 0) & (t.offset < 3.2))
        z0.append(int(np.floor(t.coords(pts)[:, 2].min() / 0.05)) % 16)
    assert len(set(z0)) >= 12
    still = sample_transform(AugmentConfig(translate=0.0, scale=(1.0, 1.0)), np.random.default_rng(0), pts)
    assert np.array_equal(still.offset, np.zeros(3))


@pytest.mark.parametrize("bad", [dict(translate=-1.0), dict(scale=(0.0, 1.0)), dict(scale=(1.2, 1.1)), dict(flip_x=1.5),
                                 dict(elastic=((0.0, 0.1),)), dict(brightness=-0.1),
                                 dict(rotate_z_step=-90.0)])
def test_bad_config_raises(bad):
    with pytest.raises(ValueError, match="augment"):
        AugmentConfig(**bad)


def test_from_dict():
    assert AugmentConfig.from_dict(None) is None
    assert AugmentConfig.from_dict({"enabled": False, "scale": [1, 2]}) is None
    cfg = AugmentConfig.from_dict({"scale": [0.8, 1.2], "elastic": [[0.2, 0.04]]})
    assert cfg.scale == (0.8, 1.2) and cfg.elastic == ((0.2, 0.04),)


@pytest.mark.parametrize("translate", [0.0, 3.2])
def test_quarter_turns_are_exact_on_the_voxel_grid(translate):
    # voxels on a 5 cm lattice with odd and even extents (the bbox centre falls between voxels)
    v = 0.05
    rng = np.random.default_rng(0)
    grid = np.unique(rng.integers([0, 0, 0], [41, 30, 20], size=(3000, 3)), axis=0)
    pts = grid * v
    cfg = AugmentConfig(rotate_z=180.0, rotate_z_step=90.0, flip_x=0.5, scale=(1.0, 1.0), translate=translate)
    mirrored = set()
    for seed in range(24):
        t = sample_transform(cfg, np.random.default_rng(seed), pts)
        assert set(np.unique(t.rotation)) <= {-1.0, 0.0, 1.0}
        mirrored.add(bool(np.linalg.det(t.rotation) < 0))
        out = np.floor(t.coords(pts).astype(np.float64) / v + 0.5).astype(np.int64)
        # a rigid copy on the grid: voxel differences are the rotated integer differences
        assert np.array_equal(out - out[0], (grid - grid[0]) @ np.rint(t.rotation).astype(np.int64).T)
    assert mirrored == {False, True}


def test_rotation_steps_draw_distinct_headings():
    cfg = AugmentConfig(rotate_z=180.0, rotate_z_step=90.0)
    pts = _cloud(10)
    turns = [round(np.degrees(np.arctan2(t.rotation[1, 0], t.rotation[0, 0]))) % 360
             for t in (sample_transform(cfg, np.random.default_rng(s), pts) for s in range(400))]
    counts = np.bincount(np.asarray(turns) // 90, minlength=4)
    assert counts.min() > 70  # 180 and -180 are one heading, not twice as likely
    still = sample_transform(AugmentConfig(rotate_z=45.0, rotate_z_step=90.0), np.random.default_rng(0), pts)
    assert np.array_equal(np.abs(still.rotation), np.abs(np.diag([1.0, 1.0, 1.0])))
