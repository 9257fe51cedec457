"""Calibration of the uncertainty head: AUROC, positive rate, reliability bins, selection at theta.

The head predicts, for a voxel of a partial scene, the probability that its output will still
change (its label is positive when the partial argmax differs from the complete scene's or the
embeddings are farther apart than the threshold, :func:`insconv.losses.uncertainty_targets`).
The online pipeline selects voxels with probability above theta (0.4 in the paper), so what
theta means is read off the reliability curve and the selected fraction.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import rankdata

from insconv.plots import pyplot

DEFAULT_BINS = 10


def auroc(prob: np.ndarray, target: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties counted half); NaN without both classes."""
    pos = target.astype(bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(prob)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


class UncertaintyCalibration:
    """Accumulates (probability, label) pairs of partial voxels; :meth:`compute` summarises them.

    Args:
        thetas: selection thresholds to report (fraction selected, recall and precision).
        bins: equal-width probability bins of the reliability curve.
    """

    def __init__(self, thetas: Sequence[float] = (0.4,), bins: int = DEFAULT_BINS) -> None:
        if bins < 1:
            raise ValueError(f"bins: must be >= 1, got {bins}")
        self.thetas = tuple(float(t) for t in thetas)
        self.bins = int(bins)
        self._prob: list[np.ndarray] = []
        self._target: list[np.ndarray] = []

    def add(self, prob: Any, target: Any) -> None:
        """prob float [N] in [0, 1]; target bool / 0-1 [N]."""
        p = np.asarray(prob.detach().cpu() if hasattr(prob, "detach") else prob, np.float64).reshape(-1)
        t = np.asarray(target.detach().cpu() if hasattr(target, "detach") else target).reshape(-1).astype(bool)
        if p.shape != t.shape:
            raise ValueError(f"prob / target: {p.shape[0]} vs {t.shape[0]} entries")
        if p.size and (p.min() < 0 or p.max() > 1):
            raise ValueError("prob: values must lie in [0, 1]")
        self._prob.append(p)
        self._target.append(t)

    def __len__(self) -> int:
        return sum(p.size for p in self._prob)

    def compute(self) -> dict[str, Any]:
        """auroc, pos_rate, mean_prob, ece (expected calibration error over the bins), bins
        (lo, hi, count, mean_prob, pos_rate) and per theta: selected, recall, precision."""
        p = np.concatenate(self._prob) if self._prob else np.zeros(0)
        t = np.concatenate(self._target) if self._target else np.zeros(0, bool)
        n = p.size
        out: dict[str, Any] = {"voxels": int(n), "auroc": auroc(p, t) if n else float("nan"),
                               "pos_rate": float(t.mean()) if n else float("nan"),
                               "mean_prob": float(p.mean()) if n else float("nan")}  # fmt: skip
        edges = np.linspace(0.0, 1.0, self.bins + 1)
        idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, self.bins - 1)
        bins, ece = [], 0.0
        for b in range(self.bins):
            sel = idx == b
            c = int(sel.sum())
            mp = float(p[sel].mean()) if c else float("nan")
            pr = float(t[sel].mean()) if c else float("nan")
            if c:
                ece += c / n * abs(mp - pr)
            bins.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": c, "mean_prob": mp, "pos_rate": pr})
        out["ece"] = float(ece) if n else float("nan")
        out["bins"] = bins
        sel_rows = {}
        for th in self.thetas:
            s = p > th
            tp = int((s & t).sum())
            sel_rows[f"{th:g}"] = {"selected": float(s.mean()) if n else float("nan"),
                                   "recall": tp / int(t.sum()) if t.any() else float("nan"),
                                   "precision": tp / int(s.sum()) if s.any() else float("nan")}  # fmt: skip
        out["theta"] = sel_rows
        return out


def plot_reliability(results: dict[str, dict[str, Any]], path: str | Path) -> None:
    """PNG: fraction positive against mean predicted probability per bin, one curve per entry
    of ``results`` (e.g. completeness levels; values from :meth:`UncertaintyCalibration.compute`),
    with the diagonal and the bin counts below."""
    plt = pyplot()

    fig, (ax, axc) = plt.subplots(2, 1, figsize=(5.5, 6.5), dpi=110, sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})  # fmt: skip
    ax.plot([0, 1], [0, 1], ":", color="grey", label="calibrated")
    for name, r in results.items():
        pts = [(b["mean_prob"], b["pos_rate"]) for b in r["bins"] if b["count"]]
        if pts:
            ax.plot(*zip(*pts), marker="o", ms=3,
                    label=f"{name}: AUROC {r['auroc']:.2f}, positives {100 * r['pos_rate']:.0f} %")  # fmt: skip
        centres = [(b["lo"] + b["hi"]) / 2 for b in r["bins"]]
        axc.plot(centres, [b["count"] for b in r["bins"]], marker=".", label=name)
    for th in next(iter(results.values()), {}).get("theta", {}):
        ax.axvline(float(th), color="black", lw=0.8, ls="--")
    ax.set_ylabel("fraction positive (output still changes)")
    ax.set_title("uncertainty head reliability (partial scenes)")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    axc.set_yscale("log")
    axc.set_xlabel("predicted probability")
    axc.set_ylabel("voxels")
    axc.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
