"""2D geometry of floor plans (metres, xy): rotations, oriented boxes and their overlap, points
and boxes inside a polygon."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def rotation_2d(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def rotate_2d(pts: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate [N,2] points by yaw (elementwise: no BLAS threads for many tiny products)."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = pts[:, 0], pts[:, 1]
    return np.stack([c * x - s * y, s * x + c * y], 1)


@dataclass
class OrientedBox:
    """A footprint rectangle (centre [2], half sizes [2] along local x/y, yaw rad) over z0..z1 m."""

    center: np.ndarray
    half: np.ndarray
    yaw: float
    z0: float
    z1: float

    def corners(self) -> np.ndarray:
        """[4,2] corners, counter-clockwise."""
        hw, hd = self.half
        loc = np.array([[-hw, -hd], [hw, -hd], [hw, hd], [-hw, hd]])
        return loc @ rotation_2d(self.yaw).T + self.center

    def to_local(self, pts: np.ndarray) -> np.ndarray:
        """World xy [N,2] -> box-local xy [N,2]."""
        return rotate_2d(np.asarray(pts, dtype=np.float64) - self.center, -self.yaw)


def boxes_overlap(a: OrientedBox, b: OrientedBox, eps: float = 1e-6) -> bool:
    """True if the boxes' height ranges overlap and their 2D footprints overlap (SAT test)."""
    if a.z1 <= b.z0 + eps or b.z1 <= a.z0 + eps:
        return False
    ca, cb = a.corners(), b.corners()
    for yaw in (a.yaw, b.yaw):
        r = rotation_2d(yaw)
        for axis in (r[:, 0], r[:, 1]):
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() + eps or pb.max() <= pa.min() + eps:
                return False
    return True


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """bool [N]: points [N,2] strictly-ish inside the simple polygon [P,2] (even-odd rule)."""
    pts = np.atleast_2d(pts)
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.count_nonzero(cond & (x < xint), axis=1) % 2) == 1


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < -1e-12) and (d3 * d4 < -1e-12)


def box_inside_polygon(box: OrientedBox, poly: np.ndarray) -> bool:
    """True if the footprint of ``box`` lies inside the polygon."""
    c = box.corners()
    if not points_in_polygon(c, poly).all():
        return False
    loc = box.to_local(poly)
    if np.any((np.abs(loc[:, 0]) < box.half[0] - 1e-9) & (np.abs(loc[:, 1]) < box.half[1] - 1e-9)):
        return False
    for i in range(4):
        for j in range(len(poly)):
            if _segments_cross(c[i], c[(i + 1) % 4], poly[j], poly[(j + 1) % len(poly)]):
                return False
    return True
