"""Synthetic rooms: determinism, collision-free layouts, labels that match the geometry."""

from __future__ import annotations

import numpy as np
import pytest
from data.catalogkit import write_catalog

from insconv.data.labels import IGNORE_INDEX, SCANNET20_CLASSES, THING_CLASSES, class_index
from insconv.data.synth.catalog import default_catalog_paths
from insconv.data.synth.furniture import FurnitureCatalog
from insconv.data.synth.geometry import (
    OrientedBox,
    box_inside_polygon,
    boxes_overlap,
    points_in_polygon,
)
from insconv.data.synth.mesh import RoomMesh
from insconv.data.synth.room_specs import ROOM_TYPES
from insconv.data.synth.rooms import generate_room, generate_room_with_layout

WALL, FLOOR = class_index("wall"), class_index("floor")


def _box_obj(rgb) -> str:
    v = [(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)]
    faces = [(1, 3, 2), (2, 3, 4), (5, 6, 7), (6, 8, 7), (1, 2, 5), (2, 6, 5),
             (3, 7, 4), (4, 7, 8), (1, 5, 3), (3, 5, 7), (2, 4, 6), (4, 8, 6)]
    return ("mtllib model.mtl\nusemtl m\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in v)
            + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))


TINY_ITEMS = [  # (name, category, w, d, h cm, extra)
    ("Bed", "Bedroom", 140, 200, 50, {}),
    ("Bedside table", "Bedroom", 45, 40, 50, {}),
    ("Wardrobe", "Bedroom", 100, 60, 200, {}),
    ("Desk", "Office", 120, 60, 75, {}),
    ("Chair", "Living room", 45, 50, 90, {}),
    ("Armchair", "Living room", 80, 80, 85, {}),
    ("Sofa", "Living room", 200, 90, 85, {}),
    ("Coffee table", "Living room", 100, 60, 45, {}),
    ("Table", "Living room", 140, 90, 75, {}),
    ("Bookcase", "Living room", 90, 35, 180, {}),
    ("Door", "Doors and windows", 90, 10, 205, {"doorOrWindow": "true"}),
    ("Double window", "Doors and windows", 100, 20, 120, {"doorOrWindow": "true", "elevation": 90}),
    ("Toilets unit", "Bathroom", 40, 65, 75, {}),
    ("Washbasin", "Bathroom", 60, 45, 50, {"elevation": 40}),
    ("Bath", "Bathroom", 170, 70, 60, {}),
    ("Lower cabinet", "Kitchen", 60, 60, 88, {}),
    ("Sink cabinet", "Kitchen", 60, 60, 90, {}),
    ("Refrigerator", "Kitchen", 70, 70, 180, {}),
    ("Upper cabinet", "Kitchen", 60, 35, 70, {"elevation": 145}),
    ("Oven", "Kitchen", 60, 55, 85, {}),
    ("Radiator", "Miscellaneous", 80, 10, 60, {}),
]


@pytest.fixture(scope="module")
def tiny_catalog(tmp_path_factory) -> FurnitureCatalog:
    d = tmp_path_factory.mktemp("catalog")
    rng = np.random.default_rng(0)
    items = []
    for name, cat, w, dd, h, extra in TINY_ITEMS:
        rgb = rng.uniform(0.1, 0.9, 3).round(3)
        items.append({"name": name, "category": cat, "width": w, "depth": dd, "height": h,
                      "obj": _box_obj(rgb), "mtl": f"newmtl m\nKd {rgb[0]} {rgb[1]} {rgb[2]}\n", **extra})
    path = write_catalog(d / "tiny.sh3f", items)
    return FurnitureCatalog.load([path], cache_dir=d / "cache")


