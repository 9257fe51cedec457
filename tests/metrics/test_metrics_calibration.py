"""Uncertainty calibration: exact AUROC, reliability bins, ECE, selection at theta, the plot."""

import math

import numpy as np
import pytest
import torch
from torchmetrics.functional.classification import binary_auroc

from insconv.metrics.calibration import UncertaintyCalibration, auroc, plot_reliability


def test_auroc_by_hand_and_against_torchmetrics():
    # positives 0.9, 0.4; negatives 0.4, 0.1: pairs (0.9>0.4, 0.9>0.1, 0.4=0.4 half, 0.4>0.1) -> 3.5 / 4
    assert auroc(np.array([0.9, 0.4, 0.4, 0.1]), np.array([1, 1, 0, 0])) == pytest.approx(0.875)
    rng = np.random.default_rng(0)
    p = rng.random(500)
    t = rng.random(500) < p
    ref = float(binary_auroc(torch.tensor(p), torch.tensor(t).long()))
    assert auroc(p, t) == pytest.approx(ref, abs=1e-6)
    assert math.isnan(auroc(p, np.zeros(500, bool)))


def test_bins_ece_and_selection():
    cal = UncertaintyCalibration(thetas=(0.4,), bins=2)
    cal.add(torch.tensor([0.1, 0.2, 0.3, 0.8, 0.9]), torch.tensor([0, 0, 1, 1, 1]))
    cal.add(np.array([0.6]), np.array([False]))
    r = cal.compute()
    assert r["voxels"] == 6 and r["pos_rate"] == pytest.approx(0.5)
    lo, hi = r["bins"]
    assert (lo["count"], hi["count"]) == (3, 3)
    assert lo["mean_prob"] == pytest.approx(0.2) and lo["pos_rate"] == pytest.approx(1 / 3)
    assert hi["mean_prob"] == pytest.approx(2.3 / 3) and hi["pos_rate"] == pytest.approx(2 / 3)
    assert r["ece"] == pytest.approx(0.5 * abs(0.2 - 1 / 3) + 0.5 * abs(2.3 / 3 - 2 / 3))
    sel = r["theta"]["0.4"]  # selected: 0.6, 0.8, 0.9; positives among them: 2 of 3 positives
    assert sel["selected"] == pytest.approx(0.5) and sel["recall"] == pytest.approx(2 / 3)
    assert sel["precision"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="prob"):
        cal.add(np.array([1.5]), np.array([True]))
    with pytest.raises(ValueError, match="entries"):
        cal.add(np.array([0.5, 0.5]), np.array([True]))


def test_reliability_plot(tmp_path):
    cal = UncertaintyCalibration()
    rng = np.random.default_rng(1)
    p = rng.random(200)
    cal.add(p, rng.random(200) < p)
    plot_reliability({"level 0.5": cal.compute()}, tmp_path / "r.png")
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
