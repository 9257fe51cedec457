"""Test helpers for the training stack: tiny labelled voxel rooms and a cache written from them.

A box room on a coarse grid (walls, floor, a few furniture boxes with instance ids and class
colours); partial scenes are prefixes of the order in which a camera sweeping around the room
centre first sees the voxels, so they are exact subsets of the complete scene on its grid --
what the reconstruction cache stores. ``write_cache`` writes them in the real cache layout
(:mod:`insconv.data.cache`) so the tests exercise the real reader.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from insconv.data.cache import CacheParams, write_scene_cache
from insconv.data.datasets.scannet_write import write_split
from insconv.data.recon.tsdf import ReconstructionResult
from insconv.data.scene import Scene

WALL, FLOOR, CABINET, BED, CHAIR, TABLE = 0, 1, 2, 3, 4, 6
CLASS_COLOURS = {WALL: (200, 200, 190), FLOOR: (150, 110, 80), CABINET: (40, 80, 200),
                 BED: (220, 60, 60), CHAIR: (40, 180, 60), TABLE: (230, 200, 40)}  # fmt: skip
LEVELS = (0.25, 0.5, 0.75, 1.0)


def _box_surface(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Integer surface voxels [M, 3] of the box lo..hi (inclusive) and their outward normals."""
    xs, ys, zs = (np.arange(a, b + 1) for a, b in zip(lo, hi))
    g = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    on = (g == lo) | (g == hi)
    g = g[on.any(1)]
    n = np.where(g == lo, -1.0, 0.0) + np.where(g == hi, 1.0, 0.0)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
    return g, n.astype(np.float32)


def box_room(seed: int = 0, voxel_size: float = 0.1, size: tuple[float, float] = (3.2, 2.8),
             height: float = 1.6, objects: int = 4, name: str | None = None) -> Scene:  # fmt: skip
    """A voxel Scene of a furnished box room on the grid ``coords = grid * voxel_size``."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = int(size[0] / voxel_size), int(size[1] / voxel_size), int(height / voxel_size)
    parts = []
    floor = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), [0], indexing="ij"), -1).reshape(-1, 3)
    parts.append((floor, np.tile([0, 0, 1.0], (len(floor), 1)), FLOOR, 0))
    for axis, val in ((0, 0), (0, nx), (1, 0), (1, ny)):
        lo = np.array([0, 0, 1])
        hi = np.array([nx, ny, nz])
        lo[axis] = hi[axis] = val
        g = np.stack(np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(lo, hi)), indexing="ij"), -1).reshape(-1, 3)
        n = np.zeros((len(g), 3))
        n[:, axis] = 1.0 if val == 0 else -1.0
        parts.append((g, n, WALL, 0))
    classes = [CABINET, BED, CHAIR, TABLE]
    occupied = np.zeros((nx + 1, ny + 1), bool)
    inst = 0
    for k in range(objects):
        cls = classes[(k + seed) % len(classes)]
        for _ in range(20):
            sx, sy, sz = rng.integers(3, 8), rng.integers(3, 7), rng.integers(3, max(4, nz // 2))
            x0, y0 = rng.integers(2, max(3, nx - sx - 2)), rng.integers(2, max(3, ny - sy - 2))
            if not occupied[x0 - 1 : x0 + sx + 2, y0 - 1 : y0 + sy + 2].any():
                break
        else:
            continue
        occupied[x0 : x0 + sx + 1, y0 : y0 + sy + 1] = True
        inst += 1
        g, n = _box_surface(np.array([x0, y0, 1]), np.array([x0 + sx, y0 + sy, sz]))
        parts.append((g, n, cls, inst))
    grid = np.concatenate([p[0] for p in parts]).astype(np.int32)
    normals = np.concatenate([p[1] for p in parts]).astype(np.float32)
    sem = np.concatenate([np.full(len(p[0]), p[2], np.int64) for p in parts])
    ins = np.concatenate([np.full(len(p[0]), p[3], np.int64) for p in parts])
    # unique voxels (later parts win: furniture over floor)
    _, first = np.unique(grid[::-1], axis=0, return_index=True)
    keep = np.sort(len(grid) - 1 - first)
    grid, normals, sem, ins = grid[keep], normals[keep], sem[keep], ins[keep]
    base = np.array([CLASS_COLOURS[int(s)] for s in sem], np.float64)
    colours = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
    return Scene(
        coords=(grid * voxel_size).astype(np.float32), colors=colours, semantic=sem, instance=ins,
        normals=normals, tsdf=rng.uniform(-0.3, 0.3, len(grid)).astype(np.float32),
        weight=np.full(len(grid), 5.0, np.float32), grid=grid, voxel_size=voxel_size,
        name=name or f"box{seed}",
    )  # fmt: skip


def seen_order(scene: Scene, seed: int = 0) -> np.ndarray:
    """Rank of each voxel in the order a camera sweeping around the room sees it first."""
    rng = np.random.default_rng(seed + 1000)
    xy = scene.coords[:, :2]
    c = (xy.min(0) + xy.max(0)) / 2
    ang = np.mod(np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0]) - rng.uniform(0, 2 * np.pi), 2 * np.pi)
    return np.argsort(np.argsort(ang, kind="stable"), kind="stable")


def partial_scenes(scene: Scene, levels=LEVELS, seed: int = 0) -> dict[float, Scene]:
    """Prefix subsets of ``scene`` (level 1.0 = the scene)."""
    rank = seen_order(scene, seed)
    n = len(scene)
    return {float(lv): scene.subset(rank < int(round(lv * n))) for lv in levels}


def write_cache(root: str | Path, names: list[str], seed: int = 0, voxel_size: float = 0.1,
                splits: dict[str, list[str]] | None = None) -> Path:  # fmt: skip
    """Write box rooms into the cache layout under ``root`` (+ ``scannetv2_<split>.txt``)."""
    root = Path(root)
    params = CacheParams(voxel_size=voxel_size, levels=LEVELS)
    for i, name in enumerate(names):
        scene = box_room(seed + i, voxel_size, name=name)
        parts = partial_scenes(scene, LEVELS, seed + i)
        recon = ReconstructionResult(
            complete=parts[1.0], partials=parts, prefix={lv: int(lv * 100) for lv in parts},
            new_counts=np.ones(100, np.int64), changed_counts=np.zeros(100, np.int64),
            seconds_per_frame=np.zeros(100),
        )  # fmt: skip
        mesh = Scene(coords=scene.coords, colors=scene.colors, semantic=scene.semantic,
                     instance=scene.instance, normals=scene.normals, name=name)  # fmt: skip
        write_scene_cache(root / name, mesh, params, recon)
    for split, lst in (splits or {}).items():
        write_split(root, split, lst)
    return root


# --------------------------------------------------------------------------------------------
# composing the real training config, shrunk for tests
# --------------------------------------------------------------------------------------------

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
TRAIN_SCENES = [f"room{i}" for i in range(4)]
VAL_SCENES = ["room4", "room5"]


def tiny_cache(root: str | Path) -> Path:
    """The 4 train / 2 val box-room cache used by the lit and task tests (10 cm voxels)."""
    return write_cache(root, TRAIN_SCENES + VAL_SCENES, seed=0, voxel_size=0.1,
                       splits={"train": TRAIN_SCENES, "val": VAL_SCENES})  # fmt: skip


@pytest.fixture(scope="session")
def tiny_cache_dir(tmp_path_factory):
    """Fixture: :func:`tiny_cache` in a session temp dir."""
    return tiny_cache(tmp_path_factory.mktemp("tiny_cache"))


@pytest.fixture(autouse=True)
def one_thread():
    """Fixture (autouse where imported): one intra-op thread per test, restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threading only costs, and is erratic under load
    yield
    torch.set_num_threads(threads)


