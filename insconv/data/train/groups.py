"""Training groups: a complete scene plus K partial scenes, augmented alike and voxelized on one grid.

A *group* is what the uncertainty and consistency losses need: the complete reconstruction of
a scene and K reconstructions after a prefix of its trajectory (completeness levels drawn from
a :class:`CompletenessSampler`). One :class:`~insconv.data.train.transforms.GroupTransform` is drawn
per group and applied to every member, then every member is voxelized on the same grid
(``grid = floor(p / voxel_size + 0.5)``, the convention of the reconstruction cache, where
voxel ``g`` sits at ``g * voxel_size``), so a partial voxel and the complete voxel at the same
place get the same integer coordinate. ``corr`` gives, for each partial voxel, the row of
that coordinate in the complete member (-1 when the complete scene has no voxel there).

Scenes come from a :class:`SceneSource`: the preprocessed cache (:class:`CachedSource`,
reconstructed partial scenes per level) or memory (:class:`MemorySource`). A source without
partial reconstructions (e.g. ScanNet processed without its frames) can fall back to
:func:`sweep_partial`, a prefix of a simulated camera sweep.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from insconv.data.cache import SceneCache
from insconv.data.labels import IGNORE_INDEX
from insconv.data.scene import IMAGE2D_CHANNELS, Scene
from insconv.data.train.transforms import AugmentConfig, GroupTransform, sample_transform
from insconv.sparse.coords import pack_keys
from insconv.sparse.voxelize import voxel_majority

FEATURE_CHANNELS = {"color": 3, "normal": 3, "tsdf": 1, "image2d": IMAGE2D_CHANNELS}


def feature_channels(features: Sequence[str]) -> int:
    """Number of input channels of a feature list, e.g. ``["color", "normal"] -> 6``."""
    if len(features) == 0:
        raise ValueError("features: at least one input feature is needed")
    unknown = [f for f in features if f not in FEATURE_CHANNELS]
    if unknown:
        raise ValueError(f"features: unknown {unknown}; choose from {sorted(FEATURE_CHANNELS)}")
    return sum(FEATURE_CHANNELS[f] for f in features)


# --------------------------------------------------------------------------------------------
# completeness levels
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CompletenessSampler:
    """Distribution of the completeness level (fraction of the trajectory) of a partial scene.

    distribution: ``uniform`` on [low, high]; ``beta`` Beta(a, b) rescaled to [low, high];
    ``choice`` one of ``levels`` with probabilities ``weights`` (uniform when empty).
    """

    distribution: str = "uniform"
    low: float = 0.1
    high: float = 0.9
    a: float = 2.0
    b: float = 2.0
    levels: tuple[float, ...] = ()
    weights: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.distribution not in ("uniform", "beta", "choice"):
            raise ValueError("completeness: field 'distribution' must be uniform|beta|choice, "
                             f"got {self.distribution!r}")
        if self.distribution == "choice":
            if not self.levels:
                raise ValueError("completeness: field 'levels' is empty for distribution 'choice'")
            if self.weights and len(self.weights) != len(self.levels):
                raise ValueError("completeness: fields 'weights' and 'levels' differ in length")
            if any(not 0 < lv < 1 for lv in self.levels):
                raise ValueError(f"completeness: field 'levels' must lie in (0, 1), got {self.levels}")
        elif not 0 < self.low <= self.high < 1:
            raise ValueError(f"completeness: need 0 < low <= high < 1, got {self.low}, {self.high}")
        if self.distribution == "beta" and not (self.a > 0 and self.b > 0):
            raise ValueError("completeness: fields 'a', 'b' must be > 0")

    @classmethod
    def from_dict(cls, d: dict | None) -> CompletenessSampler:
        d = dict(d or {})
        for k in ("levels", "weights"):
            if k in d:
                d[k] = tuple(float(v) for v in (d[k] or ()))
        return cls(**d)

    def sample(self, rng: np.random.Generator, k: int) -> np.ndarray:
        """float64 [k] levels."""
        if self.distribution == "uniform":
            return rng.uniform(self.low, self.high, size=k)
        if self.distribution == "beta":
            return self.low + (self.high - self.low) * rng.beta(self.a, self.b, size=k)
        p = np.asarray(self.weights, np.float64) if self.weights else None
        if p is not None:
            p = p / p.sum()
        return rng.choice(np.asarray(self.levels, np.float64), size=k, p=p)


def nearest_levels(wanted: Sequence[float], available: Sequence[float]) -> list[float]:
    """For each wanted level the nearest available one, distinct while unused ones remain."""
    avail = sorted(float(a) for a in available)
    if not avail:
        raise ValueError("nearest_levels: no available levels")
    out: list[float] = []
    for w in wanted:
        pool = [a for a in avail if a not in out] or avail
        out.append(min(pool, key=lambda a: (abs(a - w), a)))
    return out


def sweep_partial(scene: Scene, level: float, rng: np.random.Generator) -> Scene:
    """A simulated prefix: the ``level`` fraction of points first reached by a sweep turning
    about the scene's vertical axis from a random heading, in a random direction."""
    if not 0 < level <= 1:
        raise ValueError(f"level: must lie in (0, 1], got {level}")
    n = len(scene)
    start = rng.uniform(0, 2 * math.pi)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    if n == 0 or level >= 1:
        return scene
    xy = scene.coords[:, :2].astype(np.float64)
    c = (xy.min(0) + xy.max(0)) / 2
    ang = np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0])
    rel = np.mod(direction * (ang - start), 2 * math.pi)
    keep = np.argsort(rel, kind="stable")[: max(1, int(round(level * n)))]
    return scene.subset(np.sort(keep))


