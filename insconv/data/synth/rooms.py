"""Seeded synthetic furnished rooms as one labelled triangle mesh (`RoomMesh`).

A room is a rectangular or L-shaped floor plan (metres, world frame, Z up, floor at z = 0)
with walls, floor and ceiling, door and window openings cut into the walls and filled with
catalog door / window models (or procedural ones), and furniture from the Sweet Home 3D
catalogs placed by room-type rules: against walls, beside / in front of / around other
pieces, in rows (classroom), or free. Placement rejects any pair of objects whose 2D
oriented footprints overlap while their height ranges overlap, and any footprint leaving
the floor plan. Everything is drawn from ``numpy.random.default_rng(seed)``: the same seed
and catalog give the same room, bit for bit.

Labels: walls (incl. window / door reveals and skirting) = wall, floor = floor, both with
instance 0; the ceiling is ignore (-100, instance 0); every placed object (door, window,
curtain, picture, counter top, shower curtain, furniture) has a unique instance id > 0 and
its ScanNet-20 class in ``RoomMesh.instances``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from insconv.data.labels import IGNORE_INDEX, class_index
from insconv.data.synth.catalog import CatalogItem
from insconv.data.synth.colors import hsv_color, jitter_colors
from insconv.data.synth.furniture import FurnitureCatalog
from insconv.data.synth.geometry import (
    OrientedBox,
    box_inside_polygon,
    boxes_overlap,
    points_in_polygon,
    rotation_2d,
)
from insconv.data.synth.mesh import MeshBuilder, RoomMesh, box_mesh, place_local
from insconv.data.synth.room_specs import (
    FLOOR_COLORS,
    ROOM_SPECS,
    ROOM_TYPES,
    WALL_COLORS,
    Role,
    RoomSpec,
)

WALL = class_index("wall")
FLOOR = class_index("floor")


# ----------------------------------------------------------------------------- layout types


@dataclass
class Wall:
    """Polygon edge ``index`` from p0 to p1: direction u, inward normal n, length (m)."""

    index: int
    p0: np.ndarray
    p1: np.ndarray
    u: np.ndarray
    n: np.ndarray
    length: float

    @property
    def yaw(self) -> float:
        """Yaw that turns a local front (-y) towards the room (along n)."""
        return math.atan2(self.n[0], -self.n[1])

    def point(self, s: float, offset: float = 0.0) -> np.ndarray:
        return self.p0 + self.u * s + self.n * offset


@dataclass
class Opening:
    """A door or window hole in wall ``wall`` spanning s0..s1 along it and z0..z1 (m)."""

    wall: int
    s0: float
    s1: float
    z0: float
    z1: float
    kind: str  # "door" | "window"


@dataclass
class PlacedObject:
    """One labelled object: its instance id, class, source and collision box."""

    instance_id: int
    label: int
    source: str  # catalog item key, or "procedural:<kind>"
    box: OrientedBox
    role: str = ""


@dataclass
class RoomLayout:
    """The plan behind a `RoomMesh`: polygon [P,2] (CCW), rectangles, openings, objects."""

    room_type: str
    polygon: np.ndarray
    rects: list[tuple[float, float, float, float]]
    height: float
    wall_thickness: float
    walls: list[Wall]
    openings: list[Opening] = field(default_factory=list)
    objects: list[PlacedObject] = field(default_factory=list)
    keepouts: list[OrientedBox] = field(default_factory=list)


# ----------------------------------------------------------------------------- plan


def _make_plan(spec: RoomSpec, rng: np.random.Generator, shape: str | None, size):
    if size is not None:
        w, d = float(size[0]), float(size[1])
    else:
        w, d = rng.uniform(*spec.width), rng.uniform(*spec.depth)
    if shape is None:
        shape = "L" if rng.random() < spec.l_shape_prob else "rect"
    if shape not in ("rect", "L"):
        raise ValueError(f"generate_room: argument 'shape' must be 'rect', 'L' or None, got {shape!r}")
    if not (w >= 1.5 and d >= 1.5):
        raise ValueError(f"generate_room: argument 'size' must be at least 1.5 x 1.5 m, got {w:.2f} x {d:.2f}")
    if shape == "rect":
        poly = np.array([[0, 0], [w, 0], [w, d], [0, d]], dtype=np.float64)
        rects = [(0.0, 0.0, w, d)]
    else:
        cw = w * rng.uniform(0.3, 0.5)
        cd = d * rng.uniform(0.3, 0.5)
        poly = np.array([[0, 0], [w, 0], [w, d - cd], [w - cw, d - cd], [w - cw, d], [0, d]], dtype=np.float64)
        rects = [(0.0, 0.0, w, d - cd), (0.0, d - cd, w - cw, d)]
        k = int(rng.integers(4))  # rotate the cut to any corner (keeps CCW order)
        for _ in range(k):
            poly = np.stack([-poly[:, 1], poly[:, 0]], 1)
            rects = [(-y1, x0, -y0, x1) for (x0, y0, x1, y1) in rects]
        lo = poly.min(0)
        poly = poly - lo
        rects = [(x0 - lo[0], y0 - lo[1], x1 - lo[0], y1 - lo[1]) for (x0, y0, x1, y1) in rects]
    poly = np.round(poly, 6)
    walls = []
    for i in range(len(poly)):
        p0, p1 = poly[i], poly[(i + 1) % len(poly)]
        length = float(np.linalg.norm(p1 - p0))
        u = (p1 - p0) / length
        walls.append(Wall(i, p0, p1, u, np.array([-u[1], u[0]]), length))
    return poly, rects, walls


# ----------------------------------------------------------------------------- generator


class _Generator:
    def __init__(self, seed: int, room_type: str, catalog: FurnitureCatalog | None, spec: RoomSpec,
                 shape: str | None, size, ceiling: bool, max_objects: int | None):
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.room_type = room_type
        self.catalog = catalog
        self.spec = spec
        self.ceiling = ceiling
        self.max_objects = max_objects
        self.height = float(self.rng.uniform(*spec.height))
        self.thickness = float(self.rng.uniform(0.1, 0.2))
        poly, rects, walls = _make_plan(spec, self.rng, shape, size)
        self.layout = RoomLayout(room_type, poly, rects, self.height, self.thickness, walls)
        self.mb = MeshBuilder()
        self.instances: dict[int, int] = {}
        self.by_role: dict[str, list[PlacedObject]] = {}
        self._walk_init()

    # -- bookkeeping ---------------------------------------------------------------------
    @property
    def walls(self) -> list[Wall]:
        return self.layout.walls

    def _budget_left(self) -> bool:
        return self.max_objects is None or len(self.layout.objects) < self.max_objects

    def _fits(self, box: OrientedBox, inside: bool = True) -> bool:
        if inside and not box_inside_polygon(box, self.layout.polygon):
            return False
        for o in self.layout.objects:
            if boxes_overlap(box, o.box):
                return False
        for k in self.layout.keepouts:
            if boxes_overlap(box, k):
                return False
        return not inside or self._keeps_walkable(box)

    # walkable floor: a 0.1 m grid of cells at least WALK_RADIUS from walls and objects; a
    # new object may not cut a piece off the largest walkable region (walkways stay open)
    _WALK_CELL = 0.1
    _WALK_RADIUS = 0.3

    def _walk_init(self) -> None:
        poly = self.layout.polygon
        c = self._WALK_CELL
        self._walk_lo = poly.min(0)
        nx, ny = np.ceil((poly.max(0) - self._walk_lo) / c).astype(int)
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        self._walk_xy = self._walk_lo + (np.stack([gx, gy], -1) + 0.5) * c
        inside = points_in_polygon(self._walk_xy.reshape(-1, 2), poly).reshape(nx, ny)
        r = int(round(self._WALK_RADIUS / c))
        self._walk = ndimage.binary_erosion(inside, iterations=r, border_value=0)
        self._blocked = np.zeros_like(self._walk)
        self._largest = self._largest_region(self._walk)

    @staticmethod
    def _largest_region(mask: np.ndarray) -> int:
        lab, n = ndimage.label(mask)
        return int(np.bincount(lab.ravel())[1:].max()) if n else 0

    def _box_cells(self, box: OrientedBox) -> np.ndarray | None:
        if box.z0 >= 2.0 or box.z1 <= 0.1:
            return None
        loc = box.to_local(self._walk_xy.reshape(-1, 2))
        half = box.half + self._WALK_RADIUS
        return ((np.abs(loc[:, 0]) <= half[0]) & (np.abs(loc[:, 1]) <= half[1])).reshape(self._walk.shape)

    def _keeps_walkable(self, box: OrientedBox) -> bool:
        m = self._box_cells(box)
        if m is None:
            return True
        free = self._walk & ~self._blocked
        lost = int((m & free).sum())
        if lost == 0:
            return True
        return self._largest_region(free & ~m) >= self._largest - lost - min(40, 0.15 * self._largest)

    def _commit_walk(self, box: OrientedBox) -> None:
        m = self._box_cells(box)
        if m is not None and (m & self._walk & ~self._blocked).any():
            self._blocked |= m
            self._largest = self._largest_region(self._walk & ~self._blocked)

    def _register(self, label: int, source: str, box: OrientedBox, role: str) -> PlacedObject:
        iid = len(self.layout.objects) + 1
        obj = PlacedObject(iid, label, source, box, role)
        self._commit_walk(box)
        self.layout.objects.append(obj)
        self.instances[iid] = label
        self.by_role.setdefault(role, []).append(obj)
        return obj

    def _add_item(self, item: CatalogItem, size: np.ndarray, box: OrientedBox, role: str,
                  label: int | None = None, jitter: float = 1.0) -> PlacedObject:
        lab = self.catalog.label_of(item) if label is None else label
        obj = self._register(lab, item.key, box, role)
        m = self.catalog.mesh(item)
        ext = m.extent
        scale = np.where(ext > 1e-6, size / np.maximum(ext, 1e-12), 1.0)
        v = m.vertices.astype(np.float64) * scale
        colors = m.face_colors
        if jitter > 0:
            colors = jitter_colors(colors, self.rng, hue=0.04 * jitter, sat=(1 - 0.2 * jitter, 1 + 0.2 * jitter),
                                   val=(1 - 0.2 * jitter, 1 + 0.15 * jitter))
        self.mb.add(place_local(v, box.center, box.yaw, box.z0), m.faces, colors, lab, obj.instance_id)
        return obj

    def _candidates(self, role: Role) -> list[CatalogItem]:
        if self.catalog is None:
            return []
        items = self.catalog.select(class_index(role.label), names=role.names, exclude_names=role.exclude)
        out = []
        for it in items:
            if role.max_height is not None and it.height > role.max_height:
                continue
            if role.min_height is not None and it.height < role.min_height:
                continue
            if role.max_width is not None and it.width > role.max_width:
                continue
            if role.min_width is not None and it.width < role.min_width:
                continue
            if it.height > self.height - 0.1:
                continue
            out.append(it)
        return out

    def _instance_size(self, item: CatalogItem) -> np.ndarray:
        s = self.rng.uniform(0.92, 1.08) * self.rng.uniform(0.97, 1.03, size=3)
        size = item.size * s
        size[2] = min(size[2], self.height - 0.08 - item.elevation)
        return size

    # -- structure -----------------------------------------------------------------------
    def build_shell(self) -> None:
        rng, spec, H = self.rng, self.spec, self.height
        wall_rgb = hsv_color(*WALL_COLORS[int(rng.integers(len(WALL_COLORS)))])
        wall_rgb = tuple(int(np.clip(c * rng.uniform(0.95, 1.03), 0, 255)) for c in wall_rgb)
        self.wall_rgb = np.array(wall_rgb, dtype=np.uint8)
        self._floor(spec.floor)
        if self.ceiling:
            crgb = np.array(hsv_color(0.1, 0.03, rng.uniform(0.88, 0.97)), dtype=np.uint8)
            for x0, y0, x1, y1 in self.layout.rects:
                self.mb.quad((x0, y0, H), (x1, y0, H), (x1, y1, H), (x0, y1, H), (0, 0, -1), crgb, IGNORE_INDEX)
        self._openings()
        self._walls()

    def _floor(self, kind: str) -> None:
        rng = self.rng
        base = FLOOR_COLORS[kind][int(rng.integers(len(FLOOR_COLORS[kind])))]
        h, s, v = base[0] + rng.uniform(-0.02, 0.02), base[1] * rng.uniform(0.8, 1.2), base[2] * rng.uniform(0.85, 1.1)
        if kind == "wood":
            tw, td = rng.uniform(0.12, 0.22), rng.uniform(0.9, 1.5)
            if rng.random() < 0.5:
                tw, td = td, tw
        elif kind == "tiles":
            tw = td = rng.uniform(0.3, 0.6)
        else:
            tw = td = 1.0
        alt = rng.random() < 0.3 and kind == "tiles"
        self.floor_rgb = np.array(hsv_color(h, s, v), dtype=np.uint8)
        for x0, y0, x1, y1 in self.layout.rects:
            nx, ny = max(1, round((x1 - x0) / tw)), max(1, round((y1 - y0) / td))
            xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
            for i in range(nx):
                for j in range(ny):
                    if alt and (i + j) % 2:
                        col = hsv_color(h, s * 0.5, v * 0.7)
                    else:
                        col = hsv_color(h + rng.normal(0, 0.005), s * rng.uniform(0.9, 1.1),
                                        v * rng.uniform(0.92, 1.06))
                    self.mb.quad((xs[i], ys[j], 0), (xs[i + 1], ys[j], 0), (xs[i + 1], ys[j + 1], 0),
                                 (xs[i], ys[j + 1], 0), (0, 0, 1), col, FLOOR)

    def _free_interval(self, wall: Wall, width: float, margin: float = 0.25) -> float | None:
        busy = [(o.s0, o.s1) for o in self.layout.openings if o.wall == wall.index]
        for _ in range(30):
            lo, hi = margin + width / 2, wall.length - margin - width / 2
            if hi < lo:
                return None
            s = float(self.rng.uniform(lo, hi))
            if all(s + width / 2 + 0.3 <= b0 or s - width / 2 - 0.3 >= b1 for b0, b1 in busy):
                return s
        return None

    def _pick_wall(self, min_len: float, exclude: set[int] = frozenset()) -> Wall | None:
        ws = [w for w in self.walls if w.length >= min_len and w.index not in exclude]
        if not ws:
            return None
        p = np.array([w.length for w in ws])
        return ws[int(self.rng.choice(len(ws), p=p / p.sum()))]

    def _openings(self) -> None:
        rng, spec, H = self.rng, self.spec, self.height
        door_items = self._door_window_items("door")
        window_items = self._door_window_items("window")
        n_doors = int(rng.integers(spec.doors[0], spec.doors[1] + 1))
        for _ in range(n_doors):
            double = rng.random() < spec.double_door_prob
            cands = [it for it in door_items if (it.width > 1.2) == double] or door_items
            item = cands[int(rng.integers(len(cands)))] if cands else None
            w = (item.width if item else (1.5 if double else 0.9)) * rng.uniform(0.95, 1.05)
            h = min((item.height if item else 2.05) * rng.uniform(0.97, 1.03), H - 0.15)
            wall = self._pick_wall(w + 0.6)
            if wall is None:
                continue
            s = self._free_interval(wall, w)
            if s is None:
                continue
            op = Opening(wall.index, s - w / 2, s + w / 2, 0.0, h, "door")
            if not self._fill_opening(op, item, wall):
                continue
            # keep the door swing / walkway free
            c = wall.point(s, 0.4)
            self.layout.keepouts.append(OrientedBox(c, np.array([w / 2 + 0.1, 0.4]), wall.yaw, 0.0, h))
        n_win = int(rng.integers(spec.windows[0], spec.windows[1] + 1))
        for _ in range(n_win):
            item = window_items[int(rng.integers(len(window_items)))] if window_items else None
            if item is not None and item.height > 1.7:  # French window, down to the floor
                z0 = rng.uniform(0.05, 0.15)
                h = min(item.height, H - 0.25 - z0)
            else:
                z0 = rng.uniform(0.8, 1.0) if self.room_type != "bathroom" else rng.uniform(1.1, 1.4)
                h = (item.height if item else rng.uniform(1.0, 1.4)) * rng.uniform(0.9, 1.1)
                h = min(h, H - 0.2 - z0)
            if h < 0.4:
                continue
            w = (item.width if item else rng.uniform(0.7, 1.8)) * rng.uniform(0.9, 1.2)
            wall = self._pick_wall(w + 0.6)
            if wall is None:
                continue
            s = self._free_interval(wall, w)
            if s is None:
                continue
            op = Opening(wall.index, s - w / 2, s + w / 2, z0, z0 + h, "window")
            self._fill_opening(op, item, wall)
        for op in [o for o in self.layout.openings if o.kind == "window"]:
            wall = self.walls[op.wall]
            if rng.random() < spec.curtain_prob:
                self._curtains(op, wall)
            c = wall.point((op.s0 + op.s1) / 2, 0.07)
            self.layout.keepouts.append(
                OrientedBox(c, np.array([(op.s1 - op.s0) / 2 + 0.05, 0.07]), wall.yaw, op.z0, op.z1)
            )

    def _door_window_items(self, kind: str) -> list[CatalogItem]:
        if self.catalog is None:
            return []
        items = self.catalog.select(kind, category="doors and windows")
        if kind == "door":
            return [it for it in items if 1.85 <= it.height <= 2.35 and 0.6 <= it.width <= 1.9]
        return [it for it in items if 0.4 <= it.width <= 2.6 and it.height <= 2.4]

    def _fill_opening(self, op: Opening, item: CatalogItem | None, wall: Wall) -> bool:
        """Register the opening and its door / window object; False if the object collides."""
        t = self.thickness
        w, h = op.s1 - op.s0, op.z1 - op.z0
        label = class_index(op.kind)
        depth = t if item is None else min(item.depth, t + 0.04)
        center = wall.point((op.s0 + op.s1) / 2, -t / 2)
        box = OrientedBox(center, np.array([w / 2, depth / 2]), wall.yaw, op.z0, op.z1)
        if not self._fits(box, inside=False):
            return False
        self.layout.openings.append(op)
        if item is not None:
            self._add_item(item, np.array([w, depth, h]), box, op.kind, label=label, jitter=0.4)
            return True
        obj = self._register(label, f"procedural:{op.kind}", box, op.kind)
        parts = []
        if op.kind == "door":
            leaf = hsv_color(self.rng.uniform(0.05, 0.12), self.rng.uniform(0.1, 0.6), self.rng.uniform(0.4, 0.95))
            parts.append((box_mesh((-w / 2 + 0.01, -0.02, 0.0), (w / 2 - 0.01, 0.02, h - 0.01)), leaf))
            parts.append((box_mesh((w / 2 - 0.12, -0.05, 0.95), (w / 2 - 0.06, -0.02, 1.0)), (180, 180, 185)))
        else:
            frame = hsv_color(0.1, 0.05, self.rng.uniform(0.8, 0.98))
            f = 0.05
            for lo, hi in (((-w / 2, -0.03, 0), (w / 2, 0.03, f)), ((-w / 2, -0.03, h - f), (w / 2, 0.03, h)),
                           ((-w / 2, -0.03, 0), (-w / 2 + f, 0.03, h)), ((w / 2 - f, -0.03, 0), (w / 2, 0.03, h)),
                           ((-f / 2, -0.03, f), (f / 2, 0.03, h - f))):
                parts.append((box_mesh(lo, hi), frame))
            parts.append((box_mesh((-w / 2 + f, -0.005, f), (w / 2 - f, 0.005, h - f)), (170, 190, 200)))
        for (v, fc), col in parts:
            self.mb.add(place_local(v, box.center, box.yaw, box.z0), fc, col, label, obj.instance_id)
        return True

    def _curtains(self, op: Opening, wall: Wall) -> None:
        rng = self.rng
        col = hsv_color(rng.uniform(0, 1), rng.uniform(0.15, 0.6), rng.uniform(0.35, 0.9))
        z1 = min(self.height - 0.05, op.z1 + rng.uniform(0.05, 0.25))
        z0 = 0.02 if rng.random() < 0.5 else max(0.02, op.z0 - rng.uniform(0.05, 0.2))
        for side in (-1, 1):
            cw = rng.uniform(0.25, 0.5)
            sc = op.s0 - cw / 2 - 0.02 if side < 0 else op.s1 + cw / 2 + 0.02
            if sc - cw / 2 < 0.02 or sc + cw / 2 > wall.length - 0.02:
                continue
            off = rng.uniform(0.06, 0.12)
            box = OrientedBox(wall.point(sc, off), np.array([cw / 2, 0.05]), wall.yaw, z0, z1)
            if not self._fits(box):
                continue
            obj = self._register(class_index("curtain"), "procedural:curtain", box, "curtain")
            v, f = _pleated_panel(cw, 0.035, z1 - z0, n_pleats=int(rng.integers(4, 9)))
            self.mb.add(place_local(v, box.center, box.yaw, z0), f, jitter_colors(np.array([col], np.uint8), rng)[0],
                        obj.label, obj.instance_id)

    def _walls(self) -> None:
        H, t, col = self.height, self.thickness, self.wall_rgb
        skirting = self.rng.random() < 0.7
        sk_col = np.array(hsv_color(0.08, self.rng.uniform(0.0, 0.4), self.rng.uniform(0.3, 0.95)), np.uint8)
        sk_h = self.rng.uniform(0.06, 0.1)
        for wall in self.walls:
            ops = [o for o in self.layout.openings if o.wall == wall.index]
            ss = sorted({0.0, wall.length, *[o.s0 for o in ops], *[o.s1 for o in ops]})
            zs = sorted({0.0, H, *[o.z0 for o in ops], *[o.z1 for o in ops]})
            n3 = np.array([wall.n[0], wall.n[1], 0.0])

            def P(s, z, off=0.0, wall=wall):
                p = wall.point(s, off)
                return (p[0], p[1], z)

            for a, b in zip(ss[:-1], ss[1:]):
                for c, d in zip(zs[:-1], zs[1:]):
                    sm, zm = (a + b) / 2, (c + d) / 2
                    if any(o.s0 < sm < o.s1 and o.z0 < zm < o.z1 for o in ops):
                        continue
                    self.mb.quad(P(a, c), P(b, c), P(b, d), P(a, d), n3, col, WALL)
            u3 = np.array([wall.u[0], wall.u[1], 0.0])
            for o in ops:  # reveals: the hole's sides through the wall thickness
                self.mb.quad(P(o.s0, o.z0), P(o.s0, o.z1), P(o.s0, o.z1, -t), P(o.s0, o.z0, -t), u3, col, WALL)
                self.mb.quad(P(o.s1, o.z0), P(o.s1, o.z1), P(o.s1, o.z1, -t), P(o.s1, o.z0, -t), -u3, col, WALL)
                self.mb.quad(P(o.s0, o.z1), P(o.s1, o.z1), P(o.s1, o.z1, -t), P(o.s0, o.z1, -t), (0, 0, -1), col, WALL)
                if o.z0 > 0:
                    self.mb.quad(P(o.s0, o.z0), P(o.s1, o.z0), P(o.s1, o.z0, -t), P(o.s0, o.z0, -t), (0, 0, 1),
                                 col, WALL)
                else:  # door threshold: the floor continues through the wall (seen under the leaf)
                    self.mb.quad(P(o.s0, 0), P(o.s1, 0), P(o.s1, 0, -t - 0.3), P(o.s0, 0, -t - 0.3), (0, 0, 1),
                                 self.floor_rgb, FLOOR)
            if skirting:
                doors = sorted((o.s0, o.s1) for o in ops if o.kind == "door")
                segs, cur = [], 0.0
                for d0, d1 in doors:
                    segs.append((cur, d0))
                    cur = d1
                segs.append((cur, wall.length))
                e = 0.012
                for a, b in segs:
                    if b - a < 0.02:
                        continue
                    self.mb.quad(P(a, 0, e), P(b, 0, e), P(b, sk_h, e), P(a, sk_h, e), n3, sk_col, WALL)
                    self.mb.quad(P(a, sk_h, 0), P(b, sk_h, 0), P(b, sk_h, e), P(a, sk_h, e), (0, 0, 1), sk_col, WALL)

    # -- furniture -----------------------------------------------------------------------
    def _try_place(self, role: Role, item: CatalogItem, make_box: Callable[[np.ndarray], OrientedBox | None],
                   attempts: int = 30, label: int | None = None) -> PlacedObject | None:
        for _ in range(attempts):
            size = self._instance_size(item)
            box = make_box(size)
            if box is not None and self._fits(box):
                return self._add_item(item, size, box, role.name, label=label)
        return None

    def _wall_box(self, wall: Wall, size: np.ndarray, z0: float, s: float | None = None,
                  gap: tuple[float, float] = (0.01, 0.04)) -> OrientedBox | None:
        w, d, h = size
        lo, hi = w / 2 + 0.01, wall.length - w / 2 - 0.01
        if hi < lo:
            return None
        if s is None:
            s = float(self.rng.uniform(lo, hi))
        off = d / 2 + self.rng.uniform(*gap)
        return OrientedBox(wall.point(s, off), np.array([w / 2, d / 2]), wall.yaw, z0, z0 + h)

    def _z0(self, role: Role, item: CatalogItem) -> float:
        return float(self.rng.uniform(*role.z0)) if role.z0 is not None else item.elevation

    def place_role(self, role: Role) -> None:
        rng = self.rng
        if role.prob < 1.0 and rng.random() >= role.prob:
            return
        cands = self._candidates(role)
        if not cands:
            return
        if role.place in ("front", "beside", "around"):
            anchors = self.by_role.get(role.anchor or "", [])
            for a in anchors:
                n = int(rng.integers(role.count[0], role.count[1] + 1))
                if role.place == "beside":
                    sides = list(rng.permutation([-1, 1]))[:n]
                else:
                    sides = list(range(n))
                for k in sides:
                    if not self._budget_left():
                        return
                    item = cands[int(rng.integers(len(cands)))]
                    self._try_place(role, item, lambda size, a=a, k=k: self._relative_box(role, a, size, k))
            return
        n = int(rng.integers(role.count[0], role.count[1] + 1))
        for _ in range(n):
            if not self._budget_left():
                return
            item = cands[int(rng.integers(len(cands)))]
            z0 = self._z0(role, item)
            if role.place == "corner":  # try every wall end, in random order
                ends = [(w, e) for w in self.walls for e in (0, 1)]
                order = iter(rng.permutation(len(ends)))

                def mk(size, z0=z0, ends=ends, order=order):
                    k = next(order, None)
                    if k is None:
                        return None
                    wall, e = ends[k]
                    s = size[0] / 2 + 0.01 if e == 0 else wall.length - size[0] / 2 - 0.01
                    return self._wall_box(wall, size, z0, s, role.gap)

                self._try_place(role, item, mk, attempts=len(ends))
            elif role.place in ("wall", "wallmount"):

                def mk(size, z0=z0):
                    wall = self._pick_wall(size[0] + 0.05)
                    if wall is None:
                        return None
                    s = None
                    if role.centered:
                        s = float(np.clip(wall.length / 2 + rng.normal(0, 0.15 * wall.length),
                                          size[0] / 2 + 0.01, wall.length - size[0] / 2 - 0.01))
                    return self._wall_box(wall, size, z0, s, role.gap)

                self._try_place(role, item, mk)
            else:  # free
                self._try_place(role, item, lambda size, z0=z0: self._free_box(size, z0), attempts=60)

    def _free_box(self, size: np.ndarray, z0: float, clearance: float = 0.45) -> OrientedBox | None:
        rng = self.rng
        lo, hi = self.layout.polygon.min(0), self.layout.polygon.max(0)
        c = rng.uniform(lo, hi)
        yaw = float(rng.integers(4)) * math.pi / 2 + (rng.normal(0, 0.12) if rng.random() < 0.5 else 0.0)
        # test containment with a walking clearance, but store the true footprint
        big = OrientedBox(c, size[:2] / 2 + clearance, yaw, z0, z0 + size[2])
        if not box_inside_polygon(big, self.layout.polygon):
            return None
        return OrientedBox(c, size[:2] / 2, yaw, z0, z0 + size[2])

    def _relative_box(self, role: Role, a: PlacedObject, size: np.ndarray, k: int) -> OrientedBox | None:
        rng = self.rng
        w, d, h = size
        ab = a.box
        r = rotation_2d(ab.yaw)
        ahw, ahd = ab.half
        gap = rng.uniform(*role.gap)
        z0 = 0.0
        if role.place == "front":
            f = r @ np.array([0.0, -1.0])
            lat = r @ np.array([1.0, 0.0]) * rng.uniform(-0.25, 0.25) * max(ahw - w / 2, 0.0)
            c = ab.center + f * (ahd + gap + d / 2) + lat
            yaw = ab.yaw + (math.pi if role.label in ("chair",) else 0.0)
            return OrientedBox(c, np.array([w / 2, d / 2]), yaw, z0, z0 + h)
        if role.place == "beside":
            side = 1.0 if k > 0 else -1.0
            c = ab.center + r @ np.array([side * (ahw + gap + w / 2), ahd - d / 2])
            return OrientedBox(c, np.array([w / 2, d / 2]), ab.yaw, z0, z0 + h)
        # around: pick a side of the anchor (long sides more often), face the anchor
        sides = [(np.array([0.0, -1.0]), ahd, ahw), (np.array([0.0, 1.0]), ahd, ahw),
                 (np.array([-1.0, 0.0]), ahw, ahd), (np.array([1.0, 0.0]), ahw, ahd)]
        wts = np.array([ahw, ahw, ahd, ahd]) + 1e-3
        dloc, dist, span = sides[int(rng.choice(4, p=wts / wts.sum()))]
        dirw = r @ dloc
        tang = np.array([-dirw[1], dirw[0]])
        off = rng.uniform(-1, 1) * max(span - w / 2, 0.0)
        c = ab.center + dirw * (dist + gap + d / 2) + tang * off
        yaw = math.atan2(-dirw[0], dirw[1])  # local front (-y) points to -dirw, at the anchor
        yaw += rng.normal(0, 0.08)
        return OrientedBox(c, np.array([w / 2, d / 2]), yaw, z0, z0 + h)

    # -- special layouts -----------------------------------------------------------------
    def kitchen_run(self) -> None:
        rng = self.rng
        if self.catalog is None:
            return
        base = self.catalog.select("cabinet", names="lower cabinet|small lower cabinet|drawers cabinet")
        base = [it for it in base if it.height < 1.0]
        sinks = self.catalog.select("sink", names="sink cabinet|sink")
        stoves = self.catalog.select("otherfurniture", names="large stove|cooker|oven|propane stove|washing machine")
        stoves = [it for it in stoves if it.height < 1.0]
        fridges = self.catalog.select("refrigerator", names="refrigerator|large fridge|fridge")
        uppers = self.catalog.select(
            "cabinet", names="upper cabinet|small upper cabinet|glass door cabinet|upper shelves cabinet")
        if not base:
            return
        walls = sorted(self.walls, key=lambda w: -w.length)
        n_runs = 1 if rng.random() < 0.6 or len(walls) < 2 else 2
        unit_h = rng.uniform(0.85, 0.92)
        unit_d = rng.uniform(0.58, 0.64)
        top_col = hsv_color(rng.uniform(0, 0.12), rng.uniform(0.0, 0.3), rng.uniform(0.2, 0.95))
        for wall in walls[:n_runs]:
            seq: list[tuple[str, CatalogItem]] = []
            if fridges and rng.random() < 0.8:
                seq.append(("fridge", fridges[int(rng.integers(len(fridges)))]))
            n_units = int(rng.integers(3, 8))
            special = []
            if sinks:
                special.append(("sink", sinks[int(rng.integers(len(sinks)))]))
            if stoves:
                special.append(("stove", stoves[int(rng.integers(len(stoves)))]))
            units = [("base", base[int(rng.integers(len(base)))]) for _ in range(n_units)]
            for sp in special:  # early in the run, so a short wall still gets them
                units.insert(int(rng.integers(min(3, len(units)) + 1)), sp)
            seq += units
            if rng.random() < 0.5:
                seq = seq[::-1]
            s = rng.uniform(0.01, 0.3)
            run: list[tuple[str, PlacedObject, float, float]] = []
            for kind, item in seq:
                size = self._instance_size(item)
                if kind != "fridge":
                    size[1] = unit_d
                    if kind == "base":
                        size[2] = unit_h
                if s + size[0] + 0.01 > wall.length:
                    break
                box = self._wall_box(wall, size, 0.0, s + size[0] / 2, (0.01, 0.015))
                if box is None or not self._fits(box):
                    s += size[0] + 0.02
                    continue
                obj = self._add_item(item, size, box, f"kitchen_{kind}")
                run.append((kind, obj, s, s + size[0]))
                s += size[0] + 0.002
            # counter top over each stretch of consecutive plain base units
            stretch: list[tuple[float, float]] = []
            for kind, _obj, s0, s1 in run + [("end", None, 0.0, 0.0)]:
                if kind == "base" and (not stretch or s0 - stretch[-1][1] < 0.01):
                    stretch.append((s0, s1))
                    continue
                if stretch:
                    self._counter_top(wall, stretch[0][0], stretch[-1][1], unit_h, unit_d, top_col)
                stretch = [(s0, s1)] if kind == "base" else []
            # upper cabinets above some base units
            for kind, _obj, s0, s1 in run:
                if kind not in ("base", "sink") or not uppers or rng.random() > 0.6:
                    continue
                item = uppers[int(rng.integers(len(uppers)))]
                size = self._instance_size(item)
                size[0] = min(size[0], s1 - s0)
                size[1] = min(size[1], 0.4)
                z0 = rng.uniform(1.4, 1.55)
                if z0 + size[2] > self.height - 0.05:
                    continue
                box = self._wall_box(wall, size, z0, (s0 + s1) / 2, (0.01, 0.015))
                if box is not None and self._fits(box):
                    self._add_item(item, size, box, "kitchen_upper")

    def _counter_top(self, wall: Wall, s0: float, s1: float, z: float, d: float, col) -> None:
        th = 0.035
        depth = d + 0.03
        box = OrientedBox(wall.point((s0 + s1) / 2, depth / 2 + 0.005), np.array([(s1 - s0) / 2, depth / 2]),
                          wall.yaw, z + 1e-4, z + th)
        if not self._fits(box):
            return
        obj = self._register(class_index("counter"), "procedural:counter", box, "counter_top")
        v, f = box_mesh((-(s1 - s0) / 2, -depth / 2, 0), ((s1 - s0) / 2, depth / 2, th - 1e-4))
        self.mb.add(place_local(v, box.center, box.yaw, box.z0), f, _top_color(col, self.rng), obj.label,
                    obj.instance_id)

    def classroom_rows(self) -> None:
        rng = self.rng
        if self.catalog is None:
            return
        desks = [it for it in self.catalog.select("desk", names="desk|desk table|wooden desk") if it.width <= 1.45]
        chairs = self.catalog.select("chair", names="class seat|chair|plastic chair|oak chair")
        if not desks:
            return
        front = max(self.walls, key=lambda w: w.length - 10.0 * any(o.wall == w.index for o in self.layout.openings))
        desk_item = desks[int(rng.integers(len(desks)))]
        chair_item = chairs[int(rng.integers(len(chairs)))] if chairs else None
        teacher = self._wall_box(front, self._instance_size(desk_item), 0.0, front.length / 2, (0.6, 0.9))
        if teacher is not None:
            teacher.yaw += math.pi
            if self._fits(teacher):
                size = np.array([teacher.half[0] * 2, teacher.half[1] * 2, teacher.z1 - teacher.z0])
                self._add_item(desk_item, size, teacher, "teacher_desk")
        dsize = desk_item.size
        csize = chair_item.size if chair_item is not None else np.zeros(3)
        col_pitch = dsize[0] + rng.uniform(0.7, 0.95)
        row_pitch = dsize[1] + csize[1] + rng.uniform(0.7, 0.95)
        dist = rng.uniform(2.0, 2.6)
        while self._budget_left():
            placed_row = False
            ncols = int((front.length - 0.6) // col_pitch)
            if ncols < 1:
                break
            start = (front.length - ncols * col_pitch) / 2 + col_pitch / 2
            for ci in range(ncols):
                if not self._budget_left():
                    break
                size = self._instance_size(desk_item)
                s = start + ci * col_pitch
                box = OrientedBox(front.point(s, dist + dsize[1] / 2), size[:2] / 2, front.yaw, 0.0, size[2])
                if not self._fits(box):
                    continue
                desk = self._add_item(desk_item, size, box, "student_desk")
                placed_row = True
                if chair_item is not None and self._budget_left():
                    role = Role("student_chair", "chair", place="front", gap=(0.02, 0.15))
                    self._try_place(role, chair_item, lambda sz, a=desk, role=role: self._relative_box(role, a, sz, 0),
                                    attempts=5)
            dist += row_pitch
            if not placed_row and dist > max(self.layout.polygon.max(0) - self.layout.polygon.min(0)):
                break

    def bathroom_extras(self) -> None:
        rng = self.rng
        for tub in self.by_role.get("bathtub", []):
            if rng.random() > 0.7:
                continue
            b = tub.box
            r = rotation_2d(b.yaw)
            cw = 2 * b.half[0] * rng.uniform(0.35, 0.8)
            side = 1.0 if rng.random() < 0.5 else -1.0
            c = b.center + r @ np.array([side * (b.half[0] - cw / 2), -b.half[1] + 0.04])
            z0 = b.z1 + 0.03
            z1 = min(self.height - 0.05, rng.uniform(1.9, 2.1))
            if z1 - z0 < 0.5:
                continue
            box = OrientedBox(c, np.array([cw / 2, 0.04]), b.yaw, z0, z1)
            if not self._fits(box):
                continue
            obj = self._register(class_index("shower curtain"), "procedural:shower_curtain", box, "shower_curtain")
            v, f = _pleated_panel(cw, 0.03, z1 - z0, n_pleats=int(rng.integers(5, 10)))
            col = hsv_color(rng.uniform(0, 1), rng.uniform(0.0, 0.5), rng.uniform(0.6, 0.98))
            self.mb.add(place_local(v, box.center, box.yaw, z0), f, col, obj.label, obj.instance_id)

    def pictures(self) -> None:
        rng = self.rng
        n = int(rng.integers(self.spec.pictures[0], self.spec.pictures[1] + 1))
        for _ in range(n):
            if not self._budget_left():
                return
            w, h = rng.uniform(0.3, 1.1), rng.uniform(0.25, 0.8)
            d = rng.uniform(0.015, 0.04)
            zc = rng.uniform(1.3, 1.7)
            z0 = zc - h / 2
            if z0 + h > self.height - 0.15:
                continue
            for _ in range(20):
                wall = self._pick_wall(w + 0.2)
                if wall is None:
                    break
                box = self._wall_box(wall, np.array([w, d, h]), z0, None, (0.003, 0.006))
                if box is not None and self._fits(box):
                    self._picture(box, w, d, h)
                    break

    def _picture(self, box: OrientedBox, w: float, d: float, h: float) -> None:
        rng = self.rng
        obj = self._register(class_index("picture"), "procedural:picture", box, "picture")
        fr = rng.uniform(0.015, 0.05)
        frame_col = hsv_color(rng.uniform(0.05, 0.12), rng.uniform(0.0, 0.7), rng.uniform(0.1, 0.95))
        v, f = box_mesh((-w / 2, -d / 2 + 0.004, 0), (w / 2, d / 2, h))
        self.mb.add(place_local(v, box.center, box.yaw, box.z0), f, frame_col, obj.label, obj.instance_id)
        # canvas: a few coloured patches just in front of the frame's back
        nx, nz = int(rng.integers(1, 5)), int(rng.integers(1, 4))
        xs = np.linspace(-w / 2 + fr, w / 2 - fr, nx + 1)
        zs = np.linspace(fr, h - fr, nz + 1)
        hue = rng.uniform(0, 1)
        y = -d / 2 + 0.002
        r = rotation_2d(box.yaw)
        for i in range(nx):
            for j in range(nz):
                col = hsv_color(hue + rng.normal(0, 0.15), rng.uniform(0.2, 0.9), rng.uniform(0.3, 1.0))
                q = np.array([[xs[i], y, zs[j]], [xs[i + 1], y, zs[j]], [xs[i + 1], y, zs[j + 1]],
                              [xs[i], y, zs[j + 1]]])
                qw = place_local(q, box.center, box.yaw, box.z0)
                nrm = np.append(r @ np.array([0.0, -1.0]), 0.0)
                self.mb.quad(*qw, nrm, col, obj.label, obj.instance_id)

    def run(self) -> tuple[RoomMesh, RoomLayout]:
        self.build_shell()
        if self.room_type == "kitchen":
            self.kitchen_run()
        if self.room_type == "classroom":
            self.classroom_rows()
        for role in self.spec.roles:
            self.place_role(role)
        if self.room_type == "bathroom":
            self.bathroom_extras()
        self.pictures()
        name = f"{self.room_type}_{self.seed:06d}"
        return self.mb.build(self.instances, name), self.layout


def _top_color(col, rng: np.random.Generator) -> np.ndarray:
    """A counter-top colour with a little per-instance variation, uint8 [3]."""
    return jitter_colors(np.array([col], dtype=np.uint8), rng, hue=0.02, sat=(0.9, 1.1), val=(0.9, 1.1))[0]


def _pleated_panel(width: float, amplitude: float, height: float, n_pleats: int = 6):
    """A vertical pleated sheet in the local frame: x in [-w/2, w/2], y = wave, z in [0, h]."""
    nx = n_pleats * 4 + 1
    x = np.linspace(-width / 2, width / 2, nx)
    y = amplitude * np.sin(np.linspace(0, 2 * math.pi * n_pleats, nx))
    nz = 3
    z = np.linspace(0, height, nz)
    v = np.array([[xi, yi, zi] for zi in z for xi, yi in zip(x, y)])
    faces = []
    for j in range(nz - 1):
        for i in range(nx - 1):
            a, b = j * nx + i, j * nx + i + 1
            c, d = a + nx, b + nx
            faces += [[a, b, d], [a, d, c]]
    return v, np.array(faces)


# ----------------------------------------------------------------------------- public API


@functools.lru_cache(maxsize=2)
def _default_catalog() -> FurnitureCatalog:
    return FurnitureCatalog.load()


def generate_room_with_layout(
    seed: int,
    room_type: str | None = None,
    catalog: FurnitureCatalog | None = None,
    *,
    shape: str | None = None,
    size: tuple[float, float] | None = None,
    ceiling: bool = True,
    max_objects: int | None = None,
    use_catalog: bool = True,
) -> tuple[RoomMesh, RoomLayout]:
    """Like `generate_room`, also returning the `RoomLayout` (plan, openings, object boxes)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"generate_room: argument 'seed' must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng([int(seed), 7])
    if room_type is None:
        room_type = ROOM_TYPES[int(rng.integers(len(ROOM_TYPES)))]
    if room_type not in ROOM_SPECS:
        raise ValueError(f"generate_room: argument 'room_type' must be one of {ROOM_TYPES}, got {room_type!r}")
    if max_objects is not None and max_objects < 0:
        raise ValueError(f"generate_room: argument 'max_objects' must be >= 0, got {max_objects}")
    if use_catalog and catalog is None:
        catalog = _default_catalog()
    gen = _Generator(int(seed), room_type, catalog if use_catalog else None, ROOM_SPECS[room_type], shape, size,
                     ceiling, max_objects)
    return gen.run()


def generate_room(
    seed: int,
    room_type: str | None = None,
    catalog: FurnitureCatalog | None = None,
    *,
    shape: str | None = None,
    size: tuple[float, float] | None = None,
    ceiling: bool = True,
    max_objects: int | None = None,
    use_catalog: bool = True,
) -> RoomMesh:
    """A furnished room, deterministic in (seed, room_type, catalog and the other arguments).

    Args:
        seed: non-negative int.
        room_type: one of ``ROOM_TYPES``; None draws one from the seed.
        catalog: furniture catalog; None loads the system Sweet Home 3D catalogs (cached per
            process, meshes cached under ``~/.cache/insconv/furniture``).
        shape: "rect", "L" or None (drawn); size: (width, depth) in m or None (drawn).
        ceiling: include ceiling faces (semantic -100, instance 0).
        max_objects: cap on the number of placed objects (doors / windows included).
        use_catalog: False builds only procedural content (shell, doors, windows, curtains,
            pictures); no catalog is loaded.
    """
    return generate_room_with_layout(
        seed, room_type, catalog, shape=shape, size=size, ceiling=ceiling, max_objects=max_objects,
        use_catalog=use_catalog,
    )[0]
