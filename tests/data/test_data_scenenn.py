"""SceneNN reader on a fixture written in the public SceneNN layout."""

from __future__ import annotations

import numpy as np
import pytest
from data.roomkit import CABINET, CHAIR, FLOOR, TABLE, WALL, tiny_room, tiny_sequence
from PIL import Image

from insconv.data.cache import CacheParams, SceneCache
from insconv.data.datasets.ply import vertex_normals, write_ply
from insconv.data.datasets.scannet import read_scannet_mesh
from insconv.data.datasets.scannet_write import write_scannet_mesh
from insconv.data.datasets.scenenn import (
    SceneNNFrames,
    nyu40_id,
    preprocess_scenenn,
    read_scenenn_mesh,
    read_scenenn_xml,
    read_trajectory_log,
    scenenn_names,
)

# annotation ids as SceneNN uses them (arbitrary integers), in XML order
XML_LABELS = [  # (id, nyu_class, text, ScanNet-20 class it denotes, source instance)
    (2001, "wall", "wall", WALL, None),
    (2002, "floor", "floor", FLOOR, None),
    (1500, "table", "table", TABLE, 1),
    (77, "chair", "chair", CHAIR, 2),
    (9000, "cabinet", "cabinet", CABINET, 3),
    (31, "fridge", "fridge", None, None),  # present in the XML, used by no vertex
]


def write_scenenn_fixture(root, sid: str = "011", n: int = 8):
    """Write a TinyRoom as SceneNN `<id>/<id>.ply`, `<id>.xml`, trajectory.log, depth/, image/."""
    room = tiny_room(2)
    tmp = root / "_mesh" / "scene0000_00"
    m = read_scannet_mesh(write_scannet_mesh(tmp, room))  # per-vertex labels
    label = np.zeros(len(m.vertices), np.uint16)
    for lid, _, _, cls, inst in XML_LABELS:
        if cls is None:
            continue
        sel = (m.semantic == cls) if inst is None else (m.instance == inst)
        label[sel] = lid
    d = root / sid
    n_ = vertex_normals(m.vertices, m.faces)
    write_ply(d / f"{sid}.ply", {"x": m.vertices[:, 0], "y": m.vertices[:, 1], "z": m.vertices[:, 2],
                                 "nx": n_[:, 0], "ny": n_[:, 1], "nz": n_[:, 2], "red": m.colors[:, 0],
                                 "green": m.colors[:, 1], "blue": m.colors[:, 2],
                                 "alpha": np.full(len(label), 255, np.uint8), "label": label}, m.faces)  # fmt: skip
    xml = ["<annotation>"] + [
        f'  <label id="{lid}" color="1 2 3" text="{t}" aabbox="0 0 0 1 1 1" nyu_class="{c}" />'
        for lid, c, t, _, _ in XML_LABELS
    ] + ["</annotation>"]
    (d / f"{sid}.xml").write_text("\n".join(xml))
    seq = tiny_sequence(room, n, 64, 48)
    (d / "depth").mkdir()
    (d / "image").mkdir()
    log = []
    for k in range(n):
        f = seq.frame(k)
        Image.fromarray(np.rint(f.depth * 1000).astype(np.uint16)).save(d / "depth" / f"depth{k + 1:05d}.png")
        Image.fromarray(f.color).save(d / "image" / f"image{k + 1:05d}.png")
        log.append(f"{k} {k} {k + 1}")
        log += [" ".join(f"{x:.9f}" for x in row) for row in seq.pose(k)]
    (d / "trajectory.log").write_text("\n".join(log) + "\n")
    return room, m, seq, d


