"""The per-frame online pipeline end to end on a tiny room, in every mode."""

import math

import numpy as np
import pytest
import torch
from online.onlinekit import tiny_clusterer, tiny_input, tiny_model, tiny_recon

from insconv.incremental import IncrementalNet
from insconv.online.pipeline import STAGES, OnlinePipeline, PipelineConfig
from insconv.online.selection import frustum_mask
from insconv.online.sources import IncrementalNetwork, PlainNetwork, incremental_from_model

PLAIN = ("full", "frustum", "blocks")
INCREMENTAL = ("ins", "ins_np", "exact")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq():
    return tiny_input(n=8)


def _network(method: str, model):
    plain = PlainNetwork(model)
    if method in PLAIN:
        return plain
    return IncrementalNetwork(incremental_from_model(model, method), reference=plain)


def _pipeline(method: str, uncertainty: bool = False, model=None, recon=None, **kw) -> OnlinePipeline:
    """Without the coarse lag (every step reports its updated sites) unless ``kw`` sets one."""
    model = model or tiny_model()
    kw.setdefault("coarse_from", None)
    cfg = PipelineConfig(method=method, uncertainty=uncertainty, **kw)
    return OnlinePipeline(cfg, _network(method, model), recon or tiny_recon(), clusterer=tiny_clusterer())


def _run(pipe: OnlinePipeline, seq, frames=None, finish=True):
    pipe.labeler = seq.labeler
    pipe.reset()
    recs = []
    for i in range(frames or len(seq.frames)):
        fr = seq.frames.frame(i)
        recs.append(pipe.process(fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i), i))
    if finish:
        pipe.finish(recs[-1])
    return recs


def _check_common(pipe, recs):
    voxels = [r.num_voxels for r in recs]
    assert voxels == sorted(voxels) and voxels[-1] > 100
    for r in recs:
        assert set(r.timings) <= set(STAGES)
        assert {"tsdf", "network", "clustering", "fusion", "semantic"} <= set(r.timings)
        assert all(v >= 0 for v in r.timings.values())
        assert 0 < r.num_updated <= r.num_voxels
    pred = pipe.predictions()
    n = len(pipe.scene)
    assert pred.semantic.shape == (n,) and pred.instance.shape == (n,)
    assert pred.num_unpredicted == 0
    assert ((pred.semantic >= 0) & (pred.semantic < 20)).all()
    assert set(np.unique(pred.instance[pred.instance > 0])) <= set(pred.instance_ids.tolist())
    assert len(pred.instance_ids) == len(pred.instance_labels) == len(pred.instance_scores)
    assert np.isfinite(pred.instance_scores).all()
    # ground truth was transferred from the mesh
    assert (pred.gt_semantic != -100).mean() > 0.5
    assert (pred.gt_instance > 0).any()
    # every voxel got an uncertainty
    assert not np.isnan(pipe.uncertainty).any()
    if pipe.config.force_majority and pipe.config.method != "blocks":  # one label per instance
        for k in pred.instance_ids:
            assert np.unique(pred.semantic[pred.instance == k]).size <= 1, k
    return pred


@pytest.mark.parametrize("method", PLAIN)
def test_plain_methods_end_to_end(seq, method):
    pipe = _pipeline(method)
    recs = _run(pipe, seq)
    _check_common(pipe, recs)
    if method == "full":
        assert all(r.num_input == r.num_voxels == r.num_updated for r in recs)
        # instances are re-clustered from scratch every frame
        assert pipe.instance_fusion.num_voxels <= recs[-1].num_voxels
    elif method == "frustum":
        last = seq.frames.pose(len(seq.frames) - 1)
        inside = frustum_mask(pipe.scene.centres, seq.frames.intrinsic, last, seq.frames.width,
                              seq.frames.height, pipe.recon_config.depth_min, pipe.recon_config.depth_max)
        assert recs[-1].num_input >= int(inside.sum()) > 0
        assert recs[-1].num_input < recs[-1].num_voxels
    else:
        assert any(r.num_input < r.num_voxels for r in recs[1:])
        assert all(r.num_input >= r.num_changed for r in recs)


