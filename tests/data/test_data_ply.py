"""PLY I/O: binary and ASCII round trips, big endian, polygon triangulation, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from insconv.data.datasets.ply import PlyData, ply_mesh, read_ply, write_ply


def test_ply_binary_roundtrip_all_types(tmp_path):
    rng = np.random.default_rng(0)
    props = {
        "x": rng.normal(size=50).astype(np.float32),
        "d": rng.normal(size=50).astype(np.float64),
        "r": rng.integers(0, 255, 50).astype(np.uint8),
        "s": rng.integers(-100, 100, 50).astype(np.int16),
        "u": rng.integers(0, 60000, 50).astype(np.uint16),
        "i": rng.integers(-(2**30), 2**30, 50).astype(np.int32),
    }
    faces = rng.integers(0, 50, (20, 3))
    write_ply(tmp_path / "a.ply", props, faces)
    ply = read_ply(tmp_path / "a.ply")
    assert ply.format == "binary_little_endian"
    for k, v in props.items():
        assert ply.elements["vertex"][k].dtype == v.dtype
        np.testing.assert_array_equal(ply.elements["vertex"][k], v)
    np.testing.assert_array_equal(ply.elements["face"]["vertex_indices"], faces)


def test_ply_ascii_and_big_endian_and_polygons(tmp_path):
    # ascii with a quad and a triangle: quads are fan-triangulated
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1 0 0 0 255 0\n1 1 0 0 0 255\n0 1 0 9 9 9\n2 2 2 1 2 3\n4 0 1 2 3\n3 1 2 4\n"
    )
    xyz, faces, col = ply_mesh(tmp_path / "q.ply", read_ply(tmp_path / "q.ply"))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [1, 2, 4]])
    np.testing.assert_array_equal(col[3], [9, 9, 9])
    # big endian binary, written by hand
    v = np.array([(1.5, -2.0, 3.25)], dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    f = np.array([(3, (0, 0, 0))], dtype=[("n", "u1"), ("i", ">i4", (3,))])
    hdr = (b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
           b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")  # fmt: skip
    (tmp_path / "be.ply").write_bytes(hdr + v.tobytes() + f.tobytes())
    ply = read_ply(tmp_path / "be.ply")
    assert ply.elements["vertex"]["z"][0] == 3.25
    np.testing.assert_array_equal(ply.elements["face"]["vertex_indices"], [[0, 0, 0]])


def test_ply_ascii_write_roundtrip(tmp_path):
    props = {"x": np.array([0.5, -1.25], np.float32), "red": np.array([3, 250], np.uint8),
             "label": np.array([-7, 40], np.int32)}  # fmt: skip
    faces = np.array([[0, 1, 1]])
    write_ply(tmp_path / "a.ply", props, faces, binary=False, comments=["made by a test"])
    ply = read_ply(tmp_path / "a.ply")
    assert ply.format == "ascii" and ply.comments == ["made by a test"]
    for k, v in props.items():
        assert ply.elements["vertex"][k].dtype == v.dtype
        np.testing.assert_array_equal(ply.elements["vertex"][k], v)
    np.testing.assert_array_equal(ply.elements["face"]["vertex_indices"], faces)


def test_ply_binary_mixed_polygon_sizes(tmp_path):
    """Faces of different sizes take the row-by-row path; ply_mesh fan-triangulates them."""
    v = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    body = (v.tobytes() + bytes([4]) + np.array([0, 1, 2, 3], "<i4").tobytes() + bytes([3]) +
            np.array([1, 2, 4], "<i4").tobytes())
    hdr = (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
           b"property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n")  # fmt: skip
    (tmp_path / "m.ply").write_bytes(hdr + body)
    ply = read_ply(tmp_path / "m.ply")
    assert ply.elements["face"]["vertex_indices"].dtype == object
    _, faces, colors = ply_mesh(tmp_path / "m.ply", ply)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [1, 2, 4]])
    assert colors is None
    (tmp_path / "t.ply").write_bytes(hdr + body[:-6])
    with pytest.raises(ValueError, match=r"t\.ply: element 'face' truncated at property 'vertex_indices'"):
        read_ply(tmp_path / "t.ply")


def test_ply_mesh_quads_and_float_colours(tmp_path):
    vertex = {"x": np.arange(4, dtype=np.float32), "y": np.zeros(4, np.float32), "z": np.zeros(4, np.float32),
              "red": np.array([-5.0, 0.0, 128.4, 300.0]), "green": np.zeros(4), "blue": np.zeros(4)}  # fmt: skip
    write_ply(tmp_path / "q.ply", vertex)
    ply = read_ply(tmp_path / "q.ply")
    ply.elements["face"] = {"vertex_indices": np.array([[0, 1, 2, 3]])}
    _, faces, colors = ply_mesh(tmp_path / "q.ply", ply)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])
    assert colors.dtype == np.uint8 and colors[:, 0].tolist() == [0, 0, 128, 255]


HEADER = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n"


@pytest.mark.parametrize("text, message", [
    ("PLY?" + HEADER[3:], "not a PLY file"),
    (HEADER.replace("end_header", "end"), "no 'end_header'"),
    (HEADER.replace("ascii", "utf8"), "field 'format' invalid"),
    (HEADER.replace("vertex 1", "vertex one"), "field 'element' invalid"),
    ("ply\nformat ascii 1.0\nproperty float x\nelement vertex 1\nend_header\n0\n", "'property' before any 'element'"),
    (HEADER.replace("property float x", "property list uchar quad x"), "unknown list type for property 'x'"),
    (HEADER.replace("property float x", "property real x"), "unknown type 'real' for property 'x'"),
    (HEADER.replace("property float x", "property float x y"), "field 'property' invalid"),
    (HEADER.replace("property float x", "property float x\nvertices 3"), "unknown keyword 'vertices'"),
    (HEADER.replace("format ascii 1.0\n", ""), "no 'format' line"),
    (HEADER.replace("vertex 1", "vertex 2"), "element 'vertex' truncated"),
    (HEADER[:-2] + "zero\n", "element 'vertex' property 'x' is not numeric"),
    (HEADER.replace("property float x", "property list uchar int x")[:-2] + "3 1\n",
     "element 'vertex' has a malformed row"),
])  # fmt: skip
def test_ply_bad_input_names_file_and_field(tmp_path, text, message):
    (tmp_path / "bad.ply").write_text(text)
    with pytest.raises(ValueError, match="bad.ply: .*" + message.replace("(", r"\(").replace(")", r"\)")):
        read_ply(tmp_path / "bad.ply")


def test_ply_missing_and_truncated_binary(tmp_path):
    with pytest.raises(ValueError, match="nothing.ply: missing file"):
        read_ply(tmp_path / "nothing.ply")
    write_ply(tmp_path / "b.ply", {"x": np.zeros(10, np.float32)})
    (tmp_path / "b.ply").write_bytes((tmp_path / "b.ply").read_bytes()[:-8])
    with pytest.raises(ValueError, match=r"b\.ply: element 'vertex' truncated \(need 40 bytes, 32 left\)"):
        read_ply(tmp_path / "b.ply")


def test_write_ply_rejects_bad_columns(tmp_path):
    with pytest.raises(ValueError, match="vertex property 'y' must be \\[V\\] like the others"):
        write_ply(tmp_path / "a.ply", {"x": np.zeros(3, np.float32), "y": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="vertex property 'ok' has unsupported dtype bool"):
        write_ply(tmp_path / "a.ply", {"ok": np.zeros(3, bool)})


@pytest.mark.parametrize("vertex, faces, message", [
    (None, None, "PLY has no element 'vertex'"),
    ({"x": [0.0], "y": [0.0]}, None, "element 'vertex' has no property 'z'"),
    ({"x": [np.nan], "y": [0.0], "z": [0.0]}, None, "contain non-finite values"),
    ({"x": [0.0], "y": [0.0], "z": [0.0]}, [[0, 0, 1]], "property 'vertex_indices' indexes outside 0..0"),
])  # fmt: skip
def test_ply_mesh_bad_input(tmp_path, vertex, faces, message):
    elements = {} if vertex is None else {"vertex": {k: np.asarray(v, np.float32) for k, v in vertex.items()}}
    if faces is not None:
        elements["face"] = {"vertex_indices": np.asarray(faces)}
    with pytest.raises(ValueError, match="m.ply: .*" + message):
        ply_mesh(tmp_path / "m.ply", PlyData(elements, "ascii", []))
