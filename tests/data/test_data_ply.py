"""PLY I/O: binary and ASCII round trips, big endian, polygon triangulation."""

from __future__ import annotations

import numpy as np

from insconv.data.ply import ply_mesh, read_ply, write_ply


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