# --------------------------------------------------------------------------------------------
# scene sources
# --------------------------------------------------------------------------------------------


class SceneSource(Protocol):
    """Where the members of one scene's groups come from."""

    name: str

    def complete(self) -> Scene: ...

    def levels(self) -> list[float]:
        """Completeness levels (< 1) with a stored partial reconstruction."""
        ...

    def partial(self, level: float) -> Scene: ...


class MemorySource:
    """A scene held in memory: the complete scene and partial scenes by level."""

    def __init__(self, name: str, complete: Scene, partials: dict[float, Scene] | None = None) -> None:
        self.name = name
        self._complete = complete
        self._partials = {float(k): v for k, v in (partials or {}).items() if float(k) < 1.0}

    def complete(self) -> Scene:
        return self._complete

    def levels(self) -> list[float]:
        return sorted(self._partials)

    def partial(self, level: float) -> Scene:
        if float(level) not in self._partials:
            raise ValueError(f"scene {self.name!r}: no partial scene at level {level} (have {self.levels()})")
        return self._partials[float(level)]


class CachedSource:
    """A scene of the preprocessed cache (:class:`insconv.data.cache.SceneCache` layout).

    The complete member is the full-trajectory reconstruction (level 1.0) when the scene has
    reconstructions, else the mesh-vertex scene; partial members are the stored levels < 1.
    ``image2d``: tag of the 2D network whose image features the members carry (None: none).
    """

    def __init__(self, root: str | Path, name: str, image2d: str | None = None) -> None:
        self.root = str(root)
        self.name = name
        self.image2d = image2d
        self._cache = SceneCache(root, image2d)
        self._levels: list[float] | None = None

    def __getstate__(self) -> dict:  # keep pickles (worker processes, ddp_spawn) small
        return {"root": self.root, "name": self.name, "image2d": self.image2d}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["root"], state["name"], state.get("image2d"))

    def _all_levels(self) -> list[float]:
        if self._levels is None:
            self._levels = self._cache.levels(self.name)
        return self._levels

    def complete(self) -> Scene:
        if 1.0 in self._all_levels():
            return self._cache.complete(self.name)
        return self._cache.scene(self.name)

    def mesh(self) -> Scene:
        """The mesh-vertex scene (ScanNet evaluates on mesh vertices)."""
        return self._cache.scene(self.name)

    def levels(self) -> list[float]:
        return [lv for lv in self._all_levels() if lv < 1.0]

    def partial(self, level: float) -> Scene:
        return self._cache.partial(self.name, level)