def tiny_overrides(cache: str | Path, out: str | Path) -> list[str]:
    """Overrides that shrink conf/train.yaml to seconds on CPU and keep every file under ``out``."""
    out = Path(out)
    return [
        "data=scannet", f"data.root={out}/data", f"data.cache_dir={cache}", f"data.split_dir={cache}",
        "data.raw_root=null", "data.voxel_size=0.1", "data.max_voxels=null", "data.num_workers=0",
        "data.persistent_workers=false",
        "model.m=4", "model.levels=2", "model.embed_dim=4",
        "logger=csv", "callbacks.progress_bar.refresh_rate=0", "trainer.enable_model_summary=false",
        "trainer.max_epochs=2", "trainer.check_val_every_n_epoch=1", "trainer.log_every_n_steps=1",
        "threads=1", f"paths.root_dir={out}", f"paths.output_dir={out}/run", f"hydra.run.dir={out}/run",
        f"hydra.sweep.dir={out}/multirun",
    ]


def compose_train(overrides: list[str], config_name: str = "train"):
    """The real config composed with ``overrides`` (HydraConfig set, as under @hydra.main)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name, overrides=overrides, return_hydra_config=True)
        HydraConfig().set_config(cfg)
    return cfg


class Crash(RuntimeError):
    """Raised by :class:`CrashAt` to simulate a killed run."""


class CrashAt(Callback):
    """Raises :class:`Crash` at batch ``batch`` of epoch ``epoch`` (after the previous epoch's
    checkpoint), like a job killed mid-epoch."""

    def __init__(self, epoch: int = 1, batch: int = 1) -> None:
        self.epoch, self.batch = int(epoch), int(batch)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            raise Crash(f"simulated crash at epoch {self.epoch} batch {self.batch}")