def check_room(room: RoomMesh, layout) -> None:
    """Invariants of every generated room."""
    f = len(room.faces)
    assert room.vertices.dtype == np.float32 and room.vertices.shape[1] == 3
    assert room.faces.dtype == np.int64 and room.faces.min() >= 0 and room.faces.max() < len(room.vertices)
    assert room.face_colors.shape == (f, 3) and room.face_colors.dtype == np.uint8
    assert room.face_semantic.shape == (f,) and room.face_semantic.dtype == np.int64
    assert room.face_instance.shape == (f,) and room.face_instance.dtype == np.int64
    assert np.isfinite(room.vertices).all()
    # every instance has a class, every class-labelled object face belongs to its instance
    ids = set(np.unique(room.face_instance[room.face_instance > 0]).tolist())
    assert ids == set(room.instances)
    assert ids == {o.instance_id for o in layout.objects}
    for iid, lab in room.instances.items():
        assert lab in THING_CLASSES
        assert (room.face_semantic[room.face_instance == iid] == lab).all()
    stuff = room.face_instance == 0
    assert set(np.unique(room.face_semantic[stuff]).tolist()) <= {WALL, FLOOR, IGNORE_INDEX}
    assert not np.isin(room.face_semantic[~stuff], [WALL, FLOOR, IGNORE_INDEX]).any()
    # ceiling (ignore) faces are exactly the horizontal faces at the room height
    tri = room.vertices[room.faces].astype(np.float64)
    ceil = room.face_semantic == IGNORE_INDEX
    assert ceil.any()
    np.testing.assert_allclose(tri[ceil][..., 2], layout.height, atol=1e-5)
    # floor faces tile the plan: total area equals the polygon area (door thresholds lie outside)
    fl = room.face_semantic == FLOOR
    np.testing.assert_allclose(tri[fl][..., 2], 0.0, atol=1e-6)
    fl &= points_in_polygon(tri[:, :, :2].mean(1), layout.polygon)
    area = 0.5 * np.linalg.norm(np.cross(tri[fl, 1] - tri[fl, 0], tri[fl, 2] - tri[fl, 0]), axis=1).sum()
    p = layout.polygon
    poly_area = 0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))
    assert area == pytest.approx(poly_area, rel=1e-5)
    # no two objects collide; room objects stand inside the plan; geometry lies in its box
    objs = layout.objects
    for i, a in enumerate(objs):
        for b in objs[i + 1 :]:
            assert not boxes_overlap(a.box, b.box), (a.role, b.role)
        if a.role not in ("door", "window"):
            assert box_inside_polygon(a.box, p), a.role
        v = room.vertices[np.unique(room.faces[room.face_instance == a.instance_id])].astype(np.float64)
        loc = a.box.to_local(v[:, :2])
        assert (np.abs(loc) <= a.box.half + 1e-4).all(), a.role
        assert v[:, 2].min() >= a.box.z0 - 1e-4 and v[:, 2].max() <= a.box.z1 + 1e-4, a.role