def test_blocks_are_inferred_on_their_own(seq):
    pipe = _pipeline("blocks", block_size=8, keep_features=True)
    _run(pipe, seq, frames=5)
    assert pipe.semantic_fusion.mode == "latest"
    # every block was last inferred alone with the voxels' current features: its stored
    # outputs equal a forward of that block by itself
    grid = pipe.scene.grid.astype(np.int64)
    blk = np.floor_divide(grid, 8)
    _, inv = np.unique(blk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    checked = 0
    for b in np.argsort(-np.bincount(inv))[:3]:
        rows = torch.from_numpy(np.flatnonzero(inv == b))
        local = torch.from_numpy(grid[rows.numpy()] - blk[rows.numpy()] * 8).to(torch.int32)
        coords = torch.cat([torch.zeros(len(rows), 1, dtype=torch.int32), local], 1)
        out, order = pipe.network.forward(coords, pipe.scene.features(rows))
        stored = pipe._logit.data[rows[order]]
        assert torch.allclose(stored, out.logits, atol=1e-5)
        checked += 1
    assert checked == 3


@pytest.mark.parametrize("method", INCREMENTAL)
@pytest.mark.parametrize("uncertainty", [False, True])
def test_incremental_methods_end_to_end(seq, method, uncertainty):
    pipe = _pipeline(method, uncertainty, refresh_every=3)
    recs = _run(pipe, seq)
    _check_common(pipe, recs)
    assert recs[0].num_input == recs[0].num_voxels  # first frame: full forward
    assert [r.refreshed for r in recs] == [False, False, True, False, False, True, False, False]
    for r in recs[1:]:
        assert r.num_input == r.num_changed - r.num_dropped + r.num_added + r.num_context
        assert r.num_context >= 0 and (method != "exact" or r.num_context == 0)
        if not uncertainty:
            assert r.num_dropped == r.num_added == 0
    if method != "exact":
        assert all(r.num_updated == r.num_input for r in recs[1:] if not r.refreshed or r.num_input)
    # drift is measured just before each refresh and on the frame after it
    kinds = {r.index: set(r.drift) for r in recs if r.drift}
    assert kinds == {2: {"before_refresh"}, 3: {"after_refresh"}, 5: {"before_refresh"}, 6: {"after_refresh"}}
    for r in recs:
        for err in r.drift.values():
            assert set(err) == {"all", "updated", "network"}
            assert err["network"]["mse"] >= 0


@pytest.mark.parametrize("method", ["ins", "ins_np"])
def test_refresh_resets_the_drift_of_the_network(seq, method):
    """Right after a refresh the network's estimate at every site equals a full forward of the
    scene; just before it the estimate had drifted (the measured error is real, not zero)."""
    pipe = _pipeline(method, refresh_every=3)
    pipe.labeler = seq.labeler
    pipe.reset()
    refreshes = 0
    for i in range(len(seq.frames)):
        fr = seq.frames.frame(i)
        rec = pipe.process(fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i), i)
        if not rec.refreshed:
            continue
        refreshes += 1
        est_rows, est = pipe._rows_of(pipe.network.estimate())
        full, order = pipe.reference.forward(pipe.scene.coords(), pipe.scene.features())
        pos = torch.full((len(pipe.scene),), -1, dtype=torch.int64)
        pos[torch.arange(len(pipe.scene))[order]] = torch.arange(order.numel())
        assert est_rows.numel() == len(pipe.scene)
        after = float((est.features - full.features[pos[est_rows]]).pow(2).mean())
        assert after < 1e-12 and rec.drift["before_refresh"]["network"]["mse"] > 100 * after
    assert refreshes == 2


def test_exact_mode_matches_full_forward_every_frame(seq):
    # every colour / tsdf change is reported, so the network sees exactly the TSDF features
    recon = tiny_recon(color_threshold=0.0, tsdf_threshold=0.0)
    pipe = _pipeline("exact", recon=recon, refresh_every=0, drift_every=1)
    recs = _run(pipe, seq, frames=5)
    for r in recs[1:]:
        err = r.drift["periodic"]
        assert err["all"]["max_abs"] < 1e-4, err
        assert err["all"]["changed_argmax"] == 0.0
        assert err["network"]["max_abs"] < 1e-4  # the network's own estimate at every site


