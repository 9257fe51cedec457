"""The online pipeline with the image2d input: every frame's 2D probabilities join the voxels'
aggregates, moved voxels enter the change set, the incremental network stays exact."""

import numpy as np
import pytest
import torch
from online.onlinekit import tiny_clusterer, tiny_input, tiny_recon

from insconv.data.recon.tsdf import TSDFReconstructor
from insconv.data.scene import IMAGE2D_CHANNELS
from insconv.image import ViewAggregate, backproject_pixels
from insconv.image.scene_features import ImageFeatures
from insconv.image.sparse_network import IMAGE_NETWORKS
from insconv.models import InsConvNet
from insconv.online.pipeline import OnlinePipeline, PipelineConfig
from insconv.online.sources import IncrementalNetwork, PlainNetwork, incremental_from_model
from insconv.sparse.coords import pack_grid

FEATURES = ("color", "image2d")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq():
    return tiny_input(n=8)


def _image_features(kind: str = "dense") -> ImageFeatures:
    torch.manual_seed(3)
    net = IMAGE_NETWORKS[kind](width=4, depth=2)
    with torch.no_grad():  # non-trivial BatchNorm statistics
        images = torch.rand(2, 3, 60, 80)
        net.train()(images) if kind == "dense" else net.train().image_logits(images, torch.rand(2, 60, 80) < 0.5)
    return ImageFeatures(net, "test")


def _pipeline(method: str, threshold: float, pixels: str = "all", kind: str = "dense") -> OnlinePipeline:
    torch.manual_seed(0)
    model = InsConvNet(in_channels=3 + IMAGE2D_CHANNELS, m=4, levels=3, reps=1, embed_dim=4)
    plain = PlainNetwork(model)
    net = plain if method == "full" else IncrementalNetwork(incremental_from_model(model, method), reference=plain)
    cfg = PipelineConfig(method=method, uncertainty=False, coarse_from=None, image2d_threshold=threshold,
                         refresh_every=0, image2d_pixels=pixels)  # fmt: skip
    return OnlinePipeline(cfg, net, tiny_recon(), clusterer=tiny_clusterer(), feature_names=FEATURES,
                          image2d=_image_features(kind))  # fmt: skip


def _run(pipe, seq):
    pipe.labeler = seq.labeler
    pipe.reset()
    recs = []
    for i in range(len(seq.frames)):
        fr = seq.frames.frame(i)
        recs.append(pipe.process(fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i), i))
    return recs


def _aggregate(seq, feats: ImageFeatures, new_only: bool = False) -> ViewAggregate:
    """The dense 2D run's probabilities of every frame's pixels (``new_only``: of the pixels whose
    voxel the frame's TSDF change set holds) aggregated directly."""
    agg = ViewAggregate(feats.net.num_classes)
    recon = TSDFReconstructor(tiny_recon())
    for i in range(len(seq.frames)):
        fr = seq.frames.frame(i)
        pix, grid = backproject_pixels(fr.depth, seq.frames.intrinsic, seq.frames.pose(i), tiny_recon().voxel_size)
        cs = recon.integrate(fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i))
        if new_only:
            keep = torch.from_numpy(np.isin(pack_grid(grid.numpy()), pack_grid(cs.grid)))
            pix, grid = pix[keep], grid[keep]
            values = feats.probabilities_at(fr.color, pix)  # the sparse form: of this pixel set
        else:
            p = feats.probabilities([fr.color])[0]
            values = p.reshape(p.shape[0], -1)[:, pix].T
        agg.add(grid, values)
    return agg


def _assert_a_full_forward(pipe: OnlinePipeline) -> None:
    """The incremental network's outputs equal a full forward of the scene's current features."""
    est = pipe.network.estimate()
    full, order = pipe.reference.forward(pipe.scene.coords(), pipe.scene.features())
    pos = torch.empty_like(order)
    pos[order] = torch.arange(order.numel())
    assert torch.allclose(est.logits, full.logits[pos[pipe.scene.rows_of_coords(est.coords)]], atol=1e-4)


