"""Scene / Frame validation: every bad field is named with what was expected."""

import numpy as np
import pytest

from insconv.data.scene import Frame, Scene, check_frame, check_intrinsic, check_pose


def _scene(**changes):
    n = 4
    fields = {"coords": np.zeros((n, 3), np.float32), "colors": np.zeros((n, 3), np.uint8),
              "semantic": np.zeros(n, np.int64), "instance": np.zeros(n, np.int64), "name": "s"}  # fmt: skip
    fields.update(changes)
    return Scene(**fields)


def test_valid_scene_and_copy():
    s = _scene(grid=np.zeros((4, 3), np.int32), voxel_size=0.05, tsdf=np.zeros(4, np.float32))
    assert len(s) == 4 and set(s.arrays()) == {"coords", "colors", "semantic", "instance", "grid", "tsdf"}
    with pytest.raises(ValueError, match="Scene 's': field 'semantic' has id 25"):
        s.with_(semantic=np.full(4, 25, np.int64))


@pytest.mark.parametrize("changes, message", [
    ({"coords": [[0, 0, 0]]}, "field 'coords' must be a numpy array, got list"),
    ({"coords": np.zeros((4, 3))}, "field 'coords' must have dtype float32, got float64"),
    ({"colors": np.zeros((3, 3), np.uint8)}, r"field 'colors' must have shape \[4,3\], got \[3, 3\]"),
    ({"normals": np.zeros((4, 2), np.float32)}, r"field 'normals' must have shape \[4,3\]"),
    ({"weight": np.zeros(4, np.float64)}, "field 'weight' must have dtype float32"),
    ({"grid": np.zeros((4, 3), np.int32)}, "field 'voxel_size' must be > 0 when 'grid' is given"),
    ({"coords": np.full((4, 3), np.nan, np.float32)}, "field 'coords' contains non-finite values"),
    ({"semantic": np.array([0, -1, 0, 0])}, "field 'semantic' has id -1 outside 0..19 / -100"),
    ({"instance": np.array([0, -2, 0, 0])}, "field 'instance' has negative id -2"),
])  # fmt: skip
def test_bad_scene_fields(changes, message):
    with pytest.raises(ValueError, match="Scene 's': " + message):
        _scene(**changes)


def test_check_frame_sizes_and_types():
    good = Frame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32))
    assert check_frame(good, 8, 6, "f0") is good
    cases = [
        (Frame(good.color, np.zeros(48, np.float32)), r"f0: field 'depth' must be a \[H,W\] array"),
        (Frame(good.color, np.zeros((6, 9), np.float32)), "f0: field 'depth' size mismatch: got 9x6, expected 8x6"),
        (Frame(good.color.astype(np.float32), good.depth), r"f0: field 'color' must be uint8 \[6,8,3\]"),
        (Frame(good.color, good.depth, semantic=np.zeros((6, 7), np.int64)), "f0: field 'semantic' size mismatch"),
    ]
    for frame, message in cases:
        with pytest.raises(ValueError, match=message):
            check_frame(frame, 8, 6, "f0")


@pytest.mark.parametrize("pose, message", [
    (np.eye(3), r"field 'pose' must be 4x4, got shape \[3, 3\]"),
    (np.full((4, 4), np.inf), "field 'pose' contains non-finite values"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "field 'pose' is not a rigid transform"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "field 'pose' is not a rigid transform"),  # a reflection
])  # fmt: skip
def test_check_pose(pose, message):
    assert check_pose(np.eye(4), "p").shape == (4, 4)
    with pytest.raises(ValueError, match="p: " + message):
        check_pose(pose, "p")


def test_check_intrinsic():
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    k4 = np.eye(4)
    k4[:3, :3] = k
    np.testing.assert_array_equal(check_intrinsic(k4, "k"), k)
    with pytest.raises(ValueError, match=r"k: field 'intrinsic' must be 3x3 or 4x4, got \[2, 2\]"):
        check_intrinsic(np.eye(2), "k")
    with pytest.raises(ValueError, match="k: field 'intrinsic' must be finite with fx, fy > 0"):
        check_intrinsic(np.diag([0.0, 500.0, 1.0]), "k")
