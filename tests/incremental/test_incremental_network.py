"""The whole incremental network: exact == full forward over growth sequences, API behaviour,
state growth, and that ins work follows the residual set, not the scene."""

from __future__ import annotations

import pytest
import torch
from incremental.inckit import scene_sequence, tiny_model

from insconv.incremental import IncrementalNet
from insconv.incremental.geometry import Pyramid
from insconv.incremental.growth import GrowBuffer, SiteSet
from insconv.incremental.validate import full_forward
from insconv.sparse import CoordIndex, SparseLeakyReLU, kernel_offsets


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _max_err(net: IncrementalNet, model) -> dict[str, float]:
    coords, feats = net.scene()
    ref = full_forward(model, coords, feats)
    out = net.outputs()
    return {k: (getattr(out, k) - ref[k]).abs().max().item()
            for k in ("features", "logits", "embedding", "uncertainty")}


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_exact_equals_full_over_20_steps(dtype, tol):
    model = tiny_model(dtype, m=4, levels=3, reps=2)
    seq = scene_sequence(frames=21, size=12, seed=1, dtype=dtype)
    net = IncrementalNet(model, mode="exact")
    out = net.reset(seq.frames[0].coords, seq.frames[0].feats)
    ref = full_forward(model, seq.frames[0].coords, seq.frames[0].feats)
    assert (out.features - ref["features"]).abs().max().item() < tol
    for fr in seq.frames[1:]:
        out = net.step(fr.coords, fr.feats)
        errs = _max_err(net, model)
        assert max(errs.values()) < tol, errs
        # the returned rows are the updated sites and carry their coordinates
        cur = net.outputs(out.rows)
        assert torch.equal(out.coords, net.scene()[0][out.rows])
        assert (out.features - cur.features).abs().max().item() < tol
    assert len(seq.frames) == 21


def test_exact_with_leaky_relu_layers_equals_full():
    model = tiny_model(torch.float64, m=4, levels=3, reps=1, seed=2)
    model.backbone.body.pre_blocks[0].relu1 = SparseLeakyReLU(0.2)
    model.backbone.body.inner.up_relu = SparseLeakyReLU(0.05)
    seq = scene_sequence(frames=6, seed=2)
    net = IncrementalNet(model, mode="exact")
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for fr in seq.frames[1:]:
        net.step(fr.coords, fr.feats)
        assert _max_err(net, model)["features"] < 1e-9


@pytest.mark.parametrize("mode,rule", [("ins", "restrict"), ("ins", "siblings"), ("ins_np", "restrict")])
def test_ins_without_truncation_equals_full(mode, rule):
    """When every voxel enters the step (zero residual for unchanged ones) nothing is
    truncated, so the approximate modes are exact too."""
    model = tiny_model(torch.float64, seed=3)
    seq = scene_sequence(frames=5, seed=3)
    net = IncrementalNet(model, mode=mode, up_rule=rule)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for fr in seq.frames[1:]:
        coords, feats = (t.clone() for t in net.scene())
        rows = net.pyr.levels[0].sites.lookup(fr.coords)
        known = rows >= 0
        feats[rows[known]] = fr.feats[known]
        net.step(torch.cat([coords, fr.coords[~known]]), torch.cat([feats, fr.feats[~known]]))
        assert _max_err(net, model)["features"] < 1e-9


@pytest.mark.parametrize("coarse_from,every", [(1, 3), (2, 2), (3, 4)])
def test_coarse_lag_exact_equals_full_whenever_the_coarse_levels_run(coarse_from, every):
    """Levels >= coarse_from run every k-th step on the summed change: exact mode equals a full
    forward after those steps and after flush(), and lags in between."""
    model = tiny_model(torch.float64, m=4, levels=4, reps=2, seed=8)
    seq = scene_sequence(frames=12, size=14, seed=8)  # 11 steps: the last one lags
    net = IncrementalNet(model, mode="exact", coarse_from=coarse_from, coarse_every=every)
    assert net.coarse_lag == (coarse_from, every)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    lagging = []
    for i, fr in enumerate(seq.frames[1:], 1):
        net.step(fr.coords, fr.feats)
        err = _max_err(net, model)["features"]
        if i % every == 0:
            assert err < 1e-9, (i, err)
        else:
            lagging.append(err)
    assert max(lagging) > 1e-7  # the fine levels did see a stale coarse branch
    assert net.flush() is not None and _max_err(net, model)["features"] < 1e-9
    assert net.flush() is None  # nothing pending


def test_coarse_lag_withholds_sites_without_their_coarse_branch_until_it_runs():
    model = tiny_model(torch.float64, m=4, levels=4, seed=11)
    seq = scene_sequence(frames=9, size=14, seed=11)
    net = IncrementalNet(model, mode="ins", coarse_from=2, coarse_every=3)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    waiting, withheld = set(), 0
    for i, fr in enumerate(seq.frames[1:], 1):
        n0 = net.num_sites
        out = net.step(fr.coords, fr.feats)
        reported = set(out.rows.tolist())
        if i % 3:
            waiting |= set(range(n0, net.num_sites)) - reported
            withheld = max(withheld, len(waiting))
            assert not (waiting & reported)
        else:  # the window ran: every site it touched is reported
            assert waiting <= reported
            waiting = set()
    assert withheld > 0 and waiting
    assert waiting <= set(net.flush().rows.tolist())


