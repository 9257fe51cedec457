"""ScanNet .sens streams: the reader against the exported frames, preprocessing from .sens, bad files."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from data.roomkit import write_tiny_scan
from data.senskit import sens_only_copy, write_sens

from insconv.data.cache import CacheParams, SceneCache, read_meta
from insconv.data.datasets.scannet import ScanNetDataset, ScanNetFrames, scan_frames
from insconv.data.datasets.scannet_prepare import preprocess_scannet_scan
from insconv.data.datasets.sens import SensFrames


@pytest.fixture
def scan(tmp_path):
    return write_tiny_scan(tmp_path / "exported", n=6)[2]


def test_sens_frames_equal_the_exported_frames(scan, tmp_path):
    sens = SensFrames(write_sens(scan, tmp_path / "s.sens"))
    ref = ScanNetFrames(scan)
    assert len(sens) == len(ref) == 6 and (sens.width, sens.height) == (ref.width, ref.height)
    assert sens.depth_shift == 1000.0 and sens.color_compression == "jpeg" and not sens.has_labels
    np.testing.assert_allclose(sens.intrinsic, ref.intrinsic, rtol=1e-6)
    for i in range(6):
        # the stream holds float32 poses, the export their '%f' text
        np.testing.assert_allclose(sens.pose(i), ref.pose(i), atol=1e-6)
        a, b = sens.frame(i), ref.frame(i)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.color, b.color)
        assert a.semantic is None
    sub = SensFrames(tmp_path / "s.sens", frame_step=2, max_frames=2)
    assert sub.ids == [0, 2] and sub.frame_id(1) == 2
    np.testing.assert_array_equal(sub.frame(1).depth, ref.frame(2).depth)


def test_sens_only_scan_preprocesses_like_its_exported_frames(scan, tmp_path):
    only = sens_only_copy(scan, tmp_path / "sens" / "scans" / scan.name)
    assert isinstance(scan_frames(only), SensFrames) and isinstance(scan_frames(scan), ScanNetFrames)
    params = CacheParams(voxel_size=0.05, levels=(0.5,))
    assert preprocess_scannet_scan(scan, tmp_path / "c_exported", params) == "done"
    assert preprocess_scannet_scan(only, tmp_path / "c_sens", params) == "done"
    a, b = SceneCache(tmp_path / "c_exported"), SceneCache(tmp_path / "c_sens")
    assert a.levels(scan.name) == b.levels(scan.name) == [0.5, 1.0]
    for lv in (0.5, 1.0):  # same voxels; values within the float32-pose / '%f'-pose difference
        pa, pb = a.partial(scan.name, lv), b.partial(scan.name, lv)
        for k, v in pa.arrays().items():
            if np.issubdtype(v.dtype, np.floating):
                np.testing.assert_allclose(pb.arrays()[k], v, atol=1e-3, err_msg=f"{lv} {k}")
            else:
                np.testing.assert_array_equal(pb.arrays()[k], v, err_msg=f"{lv} {k}")
    assert read_meta(tmp_path / "c_sens" / scan.name)["stats"]["frames"] == 6


def test_dataset_frames_read_the_sens_stream(scan, tmp_path):
    only = sens_only_copy(scan, tmp_path / "root" / "scans" / scan.name)
    ds = ScanNetDataset(tmp_path / "root")
    assert isinstance(ds.frames(scan.name), SensFrames)
    (only / f"{scan.name}.sens").unlink()
    with pytest.raises(ValueError, match=r"no frames .*\.sens"):
        ds.frames(scan.name)


def test_an_invalid_pose_is_named_when_read(scan, tmp_path):
    seq = SensFrames(write_sens(scan, tmp_path / "s.sens", bad_pose=3))
    assert seq.ids == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match=r"s\.sens frame 3: field 'pose' contains non-finite"):
        seq.pose(3)


def test_bad_sens_files_name_the_field(scan, tmp_path):
    with pytest.raises(ValueError, match="field 'version' is 3"):
        SensFrames(write_sens(scan, tmp_path / "v3.sens", version=3))
    good = write_sens(scan, tmp_path / "s.sens").read_bytes()
    (tmp_path / "cut.sens").write_bytes(good[: len(good) - 100])
    with pytest.raises(ValueError, match="truncated at frame 5 of 6"):
        SensFrames(tmp_path / "cut.sens")
    (tmp_path / "head.sens").write_bytes(good[:40])
    with pytest.raises(ValueError, match="truncated header"):
        SensFrames(tmp_path / "head.sens")
    with pytest.raises(ValueError, match="missing file"):
        SensFrames(tmp_path / "none.sens")
    # a corrupt depth stream is reported when its frame is read
    seq = SensFrames(tmp_path / "s.sens")
    start, cb, db = seq._offsets[2]
    broken = bytearray(good)
    broken[start + cb : start + cb + 8] = b"\x00" * 8
    (tmp_path / "z.sens").write_bytes(bytes(broken))
    with pytest.raises(ValueError, match="frame 2: field 'depth' is not zlib data"):
        SensFrames(tmp_path / "z.sens").frame(2)
    # an unknown compression type
    head = bytearray(good)
    name_len = struct.unpack_from("<Q", good, 4)[0]
    struct.pack_into("<i", head, 12 + name_len + 4 * 64 + 4, 2)  # depth compression 2 (occi)
    (tmp_path / "occi.sens").write_bytes(bytes(head))
    with pytest.raises(ValueError, match="field 'depth compression' is 2"):
        SensFrames(tmp_path / "occi.sens")


def test_a_scan_without_frames_warns_and_caches_the_mesh_only(scan, tmp_path):
    only = sens_only_copy(scan, tmp_path / "m" / "scans" / scan.name)
    (only / f"{scan.name}.sens").unlink()
    with pytest.warns(UserWarning, match=r"no frames \(no pose/ folder, no scene0000_00\.sens\): mesh-only"):
        assert preprocess_scannet_scan(only, tmp_path / "c", CacheParams(voxel_size=0.05, levels=(0.5,))) == "done"
    assert SceneCache(tmp_path / "c").levels(scan.name) == []  # no reconstruction levels