# --------------------------------------------------------------------------------------------
# voxelized members and groups
# --------------------------------------------------------------------------------------------


@dataclass
class Member:
    """One voxelized scene of a group; rows sorted by (x, y, z).

    grid int32 [M, 3]; feats float32 [M, C]; semantic int64 [M] (-100 ignore); instance int64
    [M] (0 none); corr int64 [M]: row of the same voxel in the group's complete member, -1
    for the complete member itself and for voxels it lacks; level: completeness (1 = complete);
    inverse int64 [N] (optional): voxel row of each source point.
    """

    grid: np.ndarray
    feats: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    corr: np.ndarray
    level: float
    inverse: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.grid.shape[0])


@dataclass
class Group:
    """A complete member (``members[0]``) and its partial members, on one voxel grid."""

    name: str
    members: list[Member]
    voxel_size: float

    @property
    def complete(self) -> Member:
        return self.members[0]

    @property
    def partials(self) -> list[Member]:
        return self.members[1:]


def scene_positions(scene: Scene) -> np.ndarray:
    """float64 [N, 3] positions: grid voxels at ``grid * voxel_size``, else the coordinates."""
    if scene.grid is not None and scene.voxel_size is not None:
        return scene.grid.astype(np.float64) * float(scene.voxel_size)
    return scene.coords.astype(np.float64)


def color_feature(colors: np.ndarray) -> np.ndarray:
    """Network colour input float32 ``[N, 3]`` in ``[-1, 1]`` from 0..255 colours ``[N, 3]``
    (training and the online pipeline share it)."""
    return np.asarray(colors, dtype=np.float32) / 127.5 - 1.0


def scene_features(scene: Scene, features: Sequence[str], transform: GroupTransform) -> np.ndarray:
    """Input features float32 [N, C]: colour in [-1, 1] (jittered), normals (rotated), tsdf, image
    features (as stored)."""
    cols = []
    for f in features:
        if f == "color":
            cols.append(color_feature(transform.colors(scene.colors)))
        elif f == "normal":
            if scene.normals is None:
                raise ValueError(f"scene {scene.name!r}: feature 'normal' requested but the scene has no normals")
            cols.append(transform.normals(scene.normals))
        elif f == "tsdf":
            if scene.tsdf is None:
                raise ValueError(f"scene {scene.name!r}: feature 'tsdf' requested but the scene has no tsdf")
            cols.append(scene.tsdf[:, None])
        elif f == "image2d":
            if scene.image2d is None:
                raise ValueError(f"scene {scene.name!r}: feature 'image2d' requested but the scene has no image "
                                 "features (set data.image2d to a 2D network)")  # fmt: skip
            cols.append(scene.image2d)
        else:
            raise ValueError(f"features: unknown {f!r}; choose from {sorted(FEATURE_CHANNELS)}")
    return np.concatenate(cols, axis=1).astype(np.float32) if cols else np.zeros((len(scene), 0), np.float32)


ONLINE_FEATURES = ("color", "tsdf", "image2d")
"""The input features an online scene has: a change set's colour and TSDF, and the image
features its frames' 2D network outputs aggregate to (no normals)."""


def change_set_channels(names: Sequence[str]) -> int:
    """Number of network input channels of the online features ``names`` (see
    :func:`change_set_features`)."""
    return sum(FEATURE_CHANNELS[_check_name(n)] for n in names)


def _check_name(name: str) -> str:
    if name not in ONLINE_FEATURES:
        raise ValueError(
            f"input feature {name!r} is not available online (the online scene carries colour, tsdf "
            f"and image features, no normals); choose from {list(ONLINE_FEATURES)}"
        )
    return name


