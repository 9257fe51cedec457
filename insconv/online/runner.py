"""Run the online pipeline over RGB-D sequences and evaluate it (no Hydra, no Lightning).

:func:`run_sequence` feeds one sequence frame by frame through an
:class:`~insconv.online.pipeline.OnlinePipeline`: a frame that cannot be read (missing or
corrupt file, non-finite or non-rigid pose) or has no valid depth is skipped with a
:class:`SkippedFrameWarning` naming it and counted. Per-frame metrics (every ``eval_every``
frames), drift around refreshes, stage timings, input sizes and state memory are recorded;
the final scene is evaluated at the end. :class:`SceneEvaluator` accumulates scenes for
data-set level numbers (mIoU / mAcc / per-class IoU from one confusion matrix, ScanNet AP).

Sequences come from a ScanNet v2 layout root (real ScanNet or our synthetic rooms written in
that layout) via :func:`dataset_sequences`, as :class:`SceneSource` entries read when their turn
comes: a scene whose files cannot be read is skipped with a :class:`SkippedSceneWarning` naming
the file and field, counted, and the run goes on with the next one (memory holds one scene's
mesh at a time).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.labels import NUM_CLASSES, SCANNET20_CLASSES, THING_CLASSES
from insconv.data.recon.tsdf import check_frame_input
from insconv.data.scene import FrameSequence, SkippedFrameWarning, frame_label
from insconv.metrics.instance_ap import BENCHMARK_MIN_REGION_VERTICES, InstanceAPEvaluator
from insconv.metrics.semantic import confusion_matrix, scores_from_confusion
from insconv.metrics.submission import write_instance_submission, write_semantic_submission
from insconv.online.pipeline import (
    METHODS,
    STAGES,
    FrameRecord,
    OnlinePipeline,
    ScenePrediction,
)


class SkippedSceneWarning(UserWarning):
    """A scene was skipped (its mesh, annotations or frames could not be read)."""


@dataclass
class SequenceInput:
    """One sequence to run: frames, optional ground-truth label transfer, optional mesh.

    labeler: points float32 [N,3] -> (semantic [N], instance [N], distance [N]) (see
    :class:`insconv.data.recon.tsdf.MeshLabeler`). mesh_vertices: float32 [V,3], needed for
    the ScanNet submission export (labels are transferred from voxels to vertices).
    mesh_labels: (semantic int64 [V], instance int64 [V]) of those vertices, for the
    benchmark-protocol metrics on the mesh.
    """

    name: str
    frames: FrameSequence
    labeler: Callable | None = None
    mesh_vertices: np.ndarray | None = None
    mesh_labels: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class SceneSource:
    """A sequence read when its turn comes: ``load()`` -> :class:`SequenceInput`, raising
    ``ValueError`` naming the file and field when the scene's files cannot be read."""

    name: str
    load: Callable[[], SequenceInput]


def dataset_sequences(
    root: str | Path,
    split: str | None = "val",
    scenes: Sequence[str] | None = None,
    frame_step: int = 1,
    max_frames: int | None = None,
    label_tolerance: float = 0.1,
    labels: bool = True,
    require_mesh: bool = False,
) -> list[SceneSource]:
    """Sequences of a ScanNet v2 layout root (``scans/<scene>/``: exported frames or ``<scene>.sens``).

    Args:
        root: data set folder; split: split file to read (``None``: every scan found).
        scenes: restrict to these scene names (in this order).
        frame_step, max_frames: frame subsampling (see :class:`insconv.data.datasets.scannet.ScanNetFrames`).
        label_tolerance: maximum voxel-to-mesh distance (m) for ground-truth label transfer.
        labels: transfer ground truth from the labelled mesh; False for unlabelled scans (the
            mesh, when present, is still read for the submission export).
        require_mesh: a scene without a readable mesh fails to load (the submission export
            needs it) instead of running without one.

    Raises ``ValueError`` (naming the folder) for a missing root or split file; a scene's own
    files are read by its source's ``load()``.
    """
    ds = ScanNetDataset(root, split=split)
    names = list(scenes) if scenes else list(ds)
    if not names:
        raise ValueError(f"{root}: no scenes in split {split!r}")

    def load(name: str) -> SequenceInput:
        frames = ds.frames(name, frame_step=frame_step, max_frames=max_frames)
        labeler = vertices = mesh_labels = None
        if labels:
            mesh = ds.mesh(name)
            labeler = mesh.labeler(label_tolerance)
            vertices, mesh_labels = mesh.vertices, (mesh.semantic, mesh.instance)
        else:
            try:
                vertices = ds.mesh(name, labels=False).vertices
            except ValueError as e:  # exported frames without a mesh: no submission export
                if require_mesh:
                    raise ValueError(f"{e} (the submission export needs the scene's mesh)") from None
        return SequenceInput(name, frames, labeler, vertices, mesh_labels)

    return [SceneSource(name, lambda name=name: load(name)) for name in names]


