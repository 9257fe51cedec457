"""Files written by online runs: json summary, per-frame CSV, markdown tables, PNG plots,
coloured PLYs."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from insconv.data.datasets.ply import write_ply
from insconv.data.labels import colorize, instance_colors
from insconv.json_io import write_json
from insconv.online.pipeline import STAGES, ScenePrediction
from insconv.plots import pyplot

TABLE3_STAGES = (("network", "Network"), ("clustering", "Clust."), ("fusion", "Fusion"), ("semantic", "Sem."))


@dataclass(frozen=True)
class Spread:
    """One quantity measured over repeats (training seeds): a table cell ``mean +- std``."""

    values: tuple[float, ...]

    @classmethod
    def of(cls, values: Iterable[Any]) -> Spread:
        """The defined values (None and NaN dropped)."""
        return cls(tuple(float(v) for v in values if v is not None and not math.isnan(float(v))))

    @property
    def mean(self) -> float | None:
        return float(np.mean(self.values)) if self.values else None

    @property
    def std(self) -> float | None:
        """Sample standard deviation (ddof 1); None under two values."""
        return float(np.std(self.values, ddof=1)) if len(self.values) > 1 else None

    @property
    def sem(self) -> float | None:
        """Standard error of the mean; None under two values."""
        return None if self.std is None else self.std / math.sqrt(len(self.values))

    def text(self, digits: int = 1) -> str:
        if not self.values:
            return "-"
        if self.std is None:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} +- {self.std:.{digits}f}"


def fmt(v: Any, digits: int = 1) -> str:
    """A table cell: numbers rounded, None / NaN as '-', a :class:`Spread` as mean +- std."""
    if isinstance(v, Spread):
        return v.text(digits)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return f"{float(v):.{digits}f}"
    return str(v)


def md_table(headers: Sequence[str], rows: Iterable[Sequence[Any]], digits: int = 1) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(v, digits) for v in r) + " |")
    return "\n".join(lines) + "\n"


def write_prediction_plys(pred: ScenePrediction, voxel_size: float, out_dir: Path, name: str) -> list[Path]:
    """``<name>_semantic.ply`` and ``<name>_instance.ply``: voxel centres coloured by the
    predicted class (ScanNet palette) and by instance; vertex properties ``label`` and
    ``instance`` carry the raw predictions."""
    xyz = pred.grid.astype(np.float32) * np.float32(voxel_size)
    out = []
    for kind, rgb in (("semantic", colorize(pred.semantic)), ("instance", instance_colors(pred.instance))):
        path = Path(out_dir) / f"{name}_{kind}.ply"
        write_ply(path, {
            "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
            "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
            "label": pred.semantic.astype(np.int32), "instance": pred.instance.astype(np.int32),
        }, comments=[f"insconv online prediction ({kind})"])  # fmt: skip
        out.append(path)
    return out


def timing_rows(timings: Mapping[str, Mapping[str, Any]]) -> list[list[Any]]:
    """Table-3 rows ``[method, network, clust., fusion, sem., tsdf, selection, refresh, total, FPS,
    points]`` from ``{method: timing_summary}``."""
    rows = []
    for label, t in timings.items():
        if not t.get("frames"):
            continue
        s = t["stages_ms"]
        rows.append([label, s["network"], s["clustering"], s["fusion"], s["semantic"], s["tsdf"],
                     s["selection"], s["refresh"], t["segmentation_ms"], t["segmentation_fps"],
                     t["network_fps"], t["points"]])  # fmt: skip
    return rows


TIMING_HEADERS = ["method", "Network (ms)", "Clust. (ms)", "Fusion (ms)", "Sem. (ms)", "TSDF (ms)",
                  "Select (ms)", "Refresh (ms)", "Seg. total (ms)", "FPS (sem+inst)", "FPS (network)",
                  "points/frame"]  # fmt: skip


def _save_figure(fig, path: Path) -> Path:
    """Lay out ``fig``, write it to ``path`` (parents created, 120 dpi, cropped to what is drawn,
    a legend outside the axes included) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    pyplot().close(fig)
    return path


CURVE_METRICS = ("miou", "ap50")
"""Metrics of the run report's accuracy-vs-frames panels."""