def test_with_threshold_zero_every_voxel_holds_its_final_aggregate(seq):
    pipe = _pipeline("full", threshold=0.0)
    recs = _run(pipe, seq)
    want = _aggregate(seq, pipe.image2d).query(torch.from_numpy(pipe.scene.grid)).numpy()
    np.testing.assert_allclose(pipe.scene.image2d, want, atol=1e-5)
    assert (pipe.scene.image2d[:, -1] > 0).mean() > 0.8 and all("image2d" in r.timings for r in recs)


def test_moved_aggregates_enter_the_change_set_and_exact_stays_a_full_forward(seq):
    lazy, eager = _pipeline("exact", threshold=0.2), _pipeline("exact", threshold=0.0)
    lazy_recs, eager_recs = _run(lazy, seq), _run(eager, seq)
    tsdf_only = [r.num_changed for r in _run(_pipeline("exact", threshold=2.0), seq)]  # nothing moves by 2
    assert sum(r.num_changed for r in eager_recs) > sum(r.num_changed for r in lazy_recs) >= sum(tsdf_only)
    final = _aggregate(seq, lazy.image2d).query(torch.from_numpy(lazy.scene.grid)).numpy()
    c = IMAGE2D_CHANNELS // 2
    assert np.abs(lazy.scene.image2d[:, :c] - final[:, :c]).max() <= 0.2 + 1e-6  # stale by at most the threshold
    _assert_a_full_forward(eager)


def test_new_pixels_only_aggregate_the_pixels_of_new_and_changed_voxels(seq):
    """image2d_pixels=new: the 2D network serves only the pixels whose voxel the frame's change set
    holds, with the dense run's outputs there; the incremental network stays exact."""
    pipe = _pipeline("exact", threshold=0.0, pixels="new")
    recs = _run(pipe, seq)
    want = _aggregate(seq, pipe.image2d, new_only=True).query(torch.from_numpy(pipe.scene.grid)).numpy()
    np.testing.assert_allclose(pipe.scene.image2d, want, atol=1e-5)
    h, w = seq.frames.frame(0).depth.shape
    assert 0 < recs[0].image2d_pixels <= h * w and max(r.image2d_pixels for r in recs[1:]) < h * w
    assert all(r.image2d_pixels == h * w for r in _run(_pipeline("exact", threshold=0.0), seq))
    _assert_a_full_forward(pipe)
    with pytest.raises(ValueError, match="image2d_pixels must be one of"):
        PipelineConfig(image2d_pixels="some")


def test_the_sparse_form_serves_the_new_pixels_as_one_set(seq):
    """SCN's sparse form online: each frame's new pixels go through the sparse 2D network as one set."""
    pipe = _pipeline("exact", threshold=0.0, pixels="new", kind="sparse")
    _run(pipe, seq)
    want = _aggregate(seq, pipe.image2d, new_only=True).query(torch.from_numpy(pipe.scene.grid)).numpy()
    np.testing.assert_allclose(pipe.scene.image2d, want, atol=1e-5)
    _assert_a_full_forward(pipe)


def test_the_input_and_the_network_come_together(seq):
    model = InsConvNet(in_channels=3, m=4, levels=2, reps=1, embed_dim=4)
    with pytest.raises(ValueError, match="'image2d' input needs the 2D network"):
        OnlinePipeline(PipelineConfig(method="full"), PlainNetwork(model), tiny_recon(), feature_names=FEATURES)
    with pytest.raises(ValueError, match="'image2d' input needs the 2D network"):
        OnlinePipeline(PipelineConfig(method="full"), PlainNetwork(model), tiny_recon(), image2d=_image_features())
    pipe = _pipeline("full", 0.05)
    pipe.reset()
    cs = pipe.recon.integrate(seq.frames.frame(0).depth, seq.frames.frame(0).color, seq.frames.intrinsic,
                              seq.frames.pose(0))  # fmt: skip
    with pytest.raises(ValueError, match="needs each frame's image: run process"):
        pipe.process_changes(cs, seq.frames.intrinsic, seq.frames.pose(0), (60, 80), 0)