def test_coarse_lag_catches_up_with_the_full_forward_when_it_runs(seq):
    """The pipeline sets the lag for ins / ins_np only; an exact network with a lag of its own
    equals the full forward on the frames its window runs."""
    recon = tiny_recon(color_threshold=0.0, tsdf_threshold=0.0)
    model = tiny_model()
    assert _pipeline("exact", model=model, coarse_from=1, coarse_every=2).network.net.coarse_lag is None
    assert _pipeline("ins", model=model, coarse_from=1, coarse_every=2).network.net.coarse_lag == (1, 2)
    net = IncrementalNetwork(IncrementalNet(model, mode="exact", coarse_from=1, coarse_every=2),
                             reference=PlainNetwork(model))
    pipe = OnlinePipeline(PipelineConfig(method="exact", refresh_every=0, drift_every=1), net, recon,
                          clusterer=tiny_clusterer())
    recs = _run(pipe, seq, frames=6)
    errs = [r.drift["periodic"]["network"]["max_abs"] for r in recs[1:]]  # frame 0 is the reset
    assert max(errs[1::2]) < 1e-4, errs  # steps 2 and 4 ran the coarse levels
    assert min(errs[0::2]) > 1e-6, errs  # steps 1, 3, 5 left them waiting


def test_coarse_lag_holds_new_voxels_back_until_the_window_or_finish(seq):
    pipe = _pipeline("ins_np", True, refresh_every=0, coarse_from=1, coarse_every=3)
    recs = _run(pipe, seq, finish=False)  # 7 steps: the coarse levels ran at steps 3 and 6
    assert np.isnan(pipe.uncertainty).any()  # step 7's new voxels wait for the window
    assert pipe.predictions().num_unpredicted > 0
    updated = recs[-1].num_updated
    assert pipe.finish(recs[-1])
    assert recs[-1].num_updated > updated and not pipe.finish(recs[-1])
    assert pipe.predictions().num_unpredicted == 0 and not np.isnan(pipe.uncertainty).any()
    # a refresh (here on the last frame) first runs what the lag held back: its outputs are not used
    pipe = _pipeline("ins_np", True, refresh_every=8, coarse_from=1, coarse_every=3)
    recs = _run(pipe, seq, finish=False)
    assert recs[-1].refreshed and recs[-1].num_updated > 0
    assert pipe.predictions().num_unpredicted == 0 and not pipe.finish(recs[-1])


def test_ins_error_is_reset_by_refresh_outputs(seq):
    pipe = _pipeline("ins", refresh_every=4, use_refresh_outputs=True, drift_every=1)
    recs = _run(pipe, seq, frames=6)
    r = recs[3]
    assert r.refreshed and r.num_updated == r.num_voxels
    # the stored outputs are the refresh's full forward: no error on that frame
    assert r.drift["periodic"]["all"]["max_abs"] < 1e-4


def test_uncertainty_selection_feeds_fewer_points_when_confident(seq):
    # theta = 1: every predicted voxel counts as confident, only new voxels are input
    pipe = _pipeline("ins", uncertainty=True, theta=1.0, refresh_every=0, context_radius=0)
    recs = _run(pipe, seq)
    for r in recs[1:]:
        assert r.num_input == r.num_new and r.num_added == 0
    # theta = 0: every stored voxel is uncertain; all voxels around the frustum join
    pipe = _pipeline("ins", uncertainty=True, theta=0.0, refresh_every=0, context_radius=0)
    recs0 = _run(pipe, seq)
    assert sum(r.num_added for r in recs0) > 0
    assert sum(r.num_input for r in recs0[1:]) > sum(r.num_input for r in recs[1:])


