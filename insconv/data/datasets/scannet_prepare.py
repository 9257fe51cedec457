"""ScanNet-layout scans (real or synthetic) into the scene cache: mesh points and, when the
scan has frames, reconstructed partial scenes; resumable, with worker processes."""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from functools import partial
from pathlib import Path
from typing import Any

from insconv.data.cache import BatchReport, CacheParams, build_scene_cache, is_fresh, run_batch
from insconv.data.datasets.scannet import ScanNetDataset, read_scannet_mesh, scan_frames


def preprocess_scannet_scan(
    scan_dir: str | Path,
    out_root: str | Path,
    params: CacheParams,
    label_map: Any = None,
    labels: bool = True,
    force: bool = False,
) -> str:
    """Cache one ScanNet-layout scan (real or synthetic): mesh points and, when the exported
    frames exist, reconstructions. Returns 'done' or 'skipped' (already fresh)."""
    scan_dir = Path(scan_dir)
    out = Path(out_root) / scan_dir.name
    if not force and is_fresh(out, params):
        return "skipped"
    mesh = read_scannet_mesh(scan_dir, label_map, labels=labels)
    seq = None
    if params.reconstruct:  # exported frames, else the .sens stream, else a mesh-only cache
        seq = scan_frames(scan_dir, frame_step=params.frame_step, max_frames=params.max_frames,
                          label_map=label_map)  # fmt: skip
        if seq is None:
            warnings.warn(f"{scan_dir}: no frames (no pose/ folder, no {scan_dir.name}.sens): "
                          "mesh-only cache, no partial scenes", stacklevel=2)  # fmt: skip
    tol = params.recon_config().label_tolerance * params.voxel_size
    build_scene_cache(out, mesh.to_scene(), params, seq, mesh.labeler(tol) if labels else None,
                      {"source": str(scan_dir)})  # fmt: skip
    return "done"


def _preprocess_one(name: str, root: str, out: str, params: CacheParams, use_tsv: bool, force: bool) -> str:
    ds = ScanNetDataset(root, None, use_tsv=use_tsv)
    d = ds.scan_dir(name)
    return preprocess_scannet_scan(d, out, params, ds.label_map, labels=d.parent.name != "scans_test", force=force)


def preprocess_scannet(
    root: str | Path,
    out_root: str | Path,
    params: CacheParams | None = None,
    split: str | None = None,
    names: Iterable[str] | None = None,
    workers: int = 1,
    use_tsv: bool = True,
    force: bool = False,
    progress: bool = True,
) -> BatchReport:
    """Cache every scan of a ScanNet-layout root (or a split / explicit names), resumably."""
    params = params or CacheParams()
    names = list(names) if names is not None else ScanNetDataset(root, split, use_tsv=use_tsv).names
    fn = partial(_preprocess_one, root=str(root), out=str(out_root), params=params, use_tsv=use_tsv, force=force)
    return run_batch(fn, names, workers, desc="preprocess", progress=progress)
