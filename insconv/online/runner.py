"""Run the online pipeline over RGB-D sequences (no Hydra, no Lightning).

:func:`run_sequence` feeds one sequence frame by frame through an
:class:`~insconv.online.pipeline.OnlinePipeline`: a frame that cannot be read (missing or
corrupt file, non-finite or non-rigid pose) or has no valid depth is skipped with a
:class:`SkippedFrameWarning` naming it and counted. Per-frame metrics (every ``eval_every``
frames), drift around refreshes, stage timings, input sizes and state memory are recorded
(:mod:`insconv.online.records`); the final scene is evaluated at the end
(:mod:`insconv.online.evaluation`). :func:`run_methods` runs several methods interleaved.

Sequences come from a ScanNet v2 layout root (real ScanNet or our synthetic rooms written in
that layout) via :func:`dataset_sequences`, as :class:`SceneSource` entries read when their turn
comes: a scene whose files cannot be read is skipped with a :class:`SkippedSceneWarning` naming
the file and field, counted, and the run goes on with the next one (memory holds one scene's
mesh at a time).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.recon.tsdf import check_frame_input
from insconv.data.scene import FrameSequence, SkippedFrameWarning, frame_label
from insconv.metrics.instance_ap import BENCHMARK_MIN_REGION_VERTICES
from insconv.online.evaluation import CURVE_SCALARS, SceneEvaluator, evaluate_prediction, mean_defined
from insconv.online.methods import INCREMENTAL_METHODS, METHODS
from insconv.online.pipeline import FrameRecord, OnlinePipeline
from insconv.online.records import SequenceResult, rss_bytes, save_frame_prediction, timing_summary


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


# ------------------------------------------------------------------------- several methods
def parse_method(label: str) -> tuple[str, bool]:
    """``"ins_np+unc"`` -> ``("ins_np", True)``; ``"frustum"`` -> ``("frustum", False)``."""
    base, _, suffix = label.partition("+")
    if base not in METHODS or suffix not in ("", "unc") or (suffix and base not in INCREMENTAL_METHODS):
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
                row[m] = mean_defined(p.get(m) for p in pts)
            names = dict.fromkeys(n for p in pts for n in p.get("iou", {}))
            row["iou"] = {n: mean_defined(p.get("iou", {}).get(n) for p in pts) for n in names}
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