def change_set_features(names: Sequence[str], colors: np.ndarray, tsdf: np.ndarray,
                        image2d: np.ndarray | None = None) -> torch.Tensor:  # fmt: skip
    """Network input features float32 ``[N, C]`` of online voxels in the order of ``names``,
    as in training (:func:`scene_features` without augmentation).

    ``color``: colour uint8 ``[N, 3]`` mapped to ``[-1, 1]``; ``tsdf``: the normalised TSDF
    value ``[N]`` in ``[-1, 1]``; ``image2d``: the voxels' image features ``[N, IMAGE2D_CHANNELS]``.
    """
    cols = []
    for name in names:
        kind = _check_name(name)
        if kind == "color":
            cols.append(color_feature(colors))
        elif kind == "tsdf":
            cols.append(tsdf.astype(np.float32)[:, None])
        else:
            if image2d is None:
                raise ValueError("input feature 'image2d' needs the voxels' image features (a 2D network online)")
            cols.append(np.asarray(image2d, np.float32))
    if not cols:
        raise ValueError("at least one input feature is needed")
    return torch.from_numpy(np.ascontiguousarray(np.concatenate(cols, axis=1)))


def grid_keys(grid: np.ndarray) -> np.ndarray:
    """int64 [M] keys of int [M, 3] voxels, ordered like SparseTensor rows (x, then y, then z)."""
    g = torch.from_numpy(np.ascontiguousarray(grid, dtype=np.int32))
    c = torch.cat([torch.zeros(len(g), 1, dtype=torch.int32), g], 1)
    return pack_keys(c).numpy()


def voxelize_scene(
    scene: Scene,
    transform: GroupTransform,
    voxel_size: float,
    features: Sequence[str],
    level: float,
) -> Member:
    """Transform a scene's points and pool them into voxels (mean features, majority labels)."""
    pos = transform.coords(scene_positions(scene))
    feats = scene_features(scene, features, transform)
    n = pos.shape[0]
    grid = np.floor(pos.astype(np.float64) / voxel_size + 0.5)
    if n and np.abs(grid).max() >= 32767:
        raise ValueError(f"scene {scene.name!r}: voxel coordinates exceed the int16 range at voxel_size {voxel_size}")
    grid = grid.astype(np.int32)
    keys = grid_keys(grid)
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.int64)
    m = uniq.shape[0]
    if m == n:  # one point per voxel (cached voxel scenes): a permutation, no pooling
        order = np.argsort(keys, kind="stable")
        return Member(grid[order], feats[order], scene.semantic[order], scene.instance[order],
                      np.full(m, -1, np.int64), float(level), inverse)  # fmt: skip
    counts = np.bincount(inverse, minlength=m).astype(np.float32)
    pooled = np.zeros((m, feats.shape[1]), np.float32)
    np.add.at(pooled, inverse, feats)
    pooled /= counts[:, None]
    inv_t = torch.from_numpy(inverse)
    sem = voxel_majority(torch.from_numpy(scene.semantic), inv_t, m, IGNORE_INDEX).numpy()
    inst = voxel_majority(torch.from_numpy(scene.instance), inv_t, m, -1).numpy()
    inst = np.where(inst < 0, 0, inst)
    return Member(grid[first], pooled, sem, inst, np.full(m, -1, np.int64), float(level), inverse)


def _subset(member: Member, keep: np.ndarray) -> Member:
    remap = np.full(len(member), -1, np.int64)
    remap[keep] = np.arange(keep.size)
    inv = None if member.inverse is None else remap[member.inverse]
    return Member(member.grid[keep], member.feats[keep], member.semantic[keep], member.instance[keep],
                  member.corr[keep], member.level, inv)  # fmt: skip


def crop_group(members: list[Member], max_voxels: int, rng: np.random.Generator) -> list[Member]:
    """Keep an xy box around a random complete voxel holding about ``max_voxels`` complete
    voxels; the same box crops every member. (Source points outside get ``inverse = -1``.)"""
    comp = members[0]
    if len(comp) <= max_voxels:
        return members
    centre = comp.grid[rng.integers(len(comp)), :2].astype(np.int64)

    def dist(m: Member) -> np.ndarray:
        return np.abs(m.grid[:, :2].astype(np.int64) - centre).max(1)

    radius = np.partition(dist(comp), max_voxels - 1)[max_voxels - 1]
    return [_subset(m, np.flatnonzero(dist(m) <= radius)) for m in members]


