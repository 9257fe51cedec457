"""Neighbour propagation: the fit recovers known weights, calibration on exact-mode samples,
and ins_np is closer to full propagation than ins."""

from __future__ import annotations

import pytest
import torch
from incremental.inckit import tiny_model

from insconv.incremental import IncrementalNet, NeighbourWeights
from insconv.incremental.neighbour import CalibrationRecorder, NPSamples, fit_neighbour_weights
from insconv.incremental.sequences import growth_sequence, random_scene
from insconv.incremental.validate import calibrate, run_sequence, summarise


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _synthetic_samples(w: torch.Tensor, gamma: float, q: int = 400, seed: int = 0) -> NPSamples:
    g = torch.Generator().manual_seed(seed)
    c = w.numel()
    p = 3 * q
    x_n, d_n = torch.randn(p, c, generator=g), torch.randn(p, c, generator=g)
    m_idx = torch.arange(q).repeat_interleave(4)
    n_idx = torch.randint(0, p, (4 * q,), generator=g)
    truth = NeighbourWeights(w, torch.tensor(0.0), torch.tensor(gamma))
    t_m = truth.estimate(x_n, d_n, m_idx, n_idx, q)
    return NPSamples(x_n, d_n, t_m, m_idx, n_idx)


def _softmax_rule(w, b, gamma, x_n, x_m, d_n, m_idx, n_idx):
    """Eq. 6-7 written out site by site: softmax over n of l(x_m - x_n), l(x) = x w + b."""
    out = torch.zeros(x_m.shape[0], d_n.shape[1], dtype=d_n.dtype)
    for m in range(x_m.shape[0]):
        nb = n_idx[m_idx == m]
        a = torch.softmax((x_m[m] - x_n[nb]) @ w + b, dim=0)
        out[m] = gamma * (a[:, None] * d_n[nb]).sum(0)
    return out


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
def test_estimate_matches_the_softmax_rule(dtype):
    g = torch.Generator().manual_seed(3)
    p, q, c = 30, 12, 5
    x_n, d_n, x_m = (torch.randn(k, c, generator=g, dtype=torch.float64) for k in (p, p, q))
    w, b = torch.randn(c, generator=g, dtype=torch.float64), torch.tensor(0.7, dtype=torch.float64)
    m_idx = torch.cat([torch.arange(q), torch.randint(0, q, (40,), generator=g)])
    n_idx = torch.randint(0, p, (m_idx.numel(),), generator=g)
    want = _softmax_rule(w, b, 0.8, x_n, x_m, d_n, m_idx, n_idx)
    nw = NeighbourWeights(w, b, torch.tensor(0.8, dtype=torch.float64)).to(dtype)
    got = nw.estimate(x_n.to(dtype), d_n.to(dtype), m_idx, n_idx, q)
    assert got.dtype == dtype
    tol = {torch.float64: 1e-12, torch.float32: 1e-5, torch.bfloat16: 5e-2}[dtype]
    torch.testing.assert_close(got.double(), want, atol=tol, rtol=tol)


def test_estimate_is_finite_for_extreme_logits():
    """Logits 1e4 apart within a layer: every group still gets a finite convex combination."""
    x_n = torch.tensor([[0.0], [1e4], [1e4 + 1.0]])
    d_n = torch.tensor([[1.0], [2.0], [4.0]])
    m_idx, n_idx = torch.tensor([0, 1, 1]), torch.tensor([0, 1, 2])
    est = NeighbourWeights(torch.ones(1), torch.zeros(()), torch.ones(())).estimate(x_n, d_n, m_idx, n_idx, 2)
    assert torch.isfinite(est).all()
    assert float(est[0, 0]) == 1.0 and 2.0 <= float(est[1, 0]) <= 4.0


def test_fit_recovers_known_weights():
    w = torch.tensor([1.5, -1.0, 0.5, 0.0])
    weights, rep = fit_neighbour_weights(_synthetic_samples(w, 0.6, q=200), steps=200, lr=0.05)
    assert rep["mse_fitted"] < 0.01 * rep["mse_without"]
    assert abs(float(weights.gamma) - 0.6) < 0.05
    assert torch.allclose(weights.weight, w, atol=0.2)
    # the paper's untrained rule (l = 0, gamma = 1) is much worse here
    assert rep["mse_uniform"] > 10 * rep["mse_fitted"]


def test_fit_of_zero_targets_turns_propagation_off():
    s = _synthetic_samples(torch.ones(3), 1.0)
    s = NPSamples(s.x_n, s.d_n, torch.zeros_like(s.t_m), s.m_idx, s.n_idx)
    weights, rep = fit_neighbour_weights(s, steps=20)
    assert float(weights.gamma) == 0.0 and rep["mse_fitted"] == 0.0


def _patch_sequence(seed: int, frames: int = 8):
    coords, feats = random_scene(14, num_rects=8, seed=seed)
    return growth_sequence(coords, feats.double(), frames, seed=seed, initial=1.0, change="patch", patch_radius=2.5)


def test_calibration_samples_and_stem_gain():
    model = tiny_model(torch.float64, seed=1)
    rec = CalibrationRecorder(max_sites=50, seed=0)
    net = IncrementalNet(model, mode="exact")
    seq = _patch_sequence(1, frames=3)
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for fr in seq.frames[1:]:
        net.step(fr.coords, fr.feats, recorder=rec)
    assert set(rec.samples) <= set(net.ssc_layers) and "backbone.stem" in rec.samples
    for items in rec.samples.values():
        assert all(s.t_m.shape[0] <= 50 and int(s.m_idx.max()) < s.t_m.shape[0] for s in items)
    # inputs outside the residual set did not change: the stem's true residuals there are 0
    stem = NPSamples.cat(rec.samples["backbone.stem"])
    assert float(stem.t_m.abs().max()) == 0.0
    weights, report = calibrate(model, [seq], steps=30)
    assert float(weights["backbone.stem"].gamma) == 0.0
    fitted = [r for r in report.values() if r.get("mse_without")]
    assert fitted and all(r["mse_fitted"] <= r["mse_without"] * (1 + 1e-9) for r in fitted)


@pytest.mark.parametrize("targets", ["exact", "on_policy"])
def test_ins_np_is_closer_to_full_than_ins(targets):
    """Calibrated on one sequence, evaluated on another: with spatially coherent feature
    changes (NP's premise) neighbour propagation lowers the error at the updated sites."""
    model = tiny_model(torch.float64, m=4, levels=3, reps=1, seed=0)
    weights, _ = calibrate(model, [_patch_sequence(100)], steps=60, targets=targets, rounds=2)
    s = summarise(run_sequence(model, _patch_sequence(0), ("ins", "ins_np"), weights))
    assert s["ins"]["mse_updated"] > 0
    assert s["ins_np"]["mse_updated"] < 0.95 * s["ins"]["mse_updated"]
    assert s["ins_np"]["kl_updated"] < s["ins"]["kl_updated"]


def test_neighbour_weights_are_validated():
    net = IncrementalNet(tiny_model(torch.float64))
    with pytest.raises(ValueError, match="unknown SSC layer"):
        net.set_neighbour_weights({"backbone.nope": NeighbourWeights.uniform(3)})
    with pytest.raises(ValueError, match="input channels"):
        net.set_neighbour_weights({"backbone.stem": NeighbourWeights.uniform(5)})
    net.set_neighbour_weights({"backbone.stem": NeighbourWeights.uniform(3)})
    assert set(net.neighbour_weights) == {"backbone.stem"}