def load_sequence(item: SequenceInput | SceneSource) -> SequenceInput:
    """``item`` itself, or its source loaded."""
    return item.load() if isinstance(item, SceneSource) else item


# ---------------------------------------------------------------------------------- metrics
def _nan_to_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


class SceneEvaluator:
    """Semantic and instance metrics over one or more predicted scenes, on their voxels
    (:meth:`add`) or on their scan meshes' vertices (:meth:`add_on_vertices`, the ScanNet
    benchmark's protocol with ``min_region_size`` :data:`BENCHMARK_MIN_REGION_VERTICES`).

    Args:
        num_classes: semantic classes (ScanNet-20).
        min_region_size: smallest evaluated instance, in the points scored (ScanNet: 100 mesh
            vertices; voxels at 5 cm are much coarser).
        class_names: names by class id.
    """

    def __init__(self, num_classes: int = NUM_CLASSES, min_region_size: int = 10,
                 class_names: Sequence[str] = SCANNET20_CLASSES) -> None:
        self.num_classes = num_classes
        self.class_names = list(class_names)
        self.confmat = torch.zeros(num_classes, num_classes, dtype=torch.int64)
        self.ap = InstanceAPEvaluator(
            thing_classes=THING_CLASSES, min_region_size=min_region_size, class_names=self.class_names
        )
        # class-agnostic: every thing class counts as one, so masks are scored apart from labels
        self.ap_any = InstanceAPEvaluator(thing_classes=THING_CLASSES[:1], min_region_size=min_region_size)

    def add(self, pred: ScenePrediction) -> None:
        """Add one scene's predictions (``pred.semantic`` / ``pred.instance`` over its voxels)."""
        self._add(pred.semantic, pred.gt_semantic, pred.gt_instance, pred.instance_masks(), pred.instance_labels,
                  pred.instance_scores)  # fmt: skip

    def add_on_vertices(self, pred: ScenePrediction, vertices: np.ndarray, gt_semantic: np.ndarray,
                        gt_instance: np.ndarray, voxel_size: float) -> None:  # fmt: skip
        """Add one scene's predictions transferred to its mesh vertices ``[V, 3]`` (nearest voxel
        centre, as the submission export writes them: every vertex, observed or not, carries a
        label) against the vertices' ground truth ``gt_semantic`` / ``gt_instance`` ``[V]``."""
        sem, masks, labels, scores = prediction_on_vertices(pred, vertices, voxel_size)
        self._add(sem, np.asarray(gt_semantic, np.int64), np.asarray(gt_instance, np.int64), masks, labels, scores)

    def _add(self, semantic: np.ndarray, gt_semantic: np.ndarray, gt_instance: np.ndarray, masks: np.ndarray,
             labels: np.ndarray, scores: np.ndarray) -> None:  # fmt: skip
        self.confmat += confusion_matrix(torch.from_numpy(semantic), torch.from_numpy(gt_semantic), self.num_classes)
        self.ap.add_scene(gt_semantic, gt_instance, masks, labels, scores)
        gt_any, pred_any = (np.where(np.isin(lab, THING_CLASSES), THING_CLASSES[0], lab)
                            for lab in (gt_semantic, labels))
        self.ap_any.add_scene(gt_any, gt_instance, masks, pred_any, scores)

    def compute(self) -> dict[str, Any]:
        """``miou``, ``macc``, ``oacc``, ``ap``, ``ap50``, ``ap25``, their class-agnostic
        ``ap_any``, ``ap50_any``, ``ap25_any`` (every thing class as one: mask quality apart
        from labels) (percent, None when undefined), ``iou`` / ``acc`` / ``ap_per_class``:
        {class name: percent or None}."""
        s = scores_from_confusion(self.confmat)
        a = self.ap.compute()
        a_any = self.ap_any.compute()
        pct = lambda v: _nan_to_none(100.0 * float(v))  # noqa: E731
        return {
            "miou": pct(s["miou"]),
            "macc": pct(s["macc"]),
            "oacc": pct(s["oacc"]),
            "ap": pct(a["ap"]),
            "ap50": pct(a["ap50"]),
            "ap25": pct(a["ap25"]),
            "ap_any": pct(a_any["ap"]),
            "ap50_any": pct(a_any["ap50"]),
            "ap25_any": pct(a_any["ap25"]),
            "iou": {n: pct(v) for n, v in zip(self.class_names, s["iou"].tolist())},
            "acc": {n: pct(v) for n, v in zip(self.class_names, s["acc"].tolist())},
            "ap_per_class": {v["name"]: {k: pct(v[k]) for k in ("ap", "ap50", "ap25")}
                             for v in a["per_class"].values()},
        }