def test_read_scenenn_mesh_and_labels(tmp_path):
    room, m, seq, d = write_scenenn_fixture(tmp_path)
    assert scenenn_names(tmp_path) == ["011"]
    ann = read_scenenn_xml(d / "011.xml")
    assert [a[0] for a in ann] == [x[0] for x in XML_LABELS] and ann[5][1] == 24  # fridge -> NYU40 24
    s = read_scenenn_mesh(d)
    np.testing.assert_array_equal(s.vertices, m.vertices)
    np.testing.assert_array_equal(s.faces, m.faces)
    np.testing.assert_array_equal(s.semantic, m.semantic)  # ceiling (label 0) stays ignore
    # instances: 1-based XML order for thing classes, 0 for stuff
    expect = np.zeros(len(m.instance), np.int64)
    for pos, (_, _, _, _, inst) in enumerate(XML_LABELS):
        if inst is not None:
            expect[m.instance == inst] = pos + 1
    np.testing.assert_array_equal(s.instance, expect)
    scene = s.to_scene()
    assert len(scene) == len(m.vertices) and scene.normals.shape == (len(scene), 3)


def test_frames_and_preprocess(tmp_path):
    room, m, seq, d = write_scenenn_fixture(tmp_path, n=8)
    fr = SceneNNFrames(d, intrinsic=seq.intrinsic)
    assert len(fr) == 8 and (fr.width, fr.height) == (64, 48)
    for i in range(8):
        np.testing.assert_allclose(fr.pose(i), seq.pose(i), atol=1e-8)
        a = fr.frame(i)
        np.testing.assert_array_equal(a.color, seq.frame(i).color)
        assert np.abs(a.depth - seq.frame(i).depth).max() <= 0.0005 + 1e-6
    assert np.allclose(read_trajectory_log(d / "trajectory.log")[3], seq.pose(3), atol=1e-8)
    params = CacheParams(voxel_size=0.05, levels=(0.5,))
    rep = preprocess_scenenn(tmp_path, tmp_path / "cache", params, workers=1, progress=False,
                             intrinsic=seq.intrinsic)  # fmt: skip
    assert rep.done == ["011"] and rep.ok
    c = SceneCache(tmp_path / "cache")
    full = c.complete("011")
    seen = set(np.unique(np.concatenate([seq.frame(i).semantic.ravel() for i in range(8)]))) - {-100}
    assert len(full) > 500 and seen <= set(np.unique(full.semantic)) and CABINET in seen
    assert c.levels("011") == [0.5, 1.0]


def test_bad_scenenn_input(tmp_path):
    room, m, seq, d = write_scenenn_fixture(tmp_path, n=2)
    xml = d / "011.xml"
    good = xml.read_text()
    xml.write_text(good.replace("</annotation>", ""))
    with pytest.raises(ValueError, match=r"011\.xml: invalid XML"):
        read_scenenn_mesh(d)
    xml.write_text(good.replace('id="77"', 'id="seventy"'))
    with pytest.raises(ValueError, match=r"011\.xml: <label> #3 field 'id' must be an integer"):
        read_scenenn_xml(xml)
    xml.write_text(good)
    log = d / "trajectory.log"
    log.write_text("\n".join(log.read_text().splitlines()[:-1]))
    with pytest.raises(ValueError, match=r"trajectory\.log: field 'trajectory' has 9 lines"):
        SceneNNFrames(d)
    (d / "011.ply").write_bytes((d / "011.ply").read_bytes().replace(b"property ushort label", b"property ushort lbl"))
    with pytest.raises(ValueError, match=r"011\.ply: element 'vertex' has no property 'label'"):
        read_scenenn_mesh(d)
    rep = preprocess_scenenn(tmp_path, tmp_path / "cache", CacheParams(reconstruct=False), progress=False)
    assert "011" in rep.failed and "011.ply" in rep.failed["011"]


def test_nyu40_names():
    assert nyu40_id("Chair") == 5 and nyu40_id("night_stand") == 32 and nyu40_id("prop") == 40
    assert nyu40_id("refridgerator") == 24 == nyu40_id("refrigerator")
    assert nyu40_id("spaceship") == 0
