"""Synthetic data set end to end: layout, round trip through the ScanNet reader, resume,
determinism, failure reporting, empty catalog, the embedded default builder."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from insconv.data.cache import SceneCache
from insconv.data.datasets.scannet import (
    ScanNetDataset,
    ScanNetFrames,
    read_scannet_mesh,
    scan_files,
)
from insconv.data.recon.tsdf import is_subset
from insconv.data.synth.build import (
    SCAN_STAMP,
    build_dataset,
    dataset_complete,
    ensure_default_dataset,
    tiny_config,
)


def _room_and_renderer(cfg, seed, room_type):
    from insconv.data.synth.render import RoomRenderer, SensorNoise
    from insconv.data.synth.rooms import generate_room
    from insconv.data.synth.trajectory import generate_trajectory

    room = generate_room(seed, room_type, None, size=cfg.room_size, max_objects=cfg.max_objects, use_catalog=False)
    tr = generate_trajectory(room, cfg.frames, seed=seed, width=cfg.width, height=cfg.height)
    r = RoomRenderer(room, tr.intrinsic, cfg.width, cfg.height, noise=SensorNoise() if cfg.noise else None, seed=seed)
    return room, tr, r


def test_build_and_read_back(tmp_path):
    cfg = tiny_config(num_train=1, num_val=1, mesh_max_edge=None)
    rep = build_dataset(tmp_path, cfg, workers=1, progress=False)
    assert rep.ok and rep.done == ["scene0000_00", "scene0001_00"]
    notice = (tmp_path / "NOTICE").read_text()
    for s in ("Sweet Home 3D", "sweethome3d-furniture", "CC-BY-3.0", "CC0", "KatorLegaz", "BlendSwap"):
        assert s in notice
    assert ScanNetDataset(tmp_path, "train").names == ["scene0000_00"]
    assert ScanNetDataset(tmp_path, "val").names == ["scene0001_00"]
    info = json.loads((tmp_path / "dataset.json").read_text())
    assert info["complete"] and info["config"]["frames"] == cfg.frames
    # the ScanNet reader returns exactly the generated room and frames
    name, seed, room_type, _ = cfg.plan()[1]
    room, tr, r = _room_and_renderer(cfg, seed, room_type)
    m = read_scannet_mesh(tmp_path / "scans" / name)
    np.testing.assert_array_equal(m.vertices[m.faces], room.vertices[room.faces])
    np.testing.assert_array_equal(m.semantic[m.faces[:, 0]], room.face_semantic)
    np.testing.assert_array_equal(m.instance[m.faces[:, 0]], room.face_instance)
    np.testing.assert_array_equal(m.colors[m.faces[:, 0]], room.face_colors)
    fr = ScanNetFrames(tmp_path / "scans" / name)
    assert len(fr) == cfg.frames and (fr.width, fr.height) == (cfg.width, cfg.height)
    np.testing.assert_allclose(fr.intrinsic, tr.intrinsic, atol=1e-6)
    for i in (0, cfg.frames - 1):
        f = r.render(tr.poses[i], index=i)
        g = fr.frame(i)
        np.testing.assert_allclose(fr.pose(i), tr.poses[i], atol=2e-6)
        assert np.abs(g.depth - f.depth).max() <= 0.0005 + 1e-6
        np.testing.assert_array_equal(g.semantic, f.semantic)
        np.testing.assert_array_equal(g.instance, f.instance)
    # the cache: mesh points and reconstructions, partial subset of complete
    c = SceneCache(tmp_path / "cache")
    assert c.names() == ["scene0000_00", "scene0001_00"]
    full, half = c.complete(name), c.partial(name, 0.5)
    assert is_subset(half.grid, full.grid) and len(half) < len(full)
    assert (full.semantic >= 0).mean() > 0.9


def test_subdivided_scan_mesh_is_dense(tmp_path):
    cfg = tiny_config(num_train=1, num_val=0, mesh_max_edge=0.2)
    build_dataset(tmp_path, cfg, workers=1, progress=False)
    m = read_scannet_mesh(tmp_path / "scans" / "scene0000_00")
    tri = m.vertices[m.faces]
    assert np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max() <= 0.2 + 1e-5
    assert len(SceneCache(tmp_path / "cache").scene("scene0000_00")) == len(m.vertices)


def test_resume_and_staleness(tmp_path):
    cfg = tiny_config()
    assert build_dataset(tmp_path, cfg, workers=1, progress=False).done == [n for n, *_ in cfg.plan()]
    rep = build_dataset(tmp_path, cfg, workers=1, progress=False)
    assert rep.done == [] and len(rep.skipped) == 3
    # a lost cache folder is rebuilt from the existing scan, without re-rendering
    depth0 = tmp_path / "scans" / "scene0001_00" / "depth" / "0.png"
    mtime = depth0.stat().st_mtime_ns
    import shutil

    shutil.rmtree(tmp_path / "cache" / "scene0001_00")
    rep = build_dataset(tmp_path, cfg, workers=1, progress=False)
    assert rep.done == ["scene0001_00"] and depth0.stat().st_mtime_ns == mtime
    # a scan without a valid stamp (interrupted while rendering) is regenerated
    (tmp_path / "scans" / "scene0002_00" / SCAN_STAMP).unlink()
    rep = build_dataset(tmp_path, cfg, workers=1, progress=False)
    assert rep.done == ["scene0002_00"]
    # new cache parameters: caches rebuilt, scans kept
    cfg2 = tiny_config(voxel_size=0.04)
    rep = build_dataset(tmp_path, cfg2, workers=1, progress=False)
    assert len(rep.done) == 3 and depth0.stat().st_mtime_ns == mtime
    assert SceneCache(tmp_path / "cache").meta("scene0000_00")["params"]["voxel_size"] == 0.04


def test_determinism_by_seed(tmp_path):
    cfg = tiny_config(num_train=1, num_val=0)
    build_dataset(tmp_path / "a", cfg, workers=1, progress=False)
    build_dataset(tmp_path / "b", cfg, workers=1, progress=False)
    build_dataset(tmp_path / "c", tiny_config(num_train=1, num_val=0, seed=5), workers=1, progress=False)
    fa, fb, fc = (scan_files(tmp_path / x / "scans" / "scene0000_00") for x in "abc")
    for k in ("mesh", "labels", "segs", "aggregation"):
        assert fa[k].read_bytes() == fb[k].read_bytes(), k
    assert fa["mesh"].read_bytes() != fc["mesh"].read_bytes()
    for sub in ("depth/3.png", "color/3.jpg", "pose/3.txt", "label-filt/3.png"):
        assert ((tmp_path / "a/scans/scene0000_00" / sub).read_bytes() ==
                (tmp_path / "b/scans/scene0000_00" / sub).read_bytes())
    ca, cb = SceneCache(tmp_path / "a" / "cache"), SceneCache(tmp_path / "b" / "cache")
    for lv in (0.5, 1.0):
        for k, v in ca.partial("scene0000_00", lv).arrays().items():
            np.testing.assert_array_equal(v, cb.partial("scene0000_00", lv).arrays()[k], err_msg=k)


def test_failing_scene_is_reported_and_skipped(tmp_path, monkeypatch):
    import insconv.data.synth.build as synthetic  # where the generator is called

    real = synthetic.generate_room

    def flaky(seed, *a, **kw):
        if seed == 1:
            raise ValueError("room 1: field 'plan' is degenerate")
        return real(seed, *a, **kw)

    monkeypatch.setattr(synthetic, "generate_room", flaky)
    rep = build_dataset(tmp_path, tiny_config(), workers=1, progress=False)
    assert rep.done == ["scene0000_00", "scene0002_00"]
    assert rep.failed == {"scene0001_00": "ValueError: room 1: field 'plan' is degenerate"}
    assert "FAILED scene0001_00" in rep.summary()
    assert not json.loads((tmp_path / "dataset.json").read_text())["complete"]
    assert not dataset_complete(tmp_path, tiny_config())
    monkeypatch.setattr(synthetic, "generate_room", real)
    rep = build_dataset(tmp_path, tiny_config(), workers=1, progress=False)
    assert rep.done == ["scene0001_00"] and rep.ok and dataset_complete(tmp_path, tiny_config())


def test_empty_catalog(tmp_path):
    cat = tmp_path / "empty.sh3f"
    with zipfile.ZipFile(cat, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties", "# no items\n")
    cfg = tiny_config(use_catalog=True, catalog_paths=(str(cat),))
    with pytest.raises(ValueError, match=r"empty\.sh3f.*empty furniture catalog"):
        build_dataset(tmp_path / "out", cfg, workers=1, progress=False)
    assert not (tmp_path / "out" / "scans").exists()


def test_config_validation():
    with pytest.raises(ValueError, match="room_types"):
        tiny_config(room_types=("castle",))
    with pytest.raises(ValueError, match="frames"):
        tiny_config(frames=1)
    with pytest.raises(ValueError, match="'extra_train' must be >= 0"):
        tiny_config(extra_train=-1)
    with pytest.raises(ValueError, match="levels"):
        tiny_config(levels=(2.0,))


def test_ensure_default_dataset_builds_once(tmp_path):
    cfg = tiny_config(num_train=1, num_val=1)
    root = ensure_default_dataset(tmp_path, cfg, workers=1, progress=False)
    assert dataset_complete(root, cfg)
    meta = root / "cache" / "scene0000_00" / "meta.json"
    t = meta.stat().st_mtime_ns
    assert ensure_default_dataset(tmp_path, cfg, workers=1, progress=False) == root
    assert meta.stat().st_mtime_ns == t
    assert not dataset_complete(root, tiny_config(num_train=1, num_val=1, frames=20))


def test_extra_training_rooms_extend_a_set_in_place(tmp_path):
    small = tiny_config(num_train=1, num_val=1)
    build_dataset(tmp_path, small, workers=1, progress=False)
    val_mesh = scan_files(tmp_path / "scans" / "scene0001_00")["mesh"].read_bytes()
    more = tiny_config(num_train=1, num_val=1, extra_train=1)
    assert [(n, s) for n, _, _, s in more.plan()] == [
        ("scene0000_00", "train"), ("scene0001_00", "val"), ("scene0002_00", "train")]
    rep = build_dataset(tmp_path, more, workers=1, progress=False)
    assert rep.done == ["scene0002_00"] and len(rep.skipped) == 2  # the smaller set's rooms kept
    assert scan_files(tmp_path / "scans" / "scene0001_00")["mesh"].read_bytes() == val_mesh
    splits = {s: (tmp_path / f"scannetv2_{s}.txt").read_text().split() for s in ("train", "val")}
    assert splits == {"train": ["scene0000_00", "scene0002_00"], "val": ["scene0001_00"]}
    assert dataset_complete(tmp_path, more) and not dataset_complete(tmp_path, small)


def test_set_built_before_a_new_config_field_stays_complete(tmp_path):
    cfg = tiny_config(num_train=1, num_val=0)
    build_dataset(tmp_path, cfg, workers=1, progress=False)
    info = json.loads((tmp_path / "dataset.json").read_text())
    del info["config"]["extra_train"]  # as written before the field existed
    (tmp_path / "dataset.json").write_text(json.dumps(info))
    assert dataset_complete(tmp_path, cfg)
    assert not dataset_complete(tmp_path, tiny_config(num_train=1, num_val=0, extra_train=1))


@pytest.mark.slow
def test_parallel_workers(tmp_path):
    cfg = tiny_config(num_train=2, num_val=1)
    rep = build_dataset(tmp_path / "p", cfg, workers=2, progress=False)
    assert rep.ok and len(rep.done) == 3
    build_dataset(tmp_path / "s", cfg, workers=1, progress=False)
    for n, *_ in cfg.plan():
        a = SceneCache(tmp_path / "p" / "cache").complete(n)
        b = SceneCache(tmp_path / "s" / "cache").complete(n)
        np.testing.assert_array_equal(a.grid, b.grid)
        np.testing.assert_array_equal(a.colors, b.colors)