def test_coarse_lag_without_truncation_makes_ins_exact_when_it_runs():
    model = tiny_model(torch.float64, levels=3, seed=9)
    seq = scene_sequence(frames=7, seed=9)
    net = IncrementalNet(model, mode="ins_np", coarse_from=1, coarse_every=2)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for i, fr in enumerate(seq.frames[1:], 1):
        coords, feats = (t.clone() for t in net.scene())
        rows = net.pyr.levels[0].sites.lookup(fr.coords)
        known = rows >= 0
        feats[rows[known]] = fr.feats[known]
        net.step(torch.cat([coords, fr.coords[~known]]), torch.cat([feats, fr.feats[~known]]))
        if i % 2 == 0:
            assert _max_err(net, model)["features"] < 1e-9


def test_coarse_lag_schedule_changes_and_resets():
    model = tiny_model(torch.float64, levels=3, seed=10)
    seq = scene_sequence(frames=4, seed=10)
    with pytest.raises(ValueError, match="coarse_from"):
        IncrementalNet(model, coarse_from=3, coarse_every=2)
    with pytest.raises(ValueError, match="every"):
        IncrementalNet(model, coarse_from=1, coarse_every=0)
    net = IncrementalNet(model, mode="exact", coarse_from=1, coarse_every=5)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    net.step(seq.frames[1].coords, seq.frames[1].feats)
    assert _max_err(net, model)["features"] > 1e-7
    net.set_coarse_lag(None)  # the pending window runs before the schedule goes
    assert net.coarse_lag is None and _max_err(net, model)["features"] < 1e-9
    net.set_coarse_lag(2, 3)
    net.step(seq.frames[2].coords, seq.frames[2].feats)
    net.reset(seq.frames[3].coords, seq.frames[3].feats)  # drops the pending window
    assert net.flush() is None and _max_err(net, model)["features"] < 1e-9
    assert net.coarse_lag == (2, 3)


def test_ins_truncates_and_stays_within_residual_set():
    model = tiny_model(torch.float64, seed=4)
    seq = scene_sequence(frames=4, seed=4)
    exact, ins = IncrementalNet(model, mode="exact"), IncrementalNet(model, mode="ins")
    for net in (exact, ins):
        net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for fr in seq.frames[1:]:
        e, i = exact.step(fr.coords, fr.feats), ins.step(fr.coords, fr.feats)
        assert i.rows.numel() == fr.coords.shape[0] < e.rows.numel()
        assert ins.last_stats["residual_sites"][0] == fr.coords.shape[0]
    assert _max_err(ins, model)["features"] > 1e-6  # the approximation is visible


def test_ins_cost_follows_the_residual_set_not_the_scene():
    """A second, large scene in another batch slot changes no residual set size and no output."""
    model = tiny_model(torch.float64, seed=5)
    seq = scene_sequence(frames=4, seed=5)
    big = scene_sequence(frames=2, size=16, seed=6).frames[0]
    big_coords = big.coords.clone()
    big_coords[:, 0] = 1
    small, large = IncrementalNet(model, mode="ins"), IncrementalNet(model, mode="ins")
    small.reset(seq.frames[0].coords, seq.frames[0].feats)
    large.reset(torch.cat([seq.frames[0].coords, big_coords]), torch.cat([seq.frames[0].feats, big.feats]))
    assert large.num_sites > small.num_sites
    for fr in seq.frames[1:]:
        a, b = small.step(fr.coords, fr.feats), large.step(fr.coords, fr.feats)
        assert small.last_stats["residual_sites"] == large.last_stats["residual_sites"]
        assert torch.equal(a.coords, b.coords)
        assert (a.features - b.features).abs().max().item() < 1e-12


def test_reset_step_from_empty_and_refresh_after_remove():
    model = tiny_model(torch.float64, seed=7)
    seq = scene_sequence(frames=4, seed=7)
    net = IncrementalNet(model, mode="ins")
    out = net.step(seq.frames[0].coords, seq.frames[0].feats)  # empty state: a reset
    assert out.rows.numel() == net.num_sites == seq.frames[0].coords.shape[0]
    for fr in seq.frames[1:]:
        net.step(fr.coords, fr.feats)
    coords, feats = (t.clone() for t in net.scene())
    gone = coords[:5]
    assert net.remove(gone) == 5
    assert net.num_sites == coords.shape[0]  # still there until the refresh
    out = net.refresh()
    assert net.num_sites == coords.shape[0] - 5
    assert not bool((CoordIndex(out.coords).lookup(gone) >= 0).any())
    ref = full_forward(model, coords[5:], feats[5:])
    assert (out.features - ref["features"]).abs().max().item() < 1e-9
    # a removed voxel that comes back in a step is kept
    net.remove(coords[5:6])
    net.step(coords[5:6], feats[5:6])
    net.refresh()
    assert net.num_sites == coords.shape[0] - 5