CURVE_SCALARS = ("miou", "macc", "ap", "ap50", "ap25")
"""Scalar metrics of a per-frame curve point (each point also has the per-class ``iou``)."""


def _mean_defined(values: Iterable[float | None]) -> float | None:
    """Mean of the values that are not None (None when there are none)."""
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate_prediction(pred: ScenePrediction, min_region_size: int = 10) -> dict[str, Any]:
    """Metrics of one scene (see :meth:`SceneEvaluator.compute`)."""
    ev = SceneEvaluator(min_region_size=min_region_size)
    ev.add(pred)
    return ev.compute()


# ----------------------------------------------------------------------------------- running
@dataclass
class RunSettings:
    """How a sequence is run and recorded.

    eval_every: per-frame metrics every k processed frames (0 = final scene only).
    save_every: write per-frame predictions every k processed frames (0 = never) under
    ``out_dir/frames/<scene>/``. max_frames: stop after this many frames. progress: tqdm bar.
    min_region_size: smallest evaluated instance (voxels).
    """

    eval_every: int = 0
    save_every: int = 0
    max_frames: int | None = None
    progress: bool = True
    min_region_size: int = 10
    out_dir: Path | None = None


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


def run_sequence(pipeline: OnlinePipeline, seq: SequenceInput, settings: RunSettings | None = None,
                 position: int = 0) -> SequenceResult:
    """Run ``pipeline`` over every frame of ``seq`` and evaluate the final scene."""
    label = pipeline.config.label
    return run_interleaved({label: pipeline}, seq, settings, position)[label]


def run_interleaved(pipelines: Mapping[str, OnlinePipeline], seq: SequenceInput,
                    settings: RunSettings | None = None, position: int = 0) -> dict[str, SequenceResult]:
    """Run several pipelines over ``seq`` in lockstep: every pipeline processes frame ``i``
    before any processes frame ``i + 1`` (frames are read once), so a change of machine load
    during the run affects every method alike. Returns ``{label: SequenceResult}``."""
    st = settings or RunSettings()
    frames = seq.frames
    n = len(frames) if st.max_frames is None else min(len(frames), st.max_frames)
    results = {}
    for label, pipe in pipelines.items():
        pipe.labeler = seq.labeler
        pipe.reset()
        results[label] = SequenceResult(seq.name, label, n)
    it: Any = range(n)
    bar = None
    if st.progress:
        desc = f"{next(iter(pipelines)) if len(pipelines) == 1 else f'{len(pipelines)} methods'} {seq.name}"
        bar = tqdm(it, desc=desc, unit="frame", position=position, leave=False)
        it = bar
    t0 = time.perf_counter()
    for i in it:
        fid = frames.frame_id(i)
        where = frame_label(seq.name, i, fid)
        try:
            pose, fr = frames.pose(i), frames.frame(i)
        except (ValueError, OSError) as e:
            warnings.warn(f"skipping {where}: {e}", SkippedFrameWarning, stacklevel=2)
            for res in results.values():
                res.skipped.append({"frame": i, "file": fid, "reason": str(e)})
            continue
        for label, pipe in pipelines.items():
            res = results[label]
            try:
                check_frame_input(fr.depth, pose, pipe.recon_config, where)
            except ValueError as e:
                if label == next(iter(pipelines)):
                    warnings.warn(f"skipping {where}: {e}", SkippedFrameWarning, stacklevel=2)
                res.skipped.append({"frame": i, "file": fid, "reason": str(e)})
                continue
            rec = pipe.process(fr.depth, fr.color, frames.intrinsic, pose, i, where)
            _record(res, rec, pipe, st, i)
        if bar is not None:
            last = results[next(iter(pipelines))].records
            if last:
                bar.set_postfix(vox=last[-1].num_voxels, pts=last[-1].num_input, ms=f"{1000 * last[-1].total_time:.0f}")
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    for label, pipe in pipelines.items():
        res = results[label]
        res.wall_seconds = wall
        pipe.finish(res.records[-1] if res.records else None)
        if len(pipe.scene):
            res.prediction = pipe.predictions()
            res.final = evaluate_prediction(res.prediction, st.min_region_size)
    return results