def test_context_ring_joins_the_selected_voxels_neighbours(seq):
    # theta = 1: the selection is the new voxels; radius 1 adds every scene voxel next to them
    pipes = {r: _pipeline("ins", uncertainty=True, theta=1.0, refresh_every=0, context_radius=r) for r in (0, 1)}
    for pipe in pipes.values():
        pipe.labeler = seq.labeler
    inputs = {0: [], 1: []}
    for radius, pipe in pipes.items():
        orig = pipe.network.step

        def step(coords, feats, _orig=orig, _r=radius, **kw):
            inputs[_r].append(coords.clone())
            return _orig(coords, feats, **kw)

        pipe.network.step = step
    for i in range(4):
        fr = seq.frames.frame(i)
        recs = {r: p.process(fr.depth, fr.color, seq.frames.intrinsic, seq.frames.pose(i), i) for r, p in pipes.items()}
        if i == 0:
            continue
        assert recs[0].num_context == 0 and recs[0].num_input == recs[0].num_new
        assert recs[1].num_input == recs[1].num_new + recs[1].num_context
        scene = pipes[1].scene
        sel = scene.rows_of_coords(inputs[0][-1])
        assert torch.equal(scene.rows_of_coords(inputs[1][-1]), scene.neighbourhood(sel, 1))
        assert recs[1].num_updated == recs[1].num_input  # ins: every input voxel gets an output
    assert sum(r.num_context for r in recs.values()) > 0


def test_bad_frames_raise_without_touching_state(seq):
    pipe = _pipeline("full")
    _run(pipe, seq, frames=2)
    n, frames = len(pipe.scene), pipe.frames
    fr = seq.frames.frame(2)
    k, pose = seq.frames.intrinsic, seq.frames.pose(2)
    with pytest.raises(ValueError, match="no valid depth"):
        pipe.process(np.zeros_like(fr.depth), fr.color, k, pose, 2, where="tiny frame 2")
    bad = pose.copy()
    bad[0, 3] = math.nan
    with pytest.raises(ValueError, match="tiny frame 2: field 'pose' contains non-finite values"):
        pipe.process(fr.depth, fr.color, k, bad, 2, where="tiny frame 2")
    mirrored = pose @ np.diag([-1.0, 1.0, 1.0, 1.0])  # a reflection would fold the TSDF inside out
    with pytest.raises(ValueError, match="tiny frame 2: field 'pose' is not a rigid transform"):
        pipe.process(fr.depth, fr.color, k, mirrored, 2, where="tiny frame 2")
    assert len(pipe.scene) == n and pipe.frames == frames and pipe.recon.num_frames == 2


def test_state_memory_grows_only_with_voxels(seq):
    pipe = _pipeline("ins", uncertainty=True, refresh_every=0)
    _run(pipe, seq, frames=3)
    fr, pose = seq.frames.frame(2), seq.frames.pose(2)
    sizes = []
    for i in range(4):  # the same view again: no new voxels
        r = pipe.process(fr.depth, fr.color, seq.frames.intrinsic, pose, 3 + i)
        sizes.append((r.num_voxels, pipe.nbytes(), pipe.tsdf_nbytes()))
    assert len({s for s in sizes}) == 1
    # the count covers the fusion states too (they hold a row per fused voxel)
    fusion = pipe.semantic_fusion.nbytes() + pipe.instance_fusion.nbytes()
    assert len(pipe.semantic_fusion) == sizes[0][0] and fusion >= 21 * 4 * sizes[0][0]
    assert pipe.nbytes() >= pipe.scene.nbytes() + pipe.network.nbytes() + fusion


class _NoSchedule:
    """An incremental network with reset / step only."""

    def reset(self, coords, feats):
        raise NotImplementedError

    step = reset


def test_method_and_network_must_agree():
    with pytest.raises(ValueError, match="needs an IncrementalNetwork"):
        OnlinePipeline(PipelineConfig(method="ins"), PlainNetwork(tiny_model()), tiny_recon())
    with pytest.raises(ValueError, match="method must be one of"):
        PipelineConfig(method="nope")
    with pytest.raises(ValueError, match="coarse_every must be >= 1"):
        PipelineConfig(method="ins", coarse_from=2, coarse_every=0)
    with pytest.raises(ValueError, match="no coarse-level schedule"):
        OnlinePipeline(PipelineConfig(method="ins", coarse_from=2, coarse_every=2),
                       IncrementalNetwork(_NoSchedule()), tiny_recon())
    with pytest.raises(ValueError, match="give 4 channels but the network expects 3"):
        OnlinePipeline(PipelineConfig(method="full"), PlainNetwork(tiny_model()), tiny_recon(),
                       feature_names=("color", "tsdf"))
    with pytest.raises(ValueError, match="not available online"):
        OnlinePipeline(PipelineConfig(method="full"), PlainNetwork(tiny_model()), tiny_recon(),
                       feature_names=("normal",))


