"""Group augmentation: one transform sampled per group, applied identically to every member.

A group is a complete scene and its partial reconstructions. Their voxels must still match by
coordinate after augmentation, so the random parameters (rotation about z, flips, scale,
elastic field, translation, colour jitter) are drawn once (:func:`sample_transform`) and
the resulting :class:`GroupTransform` is a deterministic function of a point's position and
colour, applied to each member in turn. Coordinates are metres, colours RGB in 0..255.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation ranges (plain numbers, so a config dict maps onto it).

    rotate_z: max |angle| about z in degrees (180 = any heading).
    rotate_z_step: degrees; > 0 draws the angle from the multiples of this step in
      ``[-rotate_z, rotate_z]`` (0: any angle). With 90, ``scale (1, 1)`` and no elastic field
      the transform is exact on the voxel grid: every voxel maps to one voxel and keeps its
      neighbours, as in the unaugmented rooms (the rotation centre is then a point of the scene).
    flip_x, flip_y: probability of mirroring x / y.
    scale: (low, high) isotropic scale factor range.
    elastic: ((granularity m, magnitude m), ...) smooth displacement fields (SCN style);
      empty = off.
    translate: metres; a uniform translation in ``[0, translate)`` per axis, so the phase of the
      voxel grid and of every pooling level varies. Without it the network learns the phase
      of the floor in the coarsest cells (the training centring puts the floor at z = 0) and
      fails on scenes whose floor lies elsewhere; use at least the coarsest stride times the
      voxel size (16 x 5 cm for 5 levels); one voxel size gives only a sub-voxel jitter.
    brightness: max additive shift as a fraction of 255; contrast: max relative change of
      contrast about mid-grey; color_gain: max per-channel additive shift (fraction of 255).
    """

    rotate_z: float = 180.0
    rotate_z_step: float = 0.0
    flip_x: float = 0.5
    flip_y: float = 0.0
    scale: tuple[float, float] = (0.9, 1.1)
    elastic: tuple[tuple[float, float], ...] = ()
    translate: float = 3.2
    brightness: float = 0.05
    contrast: float = 0.1
    color_gain: float = 0.03

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.scale)
        if not 0 < lo <= hi:
            raise ValueError(f"augment: field 'scale' must be 0 < low <= high, got {self.scale}")
        for name in ("flip_x", "flip_y"):
            p = float(getattr(self, name))
            if not 0 <= p <= 1:
                raise ValueError(f"augment: field '{name}' must be a probability, got {p}")
        for g, m in self.elastic:
            if not float(g) > 0 or float(m) < 0:
                raise ValueError(f"augment: field 'elastic' needs granularity > 0, magnitude >= 0, got {(g, m)}")
        for name in ("rotate_z", "rotate_z_step", "translate", "brightness", "contrast", "color_gain"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"augment: field '{name}' must be >= 0")

    @classmethod
    def from_dict(cls, d: dict | None) -> AugmentConfig | None:
        """None / ``{"enabled": False}`` -> None (no augmentation), else the config."""
        if d is None:
            return None
        d = dict(d)
        if not d.pop("enabled", True):
            return None
        if "scale" in d:
            d["scale"] = tuple(float(v) for v in d["scale"])
        if "elastic" in d:
            d["elastic"] = tuple((float(g), float(m)) for g, m in (d["elastic"] or ()))
        return cls(**d)


def _blur(noise: np.ndarray, passes: int = 3) -> np.ndarray:
    """Separable 3-tap box blur over the last three axes, ``passes`` times."""
    out = noise
    for _ in range(passes):
        for ax in (1, 2, 3):
            out = uniform_filter1d(out, size=3, axis=ax, mode="nearest")
    return out


