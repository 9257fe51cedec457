"""Preprocessed scene cache: one folder of `.npy` arrays per scene plus reconstructed partial
scenes per completeness level, stamped with a version so stale caches are rebuilt.

Layout of `<cache>/<scene>/`::

    coord.npy float32 [N,3]  color.npy uint8 [N,3]  normal.npy float32 [N,3]
    segment20.npy int16 [N] (ScanNet-20, -100 ignore)  instance.npy int32 [N] (0 none)
    recon/<level>/  grid.npy int32 [M,3], coord, color, normal, tsdf.npy, weight.npy float32 [M],
                    segment20, instance  (level = fraction of the trajectory, e.g. "0.250")
    recon/<level>/image2d_<tag>.npy float16 [M, 41]  image features of the 2D network <tag>
                    (``Scene.image2d``; added later by :mod:`insconv.image.scene_features`)
    recon/1.000/first_frame.npy int32 [M]  frame index at which each voxel appeared
    frame_stats.npz  new, changed int64 [T]; seconds float64 [T]
    meta.json        {"version", "params", "stats", ...}   written last: its presence marks done

Batch processing (`run_batch`) runs a per-scene function over many scenes with worker
processes, skips finished ones, and reports failures without stopping.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import traceback
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from insconv.data.labels import NUM_CLASSES, SCANNET20_CLASSES
from insconv.data.recon.tsdf import ReconstructionConfig, ReconstructionResult, reconstruct_sequence
from insconv.data.scene import FrameSequence, Scene
from insconv.sparse.coords import pack_grid

CACHE_VERSION = 2  # bump when the cache layout or the reconstruction changes
META = "meta.json"
_POINT_FILES = {"coord": "coords", "color": "colors", "normal": "normals", "segment20": "semantic",
                "instance": "instance"}
_VOXEL_EXTRA = {"grid": "grid", "tsdf": "tsdf", "weight": "weight"}
_DISK_DTYPES = {"segment20": np.int16, "instance": np.int32}
FAR_FROM_MESH_WARN = 0.1
"""Share of reconstructed voxels farther than the label tolerance from the mesh above which
preprocessing warns (real and synthetic scans: 1-2 %; a depth scale, intrinsic or pose error
puts most of the reconstruction off the mesh)."""


@dataclass
class CacheParams:
    """What a cached scene was built with; any change makes the cache stale.

    voxel_size: reconstruction grid, metres. levels: completeness levels (fractions of the
    trajectory, in (0,1]; 1.0 = complete) to store. frame_step / max_frames: frame subsampling.
    reconstruct: build reconstructions (needs frames). recon: extra `ReconstructionConfig` fields.
    """

    voxel_size: float = 0.05
    levels: tuple[float, ...] = (0.1, 0.25, 0.5, 0.75, 1.0)
    frame_step: int = 1
    max_frames: int | None = None
    reconstruct: bool = True
    recon: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.levels = tuple(sorted({float(x) for x in self.levels} | ({1.0} if self.reconstruct else set())))
        for lv in self.levels:
            if not 0 < lv <= 1:
                raise ValueError(f"CacheParams: field 'levels' value {lv} not in (0, 1]")
        if self.frame_step < 1:
            raise ValueError("CacheParams: field 'frame_step' must be >= 1")
        self.recon_config()  # validates

    def recon_config(self) -> ReconstructionConfig:
        try:
            return ReconstructionConfig(voxel_size=self.voxel_size, **self.recon)
        except TypeError as e:
            raise ValueError(f"CacheParams: field 'recon' has an unknown key ({e})") from None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["levels"] = list(self.levels)
        return d


def level_tag(level: float) -> str:
    """Folder name of a completeness level."""
    return f"{level:.3f}"


def _save_arrays(folder: Path, scene: Scene, voxel: bool) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    names = dict(_POINT_FILES, **(_VOXEL_EXTRA if voxel else {}))
    for fname, attr in names.items():
        v = getattr(scene, attr)
        if v is None:
            continue
        np.save(folder / f"{fname}.npy", v.astype(_DISK_DTYPES.get(fname, v.dtype)), allow_pickle=False)


def _load_array(path: Path) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: corrupt .npy ({e})") from None


def _load_scene(folder: Path, name: str, voxel_size: float | None) -> Scene:
    kw: dict[str, Any] = {}
    names = dict(_POINT_FILES, **(_VOXEL_EXTRA if voxel_size is not None else {}))
    for fname, attr in names.items():
        p = folder / f"{fname}.npy"
        if attr in ("normals", "tsdf", "weight", "grid") and not p.is_file():
            continue
        a = _load_array(p)
        if fname in _DISK_DTYPES:
            a = a.astype(np.int64)
        kw[attr] = a
    try:
        return Scene(name=name, voxel_size=voxel_size if "grid" in kw else None, **kw)
    except ValueError as e:
        raise ValueError(f"{folder}: {e}") from None


def write_scene_cache(
    folder: str | Path,
    scene: Scene,
    params: CacheParams,
    recon: ReconstructionResult | None = None,
    first_frame: np.ndarray | None = None,
    extra_meta: dict[str, Any] | None = None,
) -> Path:
    """Atomically write one scene's cache folder (mesh points + reconstructions + meta.json)."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    _save_arrays(tmp, scene, voxel=False)
    stats: dict[str, Any] = {"points": len(scene)}
    if recon is not None:
        for lv, s in recon.partials.items():
            _save_arrays(tmp / "recon" / level_tag(lv), s, voxel=True)
        if first_frame is not None:
            np.save(tmp / "recon" / level_tag(1.0) / "first_frame.npy", first_frame.astype(np.int32))
        np.savez(tmp / "frame_stats.npz", new=recon.new_counts, changed=recon.changed_counts,
                 seconds=recon.seconds_per_frame)  # fmt: skip
        stats.update(
            frames=int(len(recon.new_counts)),
            voxels=int(len(recon.complete)),
            voxels_per_level={level_tag(k): len(v) for k, v in recon.partials.items()},
            prefix={level_tag(k): int(v) for k, v in recon.prefix.items()},
            new_per_frame_median=float(np.median(recon.new_counts)),
            new_per_frame_p90=float(np.percentile(recon.new_counts, 90)),
            seconds_per_frame=float(recon.seconds_per_frame.mean()),
            skipped_frames=recon.skipped,
            far_from_mesh=recon.stats.get("far_from_mesh"),
        )
    meta = {"version": CACHE_VERSION, "name": scene.name, "params": params.to_json(), "stats": stats}
    meta.update(extra_meta or {})
    (tmp / META).write_text(json.dumps(meta, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def read_meta(folder: str | Path) -> dict[str, Any]:
    """A cache folder's meta.json (ValueError if missing or corrupt)."""
    p = Path(folder) / META
    if not p.is_file():
        raise ValueError(f"{p}: missing file")
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: invalid JSON ({e})") from None
    if not isinstance(m, dict) or "version" not in m or "params" not in m:
        raise ValueError(f"{p}: missing field 'version' / 'params'")
    return m


def is_fresh(folder: str | Path, params: CacheParams) -> bool:
    """Whether the cache folder is complete, of the current version, built with `params`."""
    try:
        m = read_meta(folder)
    except ValueError:
        return False
    return m["version"] == CACHE_VERSION and m["params"] == json.loads(json.dumps(params.to_json()))


def image_feature_file(tag: str) -> str:
    """File name, in a level folder, of the image features of the 2D network ``tag``."""
    return f"image2d_{tag}.npy"


def write_image_features(folder: str | Path, level: float, tag: str, features: np.ndarray) -> Path:
    """Atomically write float16 image features ``[M, IMAGE2D_CHANNELS]`` of one level of a cached scene."""
    d = Path(folder) / "recon" / level_tag(level)
    if not d.is_dir():
        raise ValueError(f"{d}: missing level folder")
    p = d / image_feature_file(tag)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.save(f, np.asarray(features, np.float16), allow_pickle=False)
    os.replace(tmp, p)
    return p


class SceneCache:
    """Reader of a cache root (one sub-folder per scene).

    image2d: tag of the 2D network whose image features (``Scene.image2d``) the reconstructed
    scenes carry (None: none).
    """

    def __init__(self, root: str | Path, image2d: str | None = None) -> None:
        self.root = Path(root)
        self.image2d = image2d

    def names(self) -> list[str]:
        """Scenes with a current-version meta.json."""
        if not self.root.is_dir():
            return []
        out = []
        for p in sorted(self.root.iterdir()):
            if p.is_dir() and not p.name.startswith("."):
                try:
                    if read_meta(p)["version"] == CACHE_VERSION:
                        out.append(p.name)
                except ValueError:
                    continue
        return out

    def meta(self, name: str) -> dict[str, Any]:
        return read_meta(self.root / name)

    def scene(self, name: str) -> Scene:
        """The mesh-vertex point scene."""
        return _load_scene(self.root / name, name, None)

    def levels(self, name: str) -> list[float]:
        d = self.root / name / "recon"
        return sorted(float(p.name) for p in d.iterdir() if p.is_dir()) if d.is_dir() else []

    def partial(self, name: str, level: float) -> Scene:
        """Reconstructed voxel scene after `level` of the trajectory (1.0 = complete)."""
        vs = float(self.meta(name)["params"]["voxel_size"])
        d = self.root / name / "recon" / level_tag(level)
        if not d.is_dir():
            raise ValueError(f"{d}: missing level {level} (have {self.levels(name)})")
        scene = _load_scene(d, name, vs)
        if self.image2d is None:
            return scene
        p = d / image_feature_file(self.image2d)
        if not p.is_file():
            raise ValueError(f"{p}: missing file (image features of the 2D network {self.image2d}: the data "
                             "module's prepare_data computes them)")  # fmt: skip
        try:
            return scene.with_(image2d=_load_array(p).astype(np.float32))
        except ValueError as e:
            raise ValueError(f"{p}: {e}") from None

    def has_image_features(self, name: str, tag: str) -> bool:
        """Whether every level of a scene has the image features of the 2D network ``tag``."""
        levels = self.levels(name)
        return bool(levels) and all(
            (self.root / name / "recon" / level_tag(lv) / image_feature_file(tag)).is_file() for lv in levels)

    def complete(self, name: str) -> Scene:
        return self.partial(name, 1.0)

    def partials(self, name: str) -> dict[float, Scene]:
        return {lv: self.partial(name, lv) for lv in self.levels(name)}

    def first_frame(self, name: str) -> np.ndarray:
        """int32 [M] frame at which each complete-scene voxel appeared."""
        return _load_array(self.root / name / "recon" / level_tag(1.0) / "first_frame.npy")

    def frame_stats(self, name: str) -> dict[str, np.ndarray]:
        p = self.root / name / "frame_stats.npz"
        if not p.is_file():
            raise ValueError(f"{p}: missing file")
        with np.load(p) as z:
            return {k: z[k] for k in z.files}


def build_scene_cache(
    folder: str | Path,
    scene: Scene,
    params: CacheParams,
    sequence: FrameSequence | None = None,
    labeler: Callable | None = None,
    extra_meta: dict[str, Any] | None = None,
) -> Path:
    """Reconstruct `sequence` (if given and params.reconstruct) with label transfer and write
    the cache folder for `scene` (the mesh-vertex scene)."""
    recon = first = None
    if params.reconstruct and sequence is not None:
        firsts: list[tuple[int, np.ndarray]] = []

        def on_frame(i, cs):
            firsts.append((i, pack_grid(cs.new)))

        recon = reconstruct_sequence(sequence, params.recon_config(), labeler, params.levels,
                                     name=scene.name, on_frame=on_frame)  # fmt: skip
        keys = pack_grid(recon.complete.grid)
        first = np.full(len(keys), -1, np.int32)
        for t, k in firsts:
            first[np.searchsorted(keys, k)] = t
        if labeler is not None and len(recon.complete):
            tol = params.recon_config().label_tolerance * params.voxel_size
            far = float((labeler(recon.complete.coords.astype(np.float32))[2] > tol).mean())
            recon.stats["far_from_mesh"] = far
            if far > FAR_FROM_MESH_WARN:
                warnings.warn(f"{scene.name}: {100 * far:.1f} % of the reconstructed voxels lie more than "
                              f"{tol:.3f} m from the labelled mesh and are labelled ignore (usually 1-2 %): "
                              "check the depth scale, the intrinsics and the pose convention",
                              stacklevel=2)  # fmt: skip
    return write_scene_cache(folder, scene, params, recon, first, extra_meta)


# --------------------------------------------------------------------------------------------
# batch runner
# --------------------------------------------------------------------------------------------


@dataclass
class BatchReport:
    """Outcome of `run_batch`: names done / skipped (fresh) / failed (name -> error message)."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed

    def summary(self) -> str:
        lines = [f"{len(self.done)} done, {len(self.skipped)} skipped (up to date), "
                 f"{len(self.failed)} failed in {self.seconds:.1f} s"]  # fmt: skip
        lines += [f"  FAILED {n}: {m}" for n, m in sorted(self.failed.items())]
        return "\n".join(lines)


def _call(fn: Callable[[str], str], name: str) -> tuple[str, str, str]:
    try:
        return name, fn(name), ""
    except Exception as e:  # noqa: BLE001 - reported, not swallowed
        msg = f"{type(e).__name__}: {e}"
        if not isinstance(e, ValueError):
            msg += "\n" + "".join(traceback.format_exception(e)[-3:])
        return name, "failed", msg


def run_batch(
    fn: Callable[[str], str],
    names: Iterable[str],
    workers: int = 1,
    desc: str = "scenes",
    progress: bool = True,
) -> BatchReport:
    """Run `fn(name) -> 'done' | 'skipped'` over `names`; failures are collected, not raised.

    With workers > 1, `fn` must be picklable (module-level function or functools.partial); the
    worker processes are spawned (open3d is not fork-safe).
    """
    names = list(names)
    rep = BatchReport()
    t0 = time.perf_counter()
    bar = None
    if progress:
        bar = tqdm(total=len(names), desc=desc, unit="scene")

    def record(res: tuple[str, str, str]) -> None:
        n, status, msg = res
        if status == "failed":
            rep.failed[n] = msg
            if bar is not None:
                bar.write(f"[{desc}] {n} failed: {msg.splitlines()[0]}")
        elif status == "skipped":
            rep.skipped.append(n)
        else:
            rep.done.append(n)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=len(rep.failed))

    if workers <= 1 or len(names) <= 1:
        for n in names:
            record(_call(fn, n))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            futs = {ex.submit(_call, fn, n): n for n in names}
            for f in as_completed(futs):
                try:
                    res = f.result()
                except Exception as e:  # noqa: BLE001 - a worker died (e.g. killed for memory)
                    res = (futs[f], "failed", f"worker process failed: {type(e).__name__}: {e}")
                record(res)
    if bar is not None:
        bar.close()
    rep.done.sort()
    rep.skipped.sort()
    rep.seconds = time.perf_counter() - t0
    return rep


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------


def dataset_statistics(cache_root: str | Path, names: Iterable[str] | None = None) -> dict[str, Any]:
    """Per-scene numbers and the class histogram (complete reconstructions) of a cache root.

    Returns {"scenes": [{name, points, voxels, frames, new_median, new_p90, changed_median}],
    "class_voxels": int64 [20] voxel counts per ScanNet-20 class, "ignored": int}.
    """
    cache = SceneCache(cache_root)
    names = cache.names() if names is None else list(names)
    rows, hist, ignored = [], np.zeros(NUM_CLASSES, np.int64), 0
    for n in names:
        meta = cache.meta(n)
        st = meta.get("stats", {})
        row = {"name": n, "points": st.get("points", 0), "voxels": st.get("voxels", 0), "frames": st.get("frames", 0)}
        if cache.levels(n):
            fs = cache.frame_stats(n)
            row.update(new_median=float(np.median(fs["new"])), new_p90=float(np.percentile(fs["new"], 90)),
                       changed_median=float(np.median(fs["changed"])))  # fmt: skip
            sem = _load_array(cache.root / n / "recon" / level_tag(1.0) / "segment20.npy").astype(np.int64)
            ok = sem >= 0
            hist += np.bincount(sem[ok], minlength=NUM_CLASSES)
            ignored += int((~ok).sum())
        rows.append(row)
    return {"scenes": rows, "class_voxels": hist, "ignored": ignored}


def statistics_table(stats: dict[str, Any]) -> str:
    """Markdown tables (per scene, totals, class histogram) from `dataset_statistics`."""
    rows = stats["scenes"]
    out = ["| scene | mesh points | voxels | frames | new voxels / frame (median) | (p90) | changed / frame (median) |",
           "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        out.append(f"| {r['name']} | {r['points']} | {r['voxels']} | {r['frames']} | "
                   f"{r.get('new_median', float('nan')):.0f} | {r.get('new_p90', float('nan')):.0f} | "
                   f"{r.get('changed_median', float('nan')):.0f} |")  # fmt: skip
    if rows:
        vox = np.array([r["voxels"] for r in rows], float)
        fr = np.array([r["frames"] for r in rows], float)
        nm = np.array([r.get("new_median", np.nan) for r in rows], float)
        n9 = np.array([r.get("new_p90", np.nan) for r in rows], float)
        ch = np.array([r.get("changed_median", np.nan) for r in rows], float)
        mean = (lambda a: np.nanmean(a) if np.isfinite(a).any() else np.nan)  # noqa: E731
        out.append(f"| **all {len(rows)} (mean)** | {np.mean([r['points'] for r in rows]):.0f} | {vox.mean():.0f} | "
                   f"{fr.mean():.0f} | {mean(nm):.0f} | {mean(n9):.0f} | {mean(ch):.0f} |")  # fmt: skip
    hist = stats["class_voxels"]
    total = max(int(hist.sum()) + stats["ignored"], 1)
    out += ["", "| class | voxels | share |", "|---|---:|---:|"]
    for i in np.argsort(-hist):
        if hist[i]:
            out.append(f"| {SCANNET20_CLASSES[i]} | {hist[i]} | {100 * hist[i] / total:.1f}% |")
    out.append(f"| (ignore) | {stats['ignored']} | {100 * stats['ignored'] / total:.1f}% |")
    return "\n".join(out)