def _record(res: SequenceResult, rec: FrameRecord, pipe: OnlinePipeline, st: RunSettings, i: int) -> None:
    """Append a frame's record; per-frame metrics / prediction files when due."""
    res.records.append(rec)
    k = pipe.frames
    res.memory.append((i, rec.num_voxels, pipe.nbytes(), pipe.tsdf_nbytes(), rss_bytes()))
    due_eval = bool(k and st.eval_every and k % st.eval_every == 0)
    due_save = bool(k and st.save_every and k % st.save_every == 0 and st.out_dir is not None)
    if not (due_eval or due_save):
        return
    pred = pipe.predictions()
    if due_eval:
        m = evaluate_prediction(pred, st.min_region_size)
        res.curve.append({"frame": i, "processed": k, "voxels": rec.num_voxels,
                          **{key: m[key] for key in (*CURVE_SCALARS, "iou")}})
    if due_save:
        tag = res.method.replace("+", "_")
        save_frame_prediction(Path(st.out_dir) / "frames" / tag / res.name / f"{i:06d}.npz", pred, i)


def prediction_on_vertices(pred: ScenePrediction, vertices: np.ndarray, voxel_size: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Transfer voxel predictions to mesh vertices ``[V, 3]`` (nearest voxel centre), as the
    submission export writes them.

    Returns ``(semantic int64 [V], masks bool [K, V], labels int64 [K], scores float64 [K])`` for
    the ``K`` predicted instances that keep at least one vertex.
    """
    if len(pred.grid) == 0:
        raise ValueError("prediction has no voxels to transfer to the mesh")
    tree = cKDTree(pred.grid.astype(np.float64) * voxel_size)
    _, idx = tree.query(np.asarray(vertices, dtype=np.float64), k=1)
    masks = pred.instance[idx][None, :] == pred.instance_ids[:, None]
    keep = masks.any(axis=1)
    return pred.semantic[idx], masks[keep], pred.instance_labels[keep], pred.instance_scores[keep]


def export_submission(res: SequenceResult, vertices: np.ndarray, voxel_size: float, out_dir: Path) -> dict[str, str]:
    """ScanNet benchmark files for one scene: ``semantic/<scene>.txt`` and
    ``instance/<scene>.txt`` + masks. Returns the written paths."""
    if res.prediction is None:
        raise ValueError(f"{res.name}: no prediction to export")
    sem, masks, labels, scores = prediction_on_vertices(res.prediction, vertices, voxel_size)
    sem_path = write_semantic_submission(Path(out_dir) / "semantic", res.name, sem)
    inst_path = write_instance_submission(Path(out_dir) / "instance", res.name, masks, labels, scores)
    return {"semantic": str(sem_path), "instance": str(inst_path)}


# ------------------------------------------------------------------------- several methods
def parse_method(label: str) -> tuple[str, bool]:
    """``"ins_np+unc"`` -> ``("ins_np", True)``; ``"frustum"`` -> ``("frustum", False)``."""
    base, _, suffix = label.partition("+")
    if base not in METHODS or suffix not in ("", "unc") or (suffix and base not in ("ins", "ins_np", "exact")):
        raise ValueError(
            f"unknown online method {label!r}: use one of {METHODS}, the incremental ones optionally "
            "with '+unc' (uncertainty-guided selection)"
        )
    return base, suffix == "unc"


@dataclass
class MethodRun:
    """All sequences of one method with data-set level metrics and timings."""

    label: str
    results: list[SequenceResult]
    metrics: dict[str, Any]
    timing: dict[str, Any]
    skipped: int
    skipped_scenes: dict[str, str] = field(default_factory=dict)  # scene -> why it was not run
    vertex_metrics: dict[str, Any] | None = None  # on the scan meshes' vertices (benchmark protocol)

    def curve(self) -> list[dict[str, Any]]:
        """Per-frame metrics averaged over sequences at equal processed-frame counts (per-class
        IoU over the sequences where the class is defined)."""
        by_k: dict[int, list[dict[str, Any]]] = {}
        for r in self.results:
            for p in r.curve:
                by_k.setdefault(p["processed"], []).append(p)
        out = []
        for k in sorted(by_k):
            pts = by_k[k]
            row: dict[str, Any] = {"frame": k - 1, "processed": k, "sequences": len(pts)}
            for m in CURVE_SCALARS:
                row[m] = _mean_defined(p.get(m) for p in pts)
            names = dict.fromkeys(n for p in pts for n in p.get("iou", {}))
            row["iou"] = {n: _mean_defined(p.get("iou", {}).get(n) for p in pts) for n in names}
            out.append(row)
        return out

    def drift(self) -> list[dict[str, Any]]:
        return [{"scene": r.name, **d} for r in self.results for d in r.drift()]

    def summary(self) -> dict[str, Any]:
        return {
            "method": self.label,
            "metrics": self.metrics,
            "timing": self.timing,
            "skipped": self.skipped,
            "skipped_scenes": self.skipped_scenes,
            "vertex_metrics": self.vertex_metrics,
            "curve": self.curve(),
            "drift": self.drift(),
            "sequences": [r.summary() for r in self.results],
        }


def run_methods(
    pipelines: Mapping[str, Callable[[], OnlinePipeline]],
    sequences: Sequence[SequenceInput | SceneSource],
    settings: RunSettings | None = None,
    on_result: Callable[[SequenceResult, OnlinePipeline, SequenceInput], None] | None = None,
) -> dict[str, MethodRun]:
    """Run every method on every sequence, the methods interleaved frame by frame.

    Args:
        pipelines: ``{label: factory}``; each factory makes the method's pipeline (one per
            method, reused across sequences; pipelines must not share incremental state).
        sequences: the sequences, or sources read one at a time when their turn comes; a
            source that fails to load is skipped with a :class:`SkippedSceneWarning` and
            listed in every method's ``skipped_scenes`` (ValueError when all fail).
        settings: run settings shared by all.
        on_result: called after each sequence and method with the result, the pipeline and the
            sequence (e.g. to write PLY / submission files).
    """
    st = settings or RunSettings()
    pipes = {label: make() for label, make in pipelines.items()}
    evs = {label: SceneEvaluator(min_region_size=st.min_region_size) for label in pipes}
    vertex_evs = {label: SceneEvaluator(min_region_size=BENCHMARK_MIN_REGION_VERTICES) for label in pipes}
    on_mesh: set[str] = set()  # methods with at least one scene scored on its mesh
    results: dict[str, list[SequenceResult]] = {label: [] for label in pipes}
    failed: dict[str, str] = {}
    outer: Any = None
    if st.progress and len(sequences) > 1:
        outer = tqdm(sequences, desc="sequences", unit="seq")
    for item in outer if outer is not None else sequences:
        try:
            seq = load_sequence(item)
        except (ValueError, OSError) as e:
            failed[item.name] = str(e)
            warnings.warn(f"skipping scene {item.name}: {e}", SkippedSceneWarning, stacklevel=2)
            continue
        for label, res in run_interleaved(pipes, seq, st, position=1 if outer is not None else 0).items():
            if res.prediction is not None:
                evs[label].add(res.prediction)
                if seq.mesh_labels is not None and seq.mesh_vertices is not None:
                    vertex_evs[label].add_on_vertices(res.prediction, seq.mesh_vertices, *seq.mesh_labels,
                                                      pipes[label].recon_config.voxel_size)  # fmt: skip
                    on_mesh.add(label)
            if on_result is not None:
                on_result(res, pipes[label], seq)
            results[label].append(res)
        del seq  # one scene's mesh and frames at a time
    if sequences and len(failed) == len(sequences):
        raise ValueError(f"every scene failed to load ({len(failed)}): "
                         + "; ".join(f"{n}: {why}" for n, why in failed.items()))  # fmt: skip
    return {
        label: MethodRun(label, rs, evs[label].compute(), timing_summary([r for res in rs for r in res.records]),
                         sum(len(r.skipped) for r in rs), dict(failed),
                         vertex_evs[label].compute() if label in on_mesh else None)
        for label, rs in results.items()
    }