@dataclass(frozen=True)
class ElasticField:
    """A smooth random displacement on a regular grid: ``disp(p) = magnitude * noise(p)``.

    origin float [3] (metres, the grid's first node), spacing (metres), noise float32 [3, X, Y, Z].
    """

    origin: np.ndarray
    spacing: float
    magnitude: float
    noise: np.ndarray

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Displacement [N, 3] at points [N, 3] (trilinear; clamped at the grid border)."""
        dims = np.asarray(self.noise.shape[1:])
        u = (pts - self.origin) / self.spacing
        u = np.clip(u, 0.0, dims - 1.000001)
        i0 = np.floor(u).astype(np.int64)
        f = (u - i0).astype(np.float32)
        out = np.zeros((pts.shape[0], 3), np.float32)
        for dx in (0, 1):
            wx = f[:, 0] if dx else 1 - f[:, 0]
            for dy in (0, 1):
                wy = f[:, 1] if dy else 1 - f[:, 1]
                for dz in (0, 1):
                    wz = f[:, 2] if dz else 1 - f[:, 2]
                    v = self.noise[:, i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]  # [3, N]
                    out += (wx * wy * wz)[:, None] * v.T
        return out * self.magnitude


@dataclass(frozen=True)
class GroupTransform:
    """A sampled transform: ``p' = scale * R (p - center + elastic(p - center)) + offset``.

    center float [3]; rotation float [3, 3] (rotation about z times flips, det = +-1);
    scale float; offset float [3]; elastic: fields applied in order; colour: per-channel
    ``c' = clip((c - 127.5) * contrast + 127.5 + shift)`` with shift float [3] (0..255 units).
    """

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    scale: float = 1.0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    elastic: tuple[ElasticField, ...] = ()
    contrast: float = 1.0
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def coords(self, pts: np.ndarray) -> np.ndarray:
        """Transformed positions float32 [N, 3] of points [N, 3] (metres)."""
        p = np.asarray(pts, np.float64) - self.center
        for e in self.elastic:
            p = p + e(p)
        p = self.scale * (p @ self.rotation.T) + self.offset
        return p.astype(np.float32)

    def normals(self, n: np.ndarray) -> np.ndarray:
        """Rotated (and flipped) unit normals float32 [N, 3]."""
        return (np.asarray(n, np.float64) @ self.rotation.T).astype(np.float32)

    def colors(self, c: np.ndarray) -> np.ndarray:
        """Jittered colours float32 [N, 3] in 0..255 from colours [N, 3] in 0..255."""
        c = np.asarray(c, np.float32)
        if self.contrast == 1.0 and not np.any(self.shift):
            return c
        out = (c - 127.5) * np.float32(self.contrast) + 127.5 + self.shift.astype(np.float32)
        return np.clip(out, 0.0, 255.0)


def identity_transform() -> GroupTransform:
    """No augmentation: positions and colours pass unchanged (voxels stay on the data grid)."""
    return GroupTransform()


def _quarter_turns(step: float) -> bool:
    return step > 0 and step % 90 == 0


def _heading(cfg: AugmentConfig, rng: np.random.Generator) -> float:
    """Rotation about z in degrees: uniform in [-rotate_z, rotate_z], or uniform over the distinct
    headings among the step's multiples there."""
    if cfg.rotate_z <= 0:
        return 0.0
    if cfg.rotate_z_step <= 0:
        return float(rng.uniform(-cfg.rotate_z, cfg.rotate_z))
    k = int(cfg.rotate_z // cfg.rotate_z_step)
    headings = np.unique(np.arange(-k, k + 1) * cfg.rotate_z_step % 360.0)  # 180 = -180 once
    return float(headings[rng.integers(len(headings))])


def _rotation_z(degrees: float) -> np.ndarray:
    """float [3, 3] rotation about z; exact (entries 0 / +-1) for multiples of 90 degrees."""
    if degrees % 90 == 0:
        c, s = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(degrees // 90) % 4]
    else:
        c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sample_transform(
    cfg: AugmentConfig | None,
    rng: np.random.Generator,
    ref_points: np.ndarray,
) -> GroupTransform:
    """Draw one transform for a group.

    Args:
        cfg: ranges; None gives the identity (no re-centring either).
        rng: the group's generator (the only source of randomness).
        ref_points: float [N, 3] points of the complete scene; their xy-centre (and z minimum)
            is the rotation centre and their bounding box the elastic grid's extent.
    """
    if cfg is None:
        return identity_transform()
    ref = np.asarray(ref_points, np.float64)
    if ref.ndim != 2 or ref.shape[1] != 3:
        raise ValueError(f"ref_points: expected shape [N, 3], got {list(ref.shape)}")
    if ref.shape[0]:
        lo, hi = ref.min(0), ref.max(0)
        center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    else:
        lo = hi = center = np.zeros(3)
    rot = _rotation_z(_heading(cfg, rng))
    if _quarter_turns(cfg.rotate_z_step) and ref.shape[0]:  # centre on a scene point: grid-exact
        center[:2] = ref[np.argmin(np.abs(ref[:, :2] - center[:2]).sum(1)), :2]
    flip = np.ones(3)
    if rng.random() < cfg.flip_x:
        flip[0] = -1.0
    if rng.random() < cfg.flip_y:
        flip[1] = -1.0
    rot = rot @ np.diag(flip)
    scale = float(rng.uniform(cfg.scale[0], cfg.scale[1]))
    offset = rng.uniform(0.0, cfg.translate, size=3) if cfg.translate > 0 else np.zeros(3)
    fields = []
    for gran, mag in cfg.elastic:
        span = (hi - lo) + 2 * gran
        dims = np.maximum(np.ceil(span / gran).astype(int) + 1, 2)
        noise = _blur(rng.standard_normal((3, *dims)).astype(np.float32))
        fields.append(ElasticField(lo - center - gran, float(gran), float(mag), noise))
    contrast, shift = sample_color_jitter(cfg.brightness, cfg.contrast, cfg.color_gain, rng)
    return GroupTransform(center, rot, scale, offset, tuple(fields), contrast, shift)


def sample_color_jitter(
    brightness: float, contrast: float, color_gain: float, rng: np.random.Generator
) -> tuple[float, np.ndarray]:
    """(contrast factor, shift float [3] in 0..255 units) of :class:`GroupTransform`'s colour jitter:
    contrast in ``1 +- contrast``, one brightness shift ``+- brightness * 255`` for all channels plus
    ``+- color_gain * 255`` per channel."""
    factor = 1.0 + float(rng.uniform(-contrast, contrast))
    shift = np.full(3, rng.uniform(-brightness, brightness) * 255.0)
    return factor, shift + rng.uniform(-color_gain, color_gain, size=3) * 255.0
