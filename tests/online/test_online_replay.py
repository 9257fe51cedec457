"""Recorded change sets: a replay gives the live run's results; the file round-trips and names
what is wrong with a bad one; replaying needs no open3d."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from online.onlinekit import tiny_clusterer, tiny_input, tiny_model, tiny_recon

from insconv.data.recon.tsdf import TSDFReconstructor
from insconv.online.pipeline import OnlinePipeline, PipelineConfig
from insconv.online.replay import Recording, load_recording, record_frames, replay, save_recording
from insconv.online.sources import IncrementalNetwork, PlainNetwork, incremental_from_model

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq():
    return tiny_input(n=6)


def _pipeline(method: str = "ins_np", uncertainty: bool = True) -> OnlinePipeline:
    model = tiny_model()
    net = IncrementalNetwork(incremental_from_model(model, method), reference=PlainNetwork(model))
    cfg = PipelineConfig(method=method, uncertainty=uncertainty, coarse_from=None, refresh_every=4)
    return OnlinePipeline(cfg, net, tiny_recon(), clusterer=tiny_clusterer())


def _frames(seq):
    for i in range(len(seq.frames)):
        fr = seq.frames.frame(i)
        yield fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i)


def _recording(seq, tmp_path) -> Path:
    frames = record_frames(TSDFReconstructor(tiny_recon(), seq.labeler), _frames(seq))
    return save_recording(tmp_path / "rec.npz", Recording(frames, tiny_recon().voxel_size, {"room": "tiny"}))


def test_replay_gives_the_live_run_results(seq, tmp_path):
    live = _pipeline()
    live.labeler = seq.labeler
    live_recs = [live.process(d, c, k, p, i) for i, (d, c, k, p) in enumerate(_frames(seq))]
    rec = load_recording(_recording(seq, tmp_path))
    assert rec.meta == {"room": "tiny"} and len(rec.frames) == len(live_recs)
    replayed = _pipeline()
    recs = replay(replayed, rec.frames)
    assert [(r.num_voxels, r.num_new, r.num_input, r.num_updated, r.refreshed) for r in recs] == \
        [(r.num_voxels, r.num_new, r.num_input, r.num_updated, r.refreshed) for r in live_recs]  # fmt: skip
    a, b = live.predictions(), replayed.predictions()
    for field in ("grid", "semantic", "instance", "gt_semantic", "gt_instance"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    np.testing.assert_array_equal(live.uncertainty, replayed.uncertainty)
    assert replayed.tsdf_nbytes() == 0  # no TSDF volume was made
    assert {"tsdf", "network", "clustering"} <= set(recs[-1].timings)


def test_recording_round_trips_every_field(seq, tmp_path):
    frames = record_frames(TSDFReconstructor(tiny_recon(), seq.labeler), _frames(seq))
    back = load_recording(save_recording(tmp_path / "r.npz", Recording(frames, 0.1, {})))
    for f, g in zip(frames, back.frames):
        for name in ("grid", "colors", "tsdf", "weight", "semantic", "instance", "is_new", "blocks"):
            np.testing.assert_array_equal(getattr(f.changes, name), getattr(g.changes, name), err_msg=name)
        assert g.changes.frame == f.changes.frame and g.image_hw == f.image_hw == (60, 80)
        np.testing.assert_array_equal(g.pose, f.pose)
        np.testing.assert_array_equal(g.intrinsic, f.intrinsic)


def test_a_bad_recording_names_the_file_and_field(seq, tmp_path):
    good = np.load(_recording(seq, tmp_path))
    arrays = {k: good[k] for k in good.files}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{k: v for k, v in arrays.items() if k != "tsdf"})
    with pytest.raises(ValueError, match=r"bad\.npz: field 'tsdf' is missing"):
        load_recording(bad)
    np.savez(bad, **{**arrays, "meta": np.array('{"format": 99, "voxel_size": 0.1}')})
    with pytest.raises(ValueError, match=r"field 'meta.format' is 99, expected 1"):
        load_recording(bad)
    np.savez(bad, **{**arrays, "voxel_offsets": arrays["voxel_offsets"][:-1]})
    with pytest.raises(ValueError, match="voxel_offsets"):
        load_recording(bad)
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(ValueError, match=r"text\.npz: not a change-set recording"):
        load_recording(tmp_path / "text.npz")


def test_replay_runs_without_open3d(seq, tmp_path):
    """As on the GPU machine: open3d cannot be imported, the replay still runs."""
    path = _recording(seq, tmp_path)
    code = f"""
import sys, importlib.abc, importlib.machinery
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] == "open3d":
            raise ModuleNotFoundError("open3d is blocked")
sys.meta_path.insert(0, Block())
sys.path.insert(0, {str(REPO)!r})
from insconv.data.recon.tsdf import ReconstructionConfig
from insconv.models import InsConvNet
from insconv.online.clustering import InstanceClusterer
from insconv.online.pipeline import OnlinePipeline, PipelineConfig
from insconv.online.replay import load_recording, replay
from insconv.online.sources import IncrementalNetwork, PlainNetwork, incremental_from_model
m = InsConvNet(in_channels=3, m=4, levels=3, reps=1, embed_dim=4)
net = IncrementalNetwork(incremental_from_model(m, "ins_np"), reference=PlainNetwork(m))
pipe = OnlinePipeline(PipelineConfig(method="ins_np", uncertainty=True), net, ReconstructionConfig(voxel_size=0.1),
                      clusterer=InstanceClusterer(min_size=3))
recs = replay(pipe, load_recording({str(path)!r}).frames)
assert "open3d" not in sys.modules
print("replayed", len(recs), len(pipe.scene))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.startswith("replayed 6 ")