def test_voxel_scene_rows_are_stable_and_features_follow_changes():
    from insconv.online.voxels import VoxelScene

    s = VoxelScene(0.05, ("color", "tsdf"))
    g = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], np.int32)
    c = np.array([[0, 0, 0], [255, 255, 255], [255, 0, 0]], np.uint8)
    rows, new = s.apply(g, c, np.array([0.1, -0.2, 0.0], np.float32), np.array([1, 0, 2]), np.array([0, 0, 5]))
    assert rows.tolist() == [0, 1, 2] and new.all()
    # an update of voxel 2 plus a new voxel: the old row is reused, the new one appended
    rows, new = s.apply(np.array([[5, 5, 5], [0, 2, 0]], np.int32), np.array([[10, 10, 10], [0, 255, 0]], np.uint8),
                        np.array([0.5, 0.3], np.float32), np.array([3, 9]), np.array([7, 9]))
    assert rows.tolist() == [3, 2] and new.tolist() == [True, False]
    f = s.features()
    assert f.shape == (4, 4)
    assert torch.allclose(f[2], torch.tensor([-1.0, 1.0, -1.0, 0.3]))
    assert torch.allclose(f[1], torch.tensor([1.0, 1.0, 1.0, -0.2]))
    # ground truth is kept from a voxel's first appearance
    assert s.gt_semantic.tolist() == [1, 0, 2, 3] and s.gt_instance.tolist() == [0, 0, 5, 7]
    assert s.rows_of_coords(torch.tensor([[0, 5, 5, 5], [3, 0, 2, 0], [0, 9, 9, 9]],
                                         dtype=torch.int32)).tolist() == [3, 2, -1]
    assert np.allclose(s.centres[3], [0.25, 0.25, 0.25])


def test_voxel_scene_neighbourhood_is_the_chebyshev_ball_within_the_scene():
    from insconv.online.voxels import VoxelScene

    s = VoxelScene(0.05)
    g = np.array([[x, 0, 0] for x in range(8)] + [[3, 2, 0], [3, 3, 3], [6, 1, 1]], np.int32)
    n = len(g)
    s.apply(g, np.zeros((n, 3), np.uint8), np.zeros(n, np.float32), np.zeros(n, np.int64), np.zeros(n, np.int64))
    one = torch.tensor([3])
    assert s.neighbourhood(one, 0).tolist() == [3]
    assert s.neighbourhood(one, 1).tolist() == [2, 3, 4]
    assert s.neighbourhood(one, 2).tolist() == [1, 2, 3, 4, 5, 8]  # (3, 2, 0) is 2 away; (3, 3, 3) is 3
    assert s.neighbourhood(torch.tensor([3, 6]), 1).tolist() == [2, 3, 4, 5, 6, 7, 10]
    assert s.neighbourhood(torch.zeros(0, dtype=torch.int64), 2).numel() == 0
    with pytest.raises(ValueError, match="radius"):
        s.neighbourhood(one, -1)
    # against brute force on a random scene with negative coordinates
    rng = np.random.default_rng(0)
    g = np.unique(rng.integers(-6, 6, size=(300, 3)).astype(np.int32), axis=0)
    r = VoxelScene(0.05)
    n = len(g)
    r.apply(g, np.zeros((n, 3), np.uint8), np.zeros(n, np.float32), np.zeros(n, np.int64), np.zeros(n, np.int64))
    rows = torch.from_numpy(rng.choice(n, 12, replace=False))
    grid = r.grid.astype(np.int64)
    for radius in (1, 2, 3):
        dist = np.abs(grid[:, None, :] - grid[rows.numpy()][None, :, :]).max(axis=2).min(axis=1)
        assert r.neighbourhood(rows, radius).tolist() == np.flatnonzero(dist <= radius).tolist()