def match_members(members: list[Member]) -> None:
    """Fill each partial member's ``corr`` with rows of the complete member (in place)."""
    ckeys = grid_keys(members[0].grid)
    members[0].corr = np.full(len(members[0]), -1, np.int64)
    for m in members[1:]:
        keys = grid_keys(m.grid)
        if ckeys.size == 0 or keys.size == 0:
            m.corr = np.full(len(m), -1, np.int64)
            continue
        pos = np.clip(np.searchsorted(ckeys, keys), 0, ckeys.size - 1)
        m.corr = np.where(ckeys[pos] == keys, pos, -1).astype(np.int64)


@dataclass(frozen=True)
class GroupBuilder:
    """How groups are made (plain-number fields).

    voxel_size: metres; features: input channels (see :data:`FEATURE_CHANNELS`);
    num_partial: K; completeness: level distribution; augment: None = off;
    max_voxels: crop groups whose complete member is larger (None = never);
    partial_source: ``cache`` (stored reconstructions, error if none), ``sweep``
    (:func:`sweep_partial` of the complete scene) or ``auto`` (cache when present).
    """

    voxel_size: float = 0.05
    features: tuple[str, ...] = ("color",)
    num_partial: int = 2
    completeness: CompletenessSampler = CompletenessSampler()
    augment: AugmentConfig | None = AugmentConfig()
    max_voxels: int | None = None
    partial_source: str = "auto"

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size: must be > 0, got {self.voxel_size}")
        if self.num_partial < 0:
            raise ValueError(f"num_partial: must be >= 0, got {self.num_partial}")
        if self.partial_source not in ("auto", "cache", "sweep"):
            raise ValueError(f"partial_source: must be auto|cache|sweep, got {self.partial_source!r}")
        if self.max_voxels is not None and self.max_voxels < 1:
            raise ValueError(f"max_voxels: must be >= 1 or None, got {self.max_voxels}")
        feature_channels(self.features)

    @property
    def in_channels(self) -> int:
        return feature_channels(self.features)

    def _partials(self, source: SceneSource, complete: Scene, levels: Sequence[float],
                  rng: np.random.Generator) -> list[tuple[float, Scene]]:  # fmt: skip
        stored = source.levels() if self.partial_source != "sweep" else []
        if stored:
            return [(lv, source.partial(lv)) for lv in nearest_levels(levels, stored)]
        if self.partial_source == "cache" and len(levels):
            raise ValueError(f"scene {source.name!r}: partial_source 'cache' but no partial reconstructions stored")
        return [(float(lv), sweep_partial(complete, float(lv), rng)) for lv in levels]

    def build(
        self,
        source: SceneSource,
        rng: np.random.Generator,
        levels: Sequence[float] | None = None,
        augment: bool = True,
        crop: bool = True,
    ) -> Group:
        """One group of ``source``.

        Args:
            rng: the only randomness (levels, transform, crop, sweep).
            levels: completeness levels of the partial members; None samples ``num_partial``.
            augment: False gives the identity transform (evaluation).
            crop: apply ``max_voxels``.
        """
        complete = source.complete()
        if levels is None:
            levels = self.completeness.sample(rng, self.num_partial).tolist()
        partials = self._partials(source, complete, levels, rng)
        cfg = self.augment if augment else None
        transform = sample_transform(cfg, rng, scene_positions(complete))
        members = [voxelize_scene(complete, transform, self.voxel_size, self.features, 1.0)]
        members += [voxelize_scene(s, transform, self.voxel_size, self.features, lv) for lv, s in partials]
        if crop and self.max_voxels is not None:
            members = crop_group(members, self.max_voxels, rng)
        match_members(members)
        return Group(source.name, members, self.voxel_size)