def test_input_validation_and_modes():
    model = tiny_model(torch.float64)
    net = IncrementalNet(model)
    c = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32)
    with pytest.raises(ValueError, match="duplicate"):
        net.reset(c, torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        net.reset(c[:1], torch.zeros(1, 4))
    with pytest.raises(ValueError, match="mode"):
        net.mode = "fast"
    with pytest.raises(ValueError, match="up_rule"):
        IncrementalNet(model, up_rule="all")
    with pytest.raises(ValueError, match="InsConvNet"):
        IncrementalNet(torch.nn.Linear(2, 2))
    net.set_mode("exact")
    assert net.mode == "exact"


def test_memory_report_counts_the_stored_layers():
    model = tiny_model(torch.float32, m=4, levels=3, reps=1)
    seq = scene_sequence(frames=3, seed=8, dtype=torch.float32)
    net = IncrementalNet(model)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    rep = net.memory_report()
    # input + stem + per block (conv1, add) + per non-deepest level (down, up)
    blocks = 3 + 2  # reps=1: a pre block on each of 3 levels, a post block on 2
    assert rep["stored_layers"] == 2 + 2 * blocks + 2 * 2
    assert rep["cache_bytes"] == sum(rep["caches"].values())
    assert rep["total_bytes"] == rep["cache_bytes"] + rep["geometry_bytes"]
    assert rep["sites"][0] == net.num_sites and rep["bytes_per_voxel"] > 0
    conv2 = "backbone.body.pre_blocks.0.conv2"
    assert conv2 not in rep["caches"] and "backbone.body.pre_blocks.0.conv1" in rep["caches"]


def test_growth_buffer_is_amortised():
    buf = GrowBuffer((3,), torch.float32, "cpu")
    for i in range(1000):
        rows = buf.append(torch.full((10, 3), float(i)))
        assert rows[0].item() == 10 * i
    assert buf.n == 10000 and buf.reallocations <= 16
    assert torch.equal(buf.data[-1], torch.full((3,), 999.0))
    with pytest.raises(ValueError, match="only grows"):
        buf.resize(5)


@pytest.mark.parametrize("dense_cells", [1 << 25, 64])
def test_site_set_matches_coord_index(dense_cells):
    g = torch.Generator().manual_seed(0)
    sites = SiteSet(max_dense_cells=dense_cells)
    pts = torch.unique(torch.randint(-40, 40, (3000, 3), generator=g), dim=0)
    coords = torch.cat([torch.randint(0, 2, (pts.shape[0], 1), generator=g), pts], 1).to(torch.int32)
    coords = coords[torch.randperm(coords.shape[0], generator=g)]
    coords = torch.unique(coords, dim=0)[torch.randperm(torch.unique(coords, dim=0).shape[0], generator=g)]
    for chunk in torch.split(torch.arange(coords.shape[0]), 500):  # grows past the first box
        sites.append(coords[chunk])
    assert sites.dense == (dense_cells > 64)
    ref = CoordIndex(coords)
    q = torch.cat([coords[:200], coords[:200] + torch.tensor([0, 1, 0, 0], dtype=torch.int32),
                   torch.tensor([[0, 500, 0, 0], [1, -500, 3, 3]], dtype=torch.int32)])
    assert torch.equal(sites.lookup(q), ref.lookup(q))
    offs = kernel_offsets(3)
    rows = torch.arange(0, coords.shape[0], 7)
    want = coords[rows].to(torch.int64)[:, None, :].repeat(1, 27, 1)
    want[:, :, 1:] += offs
    assert torch.equal(sites.neighbours(rows, offs), ref.lookup(want))


def test_pyramid_positions_match_a_dictionary_as_the_level_grows():
    g = torch.Generator().manual_seed(1)
    pyr = Pyramid(2)
    pts = torch.unique(torch.randint(0, 30, (4000, 3), generator=g), dim=0)
    coords = torch.cat([torch.zeros(pts.shape[0], 1, dtype=torch.int64), pts], 1).to(torch.int32)
    for chunk in torch.split(coords[torch.randperm(coords.shape[0], generator=g)], 700):
        pyr.add_sites(chunk)  # the scratch array regrows with the level
        n = pyr.levels[0].n
        rows = torch.sort(torch.randperm(n, generator=g)[: n // 3]).values
        query = torch.randint(-1, n, (50, 27), generator=g)
        where = {int(r): i for i, r in enumerate(rows)}
        want = torch.tensor([[where.get(int(q), -1) for q in line] for line in query])
        assert torch.equal(pyr.positions(0, rows, query), want)
        assert bool((pyr.levels[0].scratch == -1).all())  # reset between calls
    assert pyr.positions(0, rows[:0], query).eq(-1).all()
    with pytest.raises(IndexError):
        pyr.positions(0, rows, torch.tensor([pyr.levels[0].scratch.numel()]))
    assert bool((pyr.levels[0].scratch == -1).all())  # also after a failed query