def plot_curves(series: Mapping[str, Sequence[Mapping[str, Any]]], metrics: Sequence[str], path: Path,
                title: str = "") -> Path:
    """One panel per metric of ``{method: [{frame, <metric>...}]}`` against frames integrated."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 3.4), squeeze=False)
    colors = plt.get_cmap("tab20").colors  # 20 distinct colours, then dashed lines
    for ax, m in zip(axes[0], metrics):
        for i, (label, pts) in enumerate(series.items()):
            xs = [p["frame"] + 1 for p in pts if p.get(m) is not None]
            ys = [p[m] for p in pts if p.get(m) is not None]
            if xs:
                ax.plot(xs, ys, marker="o", ms=2.5, label=label, color=colors[(2 * i) % 20 + (i // 10) % 2],
                        linestyle="-" if i < 20 else "--")  # fmt: skip
        ax.set_xlabel("frames integrated")
        ax.set_ylabel(m)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:  # right of the panels, not over the curves (the saved image is cropped to include it)
        fig.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return _save_figure(fig, path)


def plot_timing_bars(timings: Mapping[str, Mapping[str, Any]], path: Path, title: str = "") -> Path:
    """Stacked per-stage mean ms per frame, one bar per method."""
    plt = pyplot()
    labels = [k for k, t in timings.items() if t.get("frames")]
    stages = ("tsdf", "selection", "network", "refresh", "clustering", "fusion", "semantic")
    fig, ax = plt.subplots(figsize=(max(4.0, 1.1 * len(labels) + 2), 3.6))
    bottom = np.zeros(len(labels))
    for s in stages:
        vals = np.array([timings[k]["stages_ms"][s] for k in labels])
        ax.bar(labels, vals, bottom=bottom, label=s)
        bottom += vals
    ax.set_ylabel("ms per frame")
    ax.tick_params(axis="x", rotation=30)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    return _save_figure(fig, path)


def metrics_rows(runs: Mapping[str, Any]) -> list[list[Any]]:
    """``[method, mIoU, mAcc, AP, AP50, AP25, AP50 any class, FPS, points/frame, skipped]`` per
    method run."""
    rows = []
    for label, run in runs.items():
        m, t = run.metrics, run.timing
        rows.append([label, m.get("miou"), m.get("macc"), m.get("ap"), m.get("ap50"), m.get("ap25"),
                     m.get("ap50_any"), t.get("segmentation_fps"), t.get("points"), run.skipped])  # fmt: skip
    return rows


METRIC_HEADERS = ["method", "mIoU", "mAcc", "AP", "AP50", "AP25", "AP50 any class", "FPS", "points/frame",
                  "skipped frames"]
VERTEX_HEADERS = ["method", "mIoU", "mAcc", "oAcc", "AP", "AP50", "AP25"]


def vertex_rows(runs: Mapping[str, Any]) -> list[list[Any]]:
    """``[method, mIoU, mAcc, oAcc, AP, AP50, AP25]`` on the scan meshes' vertices, per method
    run that has them."""
    return [[label, *(run.vertex_metrics.get(k) for k in ("miou", "macc", "oacc", "ap", "ap50", "ap25"))]
            for label, run in runs.items() if run.vertex_metrics]  # fmt: skip


def drift_rows(runs: Mapping[str, Any]) -> list[list[Any]]:
    """One row per drift measurement: method, scene, frame, kind, MSE (x1e-3) all / updated,
    KL (x1e-3), changed argmax (%)."""
    rows = []
    for label, run in runs.items():
        for d in run.drift():
            rows.append([label, d["scene"], d["frame"], d["kind"], 1e3 * d["all"]["mse"],
                         1e3 * d["updated"]["mse"], 1e3 * d["all"].get("kl", float("nan")),
                         100 * d["all"].get("changed_argmax", float("nan"))])  # fmt: skip
    return rows


DRIFT_HEADERS = ["method", "scene", "frame", "when", "MSE all (1e-3)", "MSE updated (1e-3)",
                 "KL all (1e-3)", "argmax changed (%)"]  # fmt: skip


FRAME_COLUMNS = ("method", "scene", "frame", "voxels", "changed", "new", "points", "added", "context",
                 "dropped", "updated", "instances", "image2d_pixels", "refreshed", *(f"{s}_ms" for s in STAGES),
                 "total_ms")  # fmt: skip
"""Columns of ``frames.csv``: counts in voxels (``points``: the network's input; ``image2d_pixels``:
pixels the 2D network computed), times in ms."""


def write_frame_table(runs: Mapping[str, Any], path: Path) -> None:
    """One CSV row per processed frame of every method and sequence (:data:`FRAME_COLUMNS`)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FRAME_COLUMNS)
        for label, run in runs.items():
            for seq in run.results:
                for r in seq.records:
                    w.writerow([label, seq.name, r.index, r.num_voxels, r.num_changed, r.num_new, r.num_input,
                                r.num_added, r.num_context, r.num_dropped, r.num_updated, r.num_instances,
                                r.image2d_pixels, int(r.refreshed),
                                *(f"{1e3 * r.timings.get(s, 0.0):.3f}" for s in STAGES), f"{1e3 * r.total_time:.3f}"])


