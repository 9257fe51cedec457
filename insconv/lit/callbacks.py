"""Callbacks: per-process torch CPU threads (also inside ddp_spawn workers); learning curves
(a log line per validation, a CSV history and a PNG in the run directory)."""

from __future__ import annotations

import csv
import logging
import os
from pathlib import Path

import torch
from lightning.pytorch import Callback, LightningModule, Trainer

from insconv.plots import pyplot

log = logging.getLogger(__name__)

CURVE_METRICS = ("train/miou", "train/semantic_epoch", "train/total_epoch", "val/miou", "val/oacc",
                 "val/ap", "val/ap50", "val/semantic", "val/total", "val/unc_auroc")  # fmt: skip
PERCENT_METRICS = ("miou", "oacc", "ap", "ap50", "ap25")


class TorchThreads(Callback):
    """Set ``torch.set_num_threads`` in every training process at setup.

    ``threads=None`` leaves a single process alone and gives each of several CPU processes on
    one machine ``cpu_count // processes`` threads (2 ddp_spawn workers on 2 cores: 1 each),
    since oversubscribed intra-op threads slow sparse scatter/gather badly.
    """

    def __init__(self, threads: int | None = None) -> None:
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads: must be >= 1 or None, got {threads}")
        self.threads = None if threads is None else int(threads)

    def resolved(self, trainer: Trainer) -> int | None:
        if self.threads is not None:
            return self.threads
        procs = int(getattr(trainer, "num_devices", 1) or 1)
        if procs > 1 and trainer.strategy.root_device.type == "cpu":
            return max(1, (os.cpu_count() or 1) // procs)
        return None

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        n = self.resolved(trainer)
        if n is not None:
            torch.set_num_threads(n)


class LearningCurves(Callback):
    """After every validated epoch: one log line with its train / val figures, the history in
    ``<dirpath>/metrics_history.csv`` (one row per validated epoch) and ``learning_curves.png``
    (train / val mIoU and val AP@50 against the epoch; val semantic loss on a second axis).

    A row is written once the epoch's training metrics exist too (Lightning aggregates them
    after validation): at the next epoch's start, or at the end of training.

    Args:
        dirpath: output folder (the run directory).
        metrics: logged names kept in the history (absent ones are left empty).
    """

    def __init__(self, dirpath: str, metrics: tuple[str, ...] | list[str] = CURVE_METRICS) -> None:
        self.dirpath = Path(dirpath)
        self.metrics = tuple(metrics)
        self.rows: list[dict[str, float]] = []
        self._pending: int | None = None

    def state_dict(self) -> dict:
        return {"rows": [dict(r) for r in self.rows]}

    def load_state_dict(self, state_dict: dict) -> None:
        self.rows = [dict(r) for r in state_dict.get("rows", [])]

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit":
            self._pending = trainer.current_epoch + 1

    def on_train_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._record(trainer)

    def on_train_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._record(trainer)

    def _record(self, trainer: Trainer) -> None:
        epoch, self._pending = self._pending, None
        if epoch is None or not trainer.is_global_zero:
            return
        m = trainer.callback_metrics
        row = {"epoch": float(epoch), "step": float(trainer.global_step)}
        row.update({k: float(m[k]) for k in self.metrics if k in m})
        self.rows = [r for r in self.rows if r["epoch"] < row["epoch"]] + [row]
        log.info("epoch %d: %s", epoch, "  ".join(f"{k} {_fmt(k, row[k])}" for k in self.metrics if k in row))
        self.dirpath.mkdir(parents=True, exist_ok=True)
        write_history(self.dirpath / "metrics_history.csv", self.rows, ("epoch", "step", *self.metrics))
        plot_learning_curves(self.rows, self.dirpath / "learning_curves.png")


def _fmt(name: str, value: float) -> str:
    return f"{100 * value:.1f} %" if name.split("/")[-1] in PERCENT_METRICS else f"{value:.3f}"


def write_history(path: Path, rows: list[dict[str, float]], columns: tuple[str, ...]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), restval="")
        w.writeheader()
        w.writerows(rows)


def plot_learning_curves(rows: list[dict[str, float]], path: Path) -> None:
    """PNG of train / val mIoU and val AP@50 (%, left axis) and val semantic loss (right axis)."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for key, label, style in (("train/miou", "train mIoU (augmented crops)", "-"),
                              ("val/miou", "val mIoU", "-"), ("val/ap50", "val AP@50", "--")):  # fmt: skip
        pts = [(r["epoch"], 100 * r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts), style, marker="o", ms=3, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("%")
    ax.grid(alpha=0.3)
    pts = [(r["epoch"], r["val/semantic"]) for r in rows if "val/semantic" in r]
    lines, labels = ax.get_legend_handles_labels()
    if pts:
        ax2 = ax.twinx()
        ax2.plot(*zip(*pts), ":", color="grey", label="val cross-entropy")
        ax2.set_ylabel("cross-entropy")
        l2, lb2 = ax2.get_legend_handles_labels()
        lines, labels = lines + l2, labels + lb2
    ax.legend(lines, labels, loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
