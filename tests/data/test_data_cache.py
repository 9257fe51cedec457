"""Preprocessed cache: layout, round trip, version stamp / staleness, batch runs with failures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from data.roomkit import write_tiny_scan

from insconv.data.cache import (
    CACHE_VERSION,
    FAR_FROM_MESH_WARN,
    CacheParams,
    SceneCache,
    dataset_statistics,
    is_fresh,
    level_tag,
    read_meta,
    run_batch,
    statistics_table,
)
from insconv.data.datasets.scannet import read_scannet_mesh, scan_files
from insconv.data.datasets.scannet_prepare import preprocess_scannet, preprocess_scannet_scan
from insconv.sparse.coords import pack_grid

PARAMS = CacheParams(voxel_size=0.05, levels=(0.25, 0.5))


@pytest.fixture
def built(tmp_path):
    room, seq, d = write_tiny_scan(tmp_path, n=12)
    out = tmp_path / "cache"
    assert preprocess_scannet_scan(d, out, PARAMS) == "done"
    return tmp_path, d, out


def test_layout_and_roundtrip(built):
    root, scan, out = built
    folder = out / scan.name
    for f in ("coord", "color", "normal", "segment20", "instance"):
        assert (folder / f"{f}.npy").is_file()
    assert np.load(folder / "segment20.npy").dtype == np.int16
    cache = SceneCache(out)
    assert cache.names() == [scan.name]
    assert cache.levels(scan.name) == [0.25, 0.5, 1.0]
    mesh = read_scannet_mesh(scan).to_scene()
    s = cache.scene(scan.name)
    for k, v in mesh.arrays().items():
        np.testing.assert_array_equal(s.arrays()[k], v, err_msg=k)
        assert s.arrays()[k].dtype == v.dtype
    meta = read_meta(folder)
    assert meta["version"] == CACHE_VERSION and meta["stats"]["frames"] == 12
    assert meta["stats"]["prefix"] == {"0.250": 3, "0.500": 6, "1.000": 12}
    full = cache.complete(scan.name)
    assert full.voxel_size == 0.05 and full.tsdf is not None and full.normals is not None
    assert (full.semantic >= 0).mean() > 0.95  # labels transferred from the scan mesh
    # first_frame reproduces every partial scene's voxel set
    first = cache.first_frame(scan.name)
    assert first.shape == (len(full),) and first.min() == 0 and first.max() <= 11
    for lv, n in ((0.25, 3), (0.5, 6)):
        p = cache.partial(scan.name, lv)
        np.testing.assert_array_equal(pack_grid(p.grid), pack_grid(full.grid[first < n]))
    fs = cache.frame_stats(scan.name)
    assert fs["new"].sum() == len(full) and fs["new"].shape == (12,)


def test_stale_cache_is_rebuilt(built):
    _, scan, out = built
    folder = out / scan.name
    assert is_fresh(folder, PARAMS)
    assert preprocess_scannet_scan(scan, out, PARAMS) == "skipped"
    other = CacheParams(voxel_size=0.04, levels=(0.25, 0.5))
    assert not is_fresh(folder, other)
    assert preprocess_scannet_scan(scan, out, other) == "done"
    assert read_meta(folder)["params"]["voxel_size"] == 0.04
    meta = read_meta(folder)
    meta["version"] = CACHE_VERSION - 1
    (folder / "meta.json").write_text(json.dumps(meta))
    assert not is_fresh(folder, other) and SceneCache(out).names() == []
    assert preprocess_scannet_scan(scan, out, other) == "done"
    (folder / "meta.json").write_text("{not json")
    assert not is_fresh(folder, other)
    with pytest.raises(ValueError, match="meta.json: invalid JSON"):
        read_meta(folder)


def test_corrupt_npy_names_file(built):
    _, scan, out = built
    p = out / scan.name / "recon" / level_tag(0.5) / "tsdf.npy"
    p.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match=r"0\.500/tsdf\.npy: corrupt \.npy"):
        SceneCache(out).partial(scan.name, 0.5)
    with pytest.raises(ValueError, match="missing level 0.75"):
        SceneCache(out).partial(scan.name, 0.75)


def test_batch_preprocessing_continues_and_reports(tmp_path):
    for i in range(3):
        write_tiny_scan(tmp_path, f"scene000{i}_00", seed=i, n=4)
    bad = scan_files(tmp_path / "scans" / "scene0001_00")["mesh"]
    bad.write_bytes(bad.read_bytes()[:300])
    out = tmp_path / "cache"
    rep = preprocess_scannet(tmp_path, out, PARAMS, workers=1, progress=False)
    assert rep.done == ["scene0000_00", "scene0002_00"]
    assert list(rep.failed) == ["scene0001_00"]
    assert "scene0001_00_vh_clean_2.ply" in rep.failed["scene0001_00"] and "truncated" in rep.failed["scene0001_00"]
    assert "1 failed" in rep.summary() and not rep.ok
    rep2 = preprocess_scannet(tmp_path, out, PARAMS, workers=1, progress=False)
    assert rep2.skipped == ["scene0000_00", "scene0002_00"] and list(rep2.failed) == ["scene0001_00"]


def test_batch_with_worker_processes(tmp_path):
    for i in range(2):
        write_tiny_scan(tmp_path, f"scene000{i}_00", seed=i, n=3)
    names = ["scene0000_00", "scene0001_00", "scene0009_00"]
    rep = preprocess_scannet(tmp_path, tmp_path / "cache", PARAMS, names=names, workers=2, progress=False)
    assert rep.done == ["scene0000_00", "scene0001_00"]
    assert "scene0009_00: missing scan folder" in rep.failed["scene0009_00"]
    assert SceneCache(tmp_path / "cache").names() == ["scene0000_00", "scene0001_00"]


def test_run_batch_records_outcomes():
    def fn(name):
        if name == "b":
            raise ValueError("b.ply: field 'x' broken")
        if name == "c":
            raise KeyError("boom")
        return "skipped" if name == "d" else "done"

    rep = run_batch(fn, ["a", "b", "c", "d"], workers=1, progress=False)
    assert rep.done == ["a"] and rep.skipped == ["d"]
    assert rep.failed["b"] == "ValueError: b.ply: field 'x' broken"
    assert rep.failed["c"].startswith("KeyError: 'boom'") and "Traceback" not in rep.failed["b"]


def test_statistics_table(built):
    _, scan, out = built
    st = dataset_statistics(out)
    assert [r["name"] for r in st["scenes"]] == [scan.name]
    r = st["scenes"][0]
    full = SceneCache(out).complete(scan.name)
    assert r["voxels"] == len(full) and r["frames"] == 12
    assert st["class_voxels"].sum() + st["ignored"] == len(full)
    md = statistics_table(st)
    assert scan.name in md and "| wall |" in md and f"| {len(full)} |" in md


def test_cache_params_validation():
    with pytest.raises(ValueError, match="levels"):
        CacheParams(levels=(0.0,))
    with pytest.raises(ValueError, match="recon"):
        CacheParams(recon={"no_such_field": 1})
    assert CacheParams(levels=(0.5,)).levels == (0.5, 1.0)


def test_bad_frames_are_skipped_named_and_counted(tmp_path):
    """Preprocessing follows the online run's rule: a frame it cannot use is skipped with a
    warning naming it (and its file), counted in meta.json, and the scene is still cached."""
    from PIL import Image

    from insconv.data.scene import SkippedFrameWarning

    _, _, scan = write_tiny_scan(tmp_path, n=12)
    (scan / "pose" / "2.txt").write_text("-inf -inf -inf -inf\n" * 4)  # as real ScanNet has
    (scan / "depth" / "4.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    Image.fromarray(np.zeros((60, 80), np.uint16)).save(scan / "depth" / "6.png")  # no valid depth
    (scan / "pose" / "8.txt").unlink()
    params = CacheParams(voxel_size=0.05, levels=(0.5,), frame_step=2)
    with pytest.warns(SkippedFrameWarning) as rec:
        assert preprocess_scannet_scan(scan, tmp_path / "cache", params) == "done"
    msgs = " | ".join(str(w.message) for w in rec)
    for i, fid, why in ((1, 2, "non-finite"), (2, 4, "not a readable image"), (3, 6, "no valid depth"),
                        (4, 8, "8.txt: missing file")):  # fmt: skip
        assert f"scene0000_00 frame {i} (file {fid})" in msgs and why in msgs
    meta = read_meta(tmp_path / "cache" / scan.name)
    assert [(s["frame"], s["file"]) for s in meta["stats"]["skipped_frames"]] == [(1, 2), (2, 4), (3, 6), (4, 8)]
    assert meta["stats"]["frames"] == 6  # the sequence's frames, skipped ones included
    cache = SceneCache(tmp_path / "cache")
    full, first = cache.complete(scan.name), cache.first_frame(scan.name)
    assert set(np.unique(first)) <= {0, 5}  # only the integrated frames add voxels
    np.testing.assert_array_equal(pack_grid(cache.partial(scan.name, 0.5).grid), pack_grid(full.grid[first < 3]))


def test_a_reconstruction_off_the_mesh_warns(tmp_path, built):
    from PIL import Image

    _, scan, out = built
    assert read_meta(out / scan.name)["stats"]["far_from_mesh"] < 0.03
    for p in (scan / "depth").glob("*.png"):  # a depth scale 18 % off
        d = np.array(Image.open(p)).astype(np.float64)
        Image.fromarray(np.clip(d * 1.18, 0, 65535).astype(np.uint16)).save(p)
    with pytest.warns(UserWarning, match=r"scene0000_00: [0-9.]+ % of the reconstructed voxels lie more than .* "
                                         r"check the depth scale"):  # fmt: skip
        preprocess_scannet_scan(scan, tmp_path / "off", PARAMS)
    assert read_meta(tmp_path / "off" / scan.name)["stats"]["far_from_mesh"] > FAR_FROM_MESH_WARN