def write_run_report(runs: Mapping[str, Any], out_dir: Path, config: Mapping[str, Any] | None = None,
                     title: str = "Online segmentation") -> dict[str, Any]:
    """Write ``metrics.json``, ``frames.csv``, ``report.md``, ``curves.png`` and ``timing.png``
    for method runs (``{label: MethodRun}``); returns the json content."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {"methods": {k: r.summary() for k, r in runs.items()}, "config": config or {}}
    write_json(out_dir / "metrics.json", summary)
    write_frame_table(runs, out_dir / "frames.csv")
    timings = {k: r.timing for k, r in runs.items()}
    curves = {k: r.curve() for k, r in runs.items()}
    have_curves = any(p.get(m) is not None for pts in curves.values() for p in pts for m in CURVE_METRICS)
    if have_curves:
        plot_curves(curves, CURVE_METRICS, out_dir / "curves.png", title)
    if any(t.get("frames") for t in timings.values()):
        plot_timing_bars(timings, out_dir / "timing.png", title)

    md = [f"# {title}\n"]
    first = next(iter(runs.values()), None)
    if first is not None:
        scenes = [r.name for r in first.results]
        md.append(f"Scenes ({len(scenes)}): {', '.join(scenes)}.\n")
    md.append("## Final scene, voxels\n")
    md.append("Scored on the reconstructed voxels (our protocol: only what the trajectory observed; instances "
              "of at least `online.eval.min_region_size` voxels).\n")
    labelled = any(r.metrics.get("miou") is not None for r in runs.values())
    if not labelled:
        md.append("No ground truth (`online.eval.labels=false`, or no labelled mesh): accuracy is not "
                  "measured; predictions, timings and drift only.\n")
    md.append(md_table(METRIC_HEADERS, metrics_rows(runs)))
    vertex = vertex_rows(runs)
    if vertex:
        md.append("\n## Final scene, mesh vertices (ScanNet benchmark protocol)\n")
        md.append("The same predictions on every vertex of each scene's `_vh_clean_2.ply` (nearest voxel, as the "
                  "submission files carry them; vertices the trajectory never observed are scored too), "
                  "instances of at least 100 vertices: what the ScanNet benchmark would report.\n")
        md.append(md_table(VERTEX_HEADERS, vertex))
    if labelled:
        md.append("\n## Per-class IoU (%)\n")
        names = list(first.metrics.get("iou", {}))
        md.append(md_table(["class", *runs], [[n, *(r.metrics["iou"].get(n) for r in runs.values())] for n in names]))
    md.append("\n## Stage timings per frame (paper Table 3)\n")
    md.append(md_table(TIMING_HEADERS, timing_rows(timings)))
    if any(r.drift() for r in runs.values()):
        md.append("\n## Error against a full forward (drift; refresh resets it)\n")
        md.append(md_table(DRIFT_HEADERS, drift_rows(runs), digits=3))
    scenes_skipped = first.skipped_scenes if first is not None else {}
    if scenes_skipped:
        md.append(f"\n## Skipped scenes: {len(scenes_skipped)}\n")
        md.append(md_table(["scene", "reason"], list(scenes_skipped.items())))
    frames_skipped: dict[tuple[str, int], dict[str, Any]] = {}  # (scene, frame) -> file, reason, methods
    for k, r in runs.items():
        for sr in r.results:
            for f in sr.skipped:
                row = frames_skipped.setdefault((sr.name, f["frame"]),
                                                {"file": f.get("file", f["frame"]), "reason": f["reason"],
                                                 "methods": []})  # fmt: skip
                row["methods"].append(k)
    md.append(f"\n## Skipped frames: {len(frames_skipped)}\n")
    if frames_skipped:
        rows = [(scene, frame, v["file"], "all" if len(v["methods"]) == len(runs) else ", ".join(v["methods"]),
                 v["reason"])
                for (scene, frame), v in frames_skipped.items()]  # fmt: skip
        md.append(md_table(["scene", "frame", "file", "methods", "reason"], rows))
    mem = []
    for k, r in runs.items():
        for s in r.results:
            if s.memory:
                _, voxels, state, tsdf, rss = s.memory[-1]
                mem.append((k, s.name, voxels, state / max(voxels, 1), tsdf / 2**20, rss / 2**20))
    if mem:
        md.append("\n## State memory at the end\n")
        md.append(md_table(["method", "scene", "voxels", "state bytes / voxel", "TSDF blocks (MiB)",
                            "process RSS (MiB)"], mem))
    if have_curves:
        md.append("\n![mIoU / AP50 vs frames](curves.png)\n")
    md.append("\n![stage timings](timing.png)\n")
    (out_dir / "report.md").write_text("\n".join(md))
    return summary
