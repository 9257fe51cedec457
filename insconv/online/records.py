"""What a run of the online pipeline records per sequence (:class:`SequenceResult`): frame
records, skipped frames, the metric curve, memory, the final scene's metrics; stage-timing
summaries and per-frame prediction files."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from insconv.online.pipeline import (
    STAGES,
    FrameRecord,
    ScenePrediction,
)


@dataclass
class SequenceResult:
    """Everything recorded for one sequence."""

    name: str
    method: str
    frames_total: int
    records: list[FrameRecord] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    curve: list[dict[str, Any]] = field(default_factory=list)  # per-frame metrics
    memory: list[tuple[int, int, int, int, int]] = field(default_factory=list)  # frame, voxels, state / TSDF bytes, RSS
    final: dict[str, Any] = field(default_factory=dict)
    prediction: ScenePrediction | None = None
    wall_seconds: float = 0.0

    def timing(self) -> dict[str, Any]:
        """Mean stage times (ms), FPS and input sizes over the processed frames."""
        return timing_summary(self.records)

    def drift(self) -> list[dict[str, Any]]:
        """Error vs a full forward, per measured frame: ``{frame, kind, all, updated}``."""
        out = []
        for r in self.records:
            for kind, err in r.drift.items():
                out.append({"frame": r.index, "kind": kind, **err})
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no per-voxel arrays)."""
        return {
            "scene": self.name,
            "method": self.method,
            "frames": self.frames_total,
            "processed": len(self.records),
            "skipped": len(self.skipped),
            "skipped_frames": self.skipped,
            "final": self.final,
            "timing": self.timing(),
            "curve": self.curve,
            "drift": self.drift(),
            "memory": [{"frame": f, "voxels": v, "bytes": b, "tsdf_bytes": t, "rss": r}
                       for f, v, b, t, r in self.memory],
            "wall_seconds": self.wall_seconds,
            "unpredicted_voxels": 0 if self.prediction is None else self.prediction.num_unpredicted,
        }


def timing_summary(records: Sequence[FrameRecord]) -> dict[str, Any]:
    """Per-stage mean ms, ``total_ms``, ``network_ms`` (network + refresh), ``fps`` (joint
    semantic + instance), ``network_fps``, mean ``points`` (network input voxels) per frame."""
    recs = [r for r in records if r.timings]
    if not recs:
        return {"frames": 0}
    ms = {s: 1000.0 * float(np.mean([r.timings.get(s, 0.0) for r in recs])) for s in STAGES}
    total = 1000.0 * float(np.mean([r.total_time for r in recs]))
    net = ms["network"] + ms["refresh"]
    return {
        "frames": len(recs),
        "stages_ms": ms,
        "total_ms": total,
        "network_ms": net,
        "segmentation_ms": total - ms["tsdf"],
        "fps": 1000.0 / total if total > 0 else None,
        "segmentation_fps": 1000.0 / (total - ms["tsdf"]) if total - ms["tsdf"] > 0 else None,
        "network_fps": 1000.0 / net if net > 0 else None,
        "points": float(np.mean([r.num_input for r in recs])),
        "updated": float(np.mean([r.num_updated for r in recs])),
        "changed": float(np.mean([r.num_changed for r in recs])),
        "refreshes": int(sum(r.refreshed for r in recs)),
    }


def rss_bytes() -> int:
    """Resident set size of this process (0 where /proc is unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def save_frame_prediction(path: Path, pred: ScenePrediction, frame: int) -> None:
    """Per-frame prediction file: grid, semantic, instance (npz)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, frame=frame, grid=pred.grid, semantic=pred.semantic, instance=pred.instance)