def test_generate_is_deterministic_by_seed(tiny_catalog):
    a = generate_room(3, "bedroom", tiny_catalog)
    b = generate_room(3, "bedroom", tiny_catalog)
    for f in ("vertices", "faces", "face_colors", "face_semantic", "face_instance"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.instances == b.instances and a.name == b.name == "bedroom_000003"
    c = generate_room(4, "bedroom", tiny_catalog)
    assert c.vertices.shape != a.vertices.shape or not np.array_equal(c.vertices, a.vertices)
    # the room type drawn from the seed is reproducible too
    assert generate_room(11, None, tiny_catalog).name == generate_room(11, None, tiny_catalog).name


@pytest.mark.parametrize("room_type", ROOM_TYPES)
def test_room_types_are_valid_and_furnished(tiny_catalog, room_type):
    classes: set[int] = set()
    for seed in range(3):
        room, layout = generate_room_with_layout(seed, room_type, tiny_catalog)
        check_room(room, layout)
        assert layout.room_type == room_type
        assert any(o.role == "door" for o in layout.objects)
        classes |= set(room.instances.values())
    expected = {
        "bedroom": {"bed", "door"},
        "living_room": {"sofa", "door"},
        "office": {"desk", "door"},
        "kitchen": {"cabinet", "counter", "door"},
        "bathroom": {"toilet", "sink", "door"},
        "classroom": {"desk", "chair", "door"},
    }[room_type]
    assert {class_index(c) for c in expected} <= classes, [SCANNET20_CLASSES[c] for c in classes]


def test_shapes_sizes_and_procedural_content(tiny_catalog):
    room, layout = generate_room_with_layout(5, "living_room", tiny_catalog, shape="L", size=(5.0, 4.0))
    check_room(room, layout)
    assert len(layout.polygon) == 6 and len(layout.rects) == 2
    assert np.ptp(layout.polygon, 0).tolist() in ([5.0, 4.0], [4.0, 5.0])
    room, layout = generate_room_with_layout(5, "office", tiny_catalog, shape="rect", ceiling=False)
    assert len(layout.polygon) == 4 and not (room.face_semantic == IGNORE_INDEX).any()
    # without a catalog: shell, doors, windows, curtains and pictures only
    room, layout = generate_room_with_layout(2, "classroom", use_catalog=False)
    check_room(room, layout)
    roles = {o.role for o in layout.objects}
    assert roles <= {"door", "window", "curtain", "picture"} and "door" in roles and "picture" in roles
    assert all(o.source.startswith("procedural:") for o in layout.objects)
    room, layout = generate_room_with_layout(1, "bedroom", tiny_catalog, max_objects=3)
    assert len(layout.objects) <= 3


def test_bad_arguments(tiny_catalog):
    with pytest.raises(ValueError, match="room_type"):
        generate_room(0, "garage", tiny_catalog)
    with pytest.raises(ValueError, match="seed"):
        generate_room(-1, "bedroom", tiny_catalog)
    with pytest.raises(ValueError, match="shape"):
        generate_room(0, "bedroom", tiny_catalog, shape="T")
    with pytest.raises(ValueError, match="size"):
        generate_room(0, "bedroom", tiny_catalog, size=(1.0, 3.0))


def test_boxes_overlap_matches_dense_sampling():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.linspace(-2, 2, 161), np.linspace(-2, 2, 161)), -1).reshape(-1, 2)

    def inside(b: OrientedBox, pts):
        loc = b.to_local(pts)
        return (np.abs(loc) < b.half).all(1)

    agree = 0
    for _ in range(200):
        a = OrientedBox(rng.uniform(-0.8, 0.8, 2), rng.uniform(0.1, 0.8, 2), rng.uniform(-np.pi, np.pi), 0.0, 1.0)
        b = OrientedBox(rng.uniform(-0.8, 0.8, 2), rng.uniform(0.1, 0.8, 2), rng.uniform(-np.pi, np.pi), 0.0, 1.0)
        truth = (inside(a, grid) & inside(b, grid)).sum()
        got = boxes_overlap(a, b)
        if truth >= 3:  # clearly overlapping on the sampling grid
            assert got
        if got and truth == 0:  # allowed only for slivers thinner than the grid step
            ca, cb = a.corners(), b.corners()
            assert min(np.linalg.norm(ca[:, None] - cb[None], axis=-1).min(), 0.05) <= 0.05
        agree += got == (truth > 0)
    assert agree >= 190
    # vertical separation: same footprint, disjoint heights
    a = OrientedBox(np.zeros(2), np.array([0.5, 0.5]), 0.3, 0.0, 1.0)
    b = OrientedBox(np.zeros(2), np.array([0.5, 0.5]), 0.3, 1.0, 2.0)
    assert not boxes_overlap(a, b)
    assert boxes_overlap(a, OrientedBox(np.zeros(2), np.array([0.5, 0.5]), 0.3, 0.9, 2.0))


def test_polygon_containment_l_shape():
    l_poly = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]], dtype=np.float64)
    assert points_in_polygon(np.array([[1, 1], [3, 3], [1, 3], [3, 1]]), l_poly).tolist() == [True, False, True, True]
    inside = OrientedBox(np.array([1.0, 1.0]), np.array([0.5, 0.5]), 0.2, 0, 1)
    # a thin diagonal box: all corners inside, its middle crosses the notch at the reflex corner
    straddle = OrientedBox(np.array([2.05, 2.05]), np.array([1.2, 0.02]), -np.pi / 4, 0, 1)
    assert box_inside_polygon(inside, l_poly)
    assert points_in_polygon(straddle.corners(), l_poly).all()
    assert not box_inside_polygon(straddle, l_poly)
    # a box around the reflex corner has the polygon vertex inside it
    poke = OrientedBox(np.array([1.8, 1.8]), np.array([0.3, 0.3]), 0.0, 0, 1)
    assert not box_inside_polygon(poke, l_poly)
    assert not box_inside_polygon(OrientedBox(np.array([3.8, 1.0]), np.array([0.5, 0.5]), 0.0, 0, 1), l_poly)


@pytest.mark.skipif(not default_catalog_paths(), reason="sweethome3d-furniture not installed")
def test_real_catalog_rooms(tmp_path):
    cat = FurnitureCatalog.load(cache_dir=tmp_path / "cache")
    for seed, rt in ((0, "bathroom"), (1, "kitchen")):
        room, layout = generate_room_with_layout(seed, rt, cat)
        check_room(room, layout)
        assert len(room.instances) >= 4
        sources = {o.source for o in layout.objects}
        assert any(not s.startswith("procedural:") for s in sources)
    again = generate_room(1, "kitchen", FurnitureCatalog.load(cache_dir=tmp_path / "cache"))
    np.testing.assert_array_equal(again.vertices, room.vertices)  # from the npz cache: identical
