"""Colour helpers of the room generator: HSV colours and per-face colour jitter (RGB uint8)."""

from __future__ import annotations

import colorsys

import numpy as np


def jitter_colors(colors: np.ndarray, rng: np.random.Generator, hue: float = 0.04,
                  sat: tuple[float, float] = (0.8, 1.2), val: tuple[float, float] = (0.8, 1.15)) -> np.ndarray:
    """Per-instance material variation: one random HSV shift applied to uint8 [N,3] colours."""
    dh = rng.uniform(-hue, hue)
    ds = rng.uniform(*sat)
    dv = rng.uniform(*val)
    rgb = colors.astype(np.float32) / 255.0
    h, s, v = _rgb_to_hsv(rgb)
    h = np.mod(h + dh, 1.0)
    s = np.clip(s * ds, 0.0, 1.0)
    v = np.clip(v * dv, 0.0, 1.0)
    return np.clip(np.rint(_hsv_to_rgb(h, s, v) * 255.0), 0, 255).astype(np.uint8)


def _rgb_to_hsv(rgb: np.ndarray):
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mx = rgb.max(-1)
    mn = rgb.min(-1)
    d = mx - mn
    s = np.where(mx > 0, d / np.maximum(mx, 1e-12), 0.0)
    dd = np.maximum(d, 1e-12)
    h = np.where(mx == r, ((g - b) / dd) % 6.0, np.where(mx == g, (b - r) / dd + 2.0, (r - g) / dd + 4.0))
    h = np.where(d > 0, h / 6.0, 0.0)
    return h, s, mx


def _hsv_to_rgb(h, s, v):
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [np.stack(x, -1) for x in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0
    )  # [6, N, 3]
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), 0)[0]


def hsv_color(h: float, s: float, v: float) -> tuple[int, int, int]:
    """uint8 RGB triple from HSV in [0,1]."""
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))
