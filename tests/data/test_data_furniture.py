"""Sweet Home 3D catalogs: properties parsing, item validation, model normalisation, cache, mapping."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from data.catalogkit import write_catalog

from insconv.data.labels import (
    IGNORE_INDEX,
    NUM_CLASSES,
    SCANNET20_CLASSES,
    SCANNET20_COLORS,
    SCANNET20_NYU40_IDS,
    STUFF_CLASSES,
    THING_CLASSES,
    class_index,
    colorize,
    instance_colors,
    nyu40_to_scannet20,
    scannet20_to_nyu40,
)
from insconv.data.synth import furniture as fu
from insconv.data.synth.catalog import default_catalog_paths, load_mapping, map_item, parse_properties, read_catalog
from insconv.data.synth.furniture import FurnitureCatalog


def box_obj(lo, hi, material: str | None = None, bump: str | None = None) -> str:
    """OBJ text of an axis-aligned box (Y-up model frame), optionally with a small bump box
    on the +z (front) side ("front") so the orientation can be checked."""
    boxes = [(lo, hi)]
    if bump == "front":
        cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
        boxes.append(((cx - 0.1, cy - 0.1, hi[2]), (cx + 0.1, cy + 0.1, hi[2] + 0.3)))
    out = []
    if material:
        out.append(f"usemtl {material}")
    base = 1
    for (x0, y0, z0), (x1, y1, z1) in boxes:
        for x, y, z in [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
                        (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]:
            out.append(f"v {x} {y} {z}")
        for f in [(1, 3, 2), (1, 4, 3), (5, 6, 7), (5, 7, 8), (1, 2, 6), (1, 6, 5),
                  (2, 3, 7), (2, 7, 6), (3, 4, 8), (3, 8, 7), (4, 1, 5), (4, 5, 8)]:
            out.append("f " + " ".join(str(base + i - 1) for i in f))
        base += 8
    return "\n".join(out) + "\n"


def kd_mtl(name: str, rgb) -> str:
    return f"newmtl {name}\nKd {rgb[0]} {rgb[1]} {rgb[2]}\n"


def item(name="Chair", category="Living room", w=50, d=60, h=90, **kw):
    it = {"name": name, "category": category, "width": w, "depth": d, "height": h, "doorOrWindow": "false"}
    it.setdefault("obj", box_obj((0, 0, 0), (1, 2, 3)))
    it.update(kw)
    return it


# ----------------------------------------------------------------------------- labels


def test_labels_constants():
    assert len(SCANNET20_CLASSES) == NUM_CLASSES == 20
    assert SCANNET20_CLASSES[0] == "wall" and SCANNET20_CLASSES[1] == "floor"
    assert SCANNET20_CLASSES[19] == "otherfurniture"
    assert SCANNET20_NYU40_IDS == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
    assert SCANNET20_COLORS.shape == (20, 3) and SCANNET20_COLORS.dtype == np.uint8
    assert len({tuple(c) for c in SCANNET20_COLORS}) == 20
    assert tuple(SCANNET20_COLORS[0]) == (174, 199, 232)
    assert STUFF_CLASSES == (0, 1)
    assert len(THING_CLASSES) == 18 and 0 not in THING_CLASSES and 1 not in THING_CLASSES
    assert IGNORE_INDEX == -100
    assert class_index("Shower_Curtain") == 15
    with pytest.raises(ValueError, match="unknown ScanNet-20 class"):
        class_index("lamp")


def test_labels_nyu40_round_trip_and_colorize():
    nyu = np.arange(0, 45)
    s20 = nyu40_to_scannet20(nyu)
    for i, n in enumerate(SCANNET20_NYU40_IDS):
        assert s20[n] == i
    others = [n for n in range(45) if n not in SCANNET20_NYU40_IDS]
    assert (s20[others] == IGNORE_INDEX).all()
    assert (scannet20_to_nyu40(np.arange(20)) == np.array(SCANNET20_NYU40_IDS)).all()
    assert scannet20_to_nyu40(np.array([IGNORE_INDEX]))[0] == 0
    c = colorize(np.array([[3, IGNORE_INDEX]]))
    assert c.shape == (1, 2, 3) and tuple(c[0, 0]) == tuple(SCANNET20_COLORS[3]) and tuple(c[0, 1]) == (0, 0, 0)


def test_instance_colors_stable_per_id():
    a = instance_colors(np.array([0, 5, 7, 5, -1]))
    assert a.shape == (5, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a[1], a[3])  # same id, same colour
    assert tuple(a[0]) == tuple(a[4]) == (160, 160, 160)  # no instance: grey
    assert tuple(a[1]) != tuple(a[2])
    assert (a[1:4] >= 64).all()
    b = instance_colors(np.array([[7, 9]]))  # independent of the other ids present, any shape
    np.testing.assert_array_equal(b[0, 0], a[2])


# ----------------------------------------------------------------------------- properties


def test_parse_properties_escapes_continuations_and_separators():
    text = (
        "# comment\n! other comment\n"
        "a=1\n"
        "b : two\n"
        "c three\n"
        "name\\#1=x\n"
        "u=Bill 10\\u20ac \\t tab\n"
        "long=first \\\n    second\n"
        "trail=back\\\\\n"
        "empty=\n"
    )
    p = parse_properties(text)
    assert p["a"] == "1" and p["b"] == "two" and p["c"] == "three"
    assert p["name#1"] == "x"
    assert p["u"] == "Bill 10\u20ac \t tab"
    assert p["long"] == "first second"
    assert p["trail"] == "back\\"
    assert p["empty"] == ""
    # bytes are ISO-8859-1
    assert parse_properties("n=Parking 45\xb0".encode("latin-1"))["n"] == "Parking 45\u00b0"
    with pytest.raises(ValueError, match=r"props.txt: line 2: malformed \\u escape"):
        parse_properties("ok=1\nbad=\\u12G4\n", source="props.txt")


def test_read_catalog_fields(tmp_path):
    path = write_catalog(tmp_path / "c.sh3f", [
        item("Bed", "Bedroom", 140, 200, 50, elevation=10, tags="Bed, Sleep"),
        item("Rotated", "Office", 30, 40, 50, modelRotation="1 0 0 0 0 1 0 -1 0"),
        item("Window", "Doors and windows", 100, 20, 120, doorOrWindow="true"),
    ])
    items = read_catalog(path)
    assert [i.name for i in items] == ["Bed", "Rotated", "Window"]
    bed = items[0]
    assert bed.index == 1 and bed.category == "Bedroom"
    assert (bed.width, bed.depth, bed.height, bed.elevation) == pytest.approx((1.4, 2.0, 0.5, 0.1))
    assert bed.tags == ("Bed", "Sleep") and bed.model == "models/1/model.obj"
    assert items[1].model_rotation == (1, 0, 0, 0, 0, 1, 0, -1, 0)
    assert items[2].door_or_window and not bed.door_or_window
    assert bed.key == "c#1"


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"width": "abc"}, r"item #2: field 'width#2' = 'abc' is not a number"),
        ({"height": "-5"}, r"item #2: field 'height#2' = '-5' must be a positive size"),
        ({"depth": "nan"}, r"item #2: field 'depth#2' = 'nan' must be a positive size"),
        ({"modelRotation": "1 0 0"}, r"item #2: field 'modelRotation#2' = '1 0 0' must be 9 numbers"),
        ({"modelRotation": "2 0 0 0 2 0 0 0 2"}, r"item #2: field 'modelRotation#2' .* is not a rotation"),
        ({"elevation": "high"}, r"item #2: field 'elevation#2' = 'high' is not a number"),
        ({"doorOrWindow": "maybe"}, r"item #2: field 'doorOrWindow#2'"),
        ({"model": "/models/missing.obj", "obj": None},
         r"item #2: field 'model#2' = 'models/missing.obj' is not in the archive"),
    ],
)
def test_read_catalog_corrupt_entry(tmp_path, bad, message):
    path = write_catalog(tmp_path / "bad.sh3f", [item("Good"), item("Bad", **bad)])
    with pytest.raises(ValueError, match=message) as e:
        read_catalog(path)
    assert "bad.sh3f" in str(e.value)


def test_read_catalog_missing_field_and_empty(tmp_path):
    it = item("NoWidth")
    del it["width"]
    path = write_catalog(tmp_path / "nw.sh3f", [it])
    with pytest.raises(ValueError, match=r"nw.sh3f.*item #1: missing field 'width#1'"):
        read_catalog(path)
    empty = write_catalog(tmp_path / "empty.sh3f", [])
    with pytest.raises(ValueError, match=r"empty.sh3f.*empty furniture catalog"):
        read_catalog(empty)
    with pytest.raises(ValueError, match="no furniture catalogs"):
        FurnitureCatalog.load(paths=[], cache_dir=None)
    junk = tmp_path / "junk.sh3f"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"junk.sh3f: cannot read furniture catalog"):
        read_catalog(junk)
    noprops = tmp_path / "noprops.sh3f"
    with zipfile.ZipFile(noprops, "w") as zf:
        zf.writestr("x.obj", "v 0 0 0\n")
    with pytest.raises(ValueError, match=r"noprops.sh3f: not a furniture catalog"):
        read_catalog(noprops)


def test_unparsable_model_names_catalog_and_item(tmp_path):
    path = write_catalog(tmp_path / "m.sh3f", [item("Empty", obj="# nothing here\n")])
    cat = FurnitureCatalog.load([path], cache_dir=None)
    with pytest.raises(ValueError, match=r"m.sh3f: item #1 \('Empty'\).*model 'models/1/model.obj'"):
        cat.mesh(cat.items[0])


# ----------------------------------------------------------------------------- meshes


def test_model_is_scaled_to_catalog_size_z_up_front_minus_y(tmp_path):
    # model: Y-up, 1 x 2 x 3 (x, y = up, z = depth) units, bump on the front (+z) side
    obj = box_obj((-5, 1, 2), (-4, 3, 5), bump="front")
    path = write_catalog(tmp_path / "c.sh3f", [item("Chair", w=50, d=60, h=90, obj=obj)])
    cat = FurnitureCatalog.load([path], cache_dir=None)
    m = cat.mesh(cat.items[0])
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int64 and m.face_colors.dtype == np.uint8
    assert m.faces.shape == (24, 3) and m.face_colors.shape == (24, 3)
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose(hi - lo, [0.5, 0.6, 0.9], atol=1e-6)  # width x depth x height
    np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-6)  # centred in x, y
    assert lo[2] == pytest.approx(0.0, abs=1e-7)  # standing on the floor
    # the bump (front, +z in the model; the only vertices near x = 0) ends up at -y, mid height
    bump = m.vertices[np.abs(m.vertices[:, 0]) < 0.1]
    assert len(bump) == 8
    assert bump[:, 1].min() == pytest.approx(lo[1], abs=1e-6)
    assert bump[:, 1].max() < lo[1] + 0.1
    assert 0.35 < bump[:, 2].mean() < 0.55


def test_model_rotation_is_applied_before_scaling(tmp_path):
    # authored Z-up (x 1, y 2, z 3 units) with a bump on top (+z); the catalog rotation
    # (row-major, as in the SH3D files) turns z into the model's up axis y
    obj = box_obj((0, 0, 0), (1, 2, 3))
    obj += "v 0.4 0.9 3\nv 0.6 0.9 3\nv 0.5 1.1 3.4\nf 9 10 11\n"
    rot = "1 0 0 0 0 1 0 -1 0"
    items = [item("Up", w=10, d=20, h=30, obj=obj, modelRotation=rot), item("Raw", w=10, d=20, h=30, obj=obj)]
    path = write_catalog(tmp_path / "r.sh3f", items)
    cat = FurnitureCatalog.load([path], cache_dir=None)
    up, raw = cat.mesh(cat.items[0]), cat.mesh(cat.items[1])
    for m in (up, raw):
        np.testing.assert_allclose(m.extent, [0.1, 0.2, 0.3], atol=1e-6)
    # with the rotation, the tip is the highest point; without it, it is the frontmost (-y)
    assert up.vertices[:, 2].argmax() == 10 and up.vertices[10, 2] == pytest.approx(0.3, abs=1e-6)
    assert raw.vertices[:, 1].argmin() == 10 and raw.vertices[10, 2] < 0.25


def test_colors_from_kd_texture_and_palette(tmp_path):
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 4), (200, 10, 20)).save(buf, format="PNG")
    tex_obj = (
        "mtllib model.mtl\nusemtl tex\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
    )
    items = [
        item("Red", obj=box_obj((0, 0, 0), (1, 1, 1), material="red"), mtl=kd_mtl("red", (1.0, 0.0, 0.0))),
        item("Plain", category="Bathroom", obj=box_obj((0, 0, 0), (1, 1, 1))),
        item("Tex", obj=tex_obj, mtl="newmtl tex\nKd 1 1 1\nmap_Kd tex.png\n", w=10, d=1, h=10),
    ]
    path = write_catalog(tmp_path / "c.sh3f", items, extra_files={"models/3/tex.png": buf.getvalue()})
    cat = FurnitureCatalog.load([path], cache_dir=None)
    red, plain, tex = (cat.mesh(i) for i in cat.items)
    assert (red.face_colors == [255, 0, 0]).all()
    assert (plain.face_colors == fu.CATEGORY_PALETTE["bathroom"]).all()
    assert (tex.face_colors == [200, 10, 20]).all()


def test_mesh_cache_round_trip_and_corrupt_cache(tmp_path, monkeypatch):
    path = write_catalog(tmp_path / "c.sh3f", [item("A"), item("B", w=10, d=10, h=10)])
    cache = tmp_path / "cache"
    cat = FurnitureCatalog.load([path], cache_dir=cache)
    m = cat.mesh(cat.items[0])
    files = sorted(cache.glob("*.npz"))
    assert len(files) == 1
    # a fresh catalog reads the npz without touching the OBJ
    monkeypatch.setattr(fu, "process_model", lambda *a, **k: (_ for _ in ()).throw(AssertionError("reprocessed")))
    cat2 = FurnitureCatalog.load([path], cache_dir=cache)
    m2 = cat2.mesh(cat2.items[0])
    np.testing.assert_array_equal(m.vertices, m2.vertices)
    np.testing.assert_array_equal(m.faces, m2.faces)
    np.testing.assert_array_equal(m.face_colors, m2.face_colors)
    monkeypatch.undo()
    # a truncated cache file is rebuilt, not fatal
    files[0].write_bytes(b"garbage")
    cat3 = FurnitureCatalog.load([path], cache_dir=cache)
    np.testing.assert_array_equal(cat3.mesh(cat3.items[0]).vertices, m.vertices)
    # a different size is a different cache entry
    cat3.mesh(cat3.items[1])
    assert len(list(cache.glob("*.npz"))) == 2


def test_catalog_pickles_without_open_zips(tmp_path):
    import pickle

    path = write_catalog(tmp_path / "c.sh3f", [item("Chair")])
    cat = FurnitureCatalog.load([path], cache_dir=None)
    cat.mesh(cat.items[0])
    cat2 = pickle.loads(pickle.dumps(cat))
    assert cat2._zips == {} and cat2._memory == {}
    np.testing.assert_array_equal(cat2.mesh(cat2.items[0]).vertices, cat.mesh(cat.items[0]).vertices)


# ----------------------------------------------------------------------------- mapping


def test_mapping_rules_first_match_and_select(tmp_path):
    path = write_catalog(tmp_path / "c.sh3f", [
        item("Bedside table", "Bedroom"),
        item("Glass door cabinet", "Kitchen"),
        item("Doormat", "Miscellaneous"),
        item("Door", "Doors and windows", doorOrWindow="true"),
        item("Armchair", "Living room"),
        item("Tablet", "Miscellaneous"),
        item("Something odd", "Characters"),
    ])
    cat = FurnitureCatalog.load([path], cache_dir=None)
    labels = dict(zip([i.name for i in cat.items], cat.labels))
    assert labels["Bedside table"] == class_index("cabinet")
    assert labels["Glass door cabinet"] == class_index("cabinet")
    assert labels["Doormat"] is None
    assert labels["Door"] == class_index("door")
    assert labels["Armchair"] == class_index("chair")
    assert labels["Tablet"] is None
    assert labels["Something odd"] is None
    assert all(r is not None and r.rule for r in cat.rules)  # the catch-all row matches everything
    assert [i.name for i in cat.select("chair")] == ["Armchair"]
    assert [i.name for i in cat.select("door", category="doors and windows", door_or_window=True)] == ["Door"]
    assert cat.select("cabinet", names="glass*") == [cat.items[1]]
    assert cat.class_histogram()["exclude"] == 3


def test_mapping_table_is_valid_and_bad_tables_fail(tmp_path):
    rules = load_mapping()
    assert rules[-1].category == "*" and rules[-1].patterns == ("*",) and rules[-1].label is None
    labels = {r.label for r in rules if r.label is not None}
    assert labels <= set(range(2, 20))  # furniture never maps to wall / floor
    bad = tmp_path / "bad.tsv"
    bad.write_text("category\tname_pattern\tscannet20\trule\nBedroom\tBed\tlamp\tR1\n")
    with pytest.raises(ValueError, match=r"bad.tsv: line 2: column 'scannet20'"):
        load_mapping(bad)
    bad.write_text("category\tname_pattern\tscannet20\trule\nBedroom\tBed\tbed\n")
    with pytest.raises(ValueError, match=r"bad.tsv: line 2: expected 4 non-empty"):
        load_mapping(bad)
    bad.write_text("cat\tpat\n")
    with pytest.raises(ValueError, match=r"bad.tsv: line 1: expected header"):
        load_mapping(bad)


@pytest.mark.skipif(not default_catalog_paths(), reason="sweethome3d-furniture not installed")
def test_system_catalogs_map_every_item_and_cover_the_classes():
    cat = FurnitureCatalog.load(cache_dir=None)
    assert len(cat) > 700
    rules = load_mapping()
    assert all(map_item(it, rules) is not None for it in cat.items)
    used = {lb for lb in cat.labels if lb is not None}
    # every thing class except the procedural-only ones has catalog models
    assert used >= set(THING_CLASSES)
    named = {(it.category, it.name): lb for it, lb in zip(cat.items, cat.labels)}
    assert named[("Bathroom", "Toilets unit")] == class_index("toilet")
    assert named[("Kitchen", "Refrigerator")] == class_index("refrigerator")
    assert named[("Living room", "Bookcase")] == class_index("bookshelf")
    assert named[("Lights", "Lamp")] is None
