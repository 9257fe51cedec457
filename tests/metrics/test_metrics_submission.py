"""ScanNet benchmark submission export: exact file format, read back, bad input."""

import numpy as np
import pytest
import torch

from insconv.metrics.submission import (
    SCANNET20_TO_NYU40,
    masks_from_instance_ids,
    nyu40_to_scannet20,
    read_instance_submission,
    read_semantic_submission,
    scannet20_to_nyu40,
    write_instance_submission,
    write_semantic_submission,
)


def test_label_maps_are_inverse():
    idx = np.arange(20)
    nyu = scannet20_to_nyu40(idx)
    assert nyu.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39]
    assert nyu40_to_scannet20(nyu).tolist() == idx.tolist()
    assert nyu40_to_scannet20([0, 13, 40, 41, -1]).tolist() == [-100] * 5
    assert tuple(nyu.tolist()) == SCANNET20_TO_NYU40


def test_semantic_write_read_back(tmp_path):
    labels = np.random.default_rng(0).integers(0, 20, size=500)
    path = write_semantic_submission(tmp_path / "sem", "scene0707_00", torch.as_tensor(labels))
    assert path == tmp_path / "sem" / "scene0707_00.txt"
    lines = path.read_text().splitlines()
    assert len(lines) == 500 and lines[:3] == [str(SCANNET20_TO_NYU40[v]) for v in labels[:3]]
    assert np.array_equal(read_semantic_submission(path, num_vertices=500), labels)
    assert np.array_equal(read_semantic_submission(path, nyu40=True), np.asarray(SCANNET20_TO_NYU40)[labels])


def test_instance_write_read_back(tmp_path):
    ids = np.array([0, 1, 1, 2, 0, 2, 2, 3])
    masks, inst = masks_from_instance_ids(ids)
    assert inst.tolist() == [1, 2, 3] and masks.sum(axis=1).tolist() == [2, 3, 1]
    masks = np.concatenate([masks, masks[:1] | masks[2:3]])  # overlapping masks are allowed
    labels = np.array([3, 8, 17, 3])
    scores = np.array([0.9, 0.123456789, 1.0, 0.25])
    path = write_instance_submission(tmp_path, "scene0011_01", masks, labels, scores)
    assert path.read_text().splitlines() == [  # by decreasing confidence (the official script's visiting order)
        "pred_mask/scene0011_01_000.txt 34 1.0",
        "pred_mask/scene0011_01_001.txt 4 0.9",
        "pred_mask/scene0011_01_002.txt 4 0.25",
        "pred_mask/scene0011_01_003.txt 9 0.123456789",
    ]
    assert (tmp_path / "pred_mask" / "scene0011_01_003.txt").read_text() == "0\n0\n0\n1\n0\n1\n1\n0\n"
    order = [2, 0, 3, 1]
    m, lab, sc = read_instance_submission(path, num_vertices=8)
    assert m.dtype == bool and np.array_equal(m, masks[order])
    assert np.array_equal(lab, labels[order]) and np.array_equal(sc, scores[order])
    _, nyu, _ = read_instance_submission(path, nyu40=True)
    assert nyu.tolist() == [34, 4, 4, 9]


def test_instance_torch_inputs_custom_mask_dir_and_empty(tmp_path):
    masks = torch.tensor([[True, False, True]])
    path = write_instance_submission(tmp_path, "s0", masks, torch.tensor([5]), torch.tensor([0.5]),
                                     mask_dir="masks")
    assert path.read_text() == "masks/s0_000.txt 6 0.5\n"
    m, lab, sc = read_instance_submission(path)
    assert m.tolist() == [[True, False, True]] and lab.tolist() == [5] and sc.tolist() == [0.5]
    empty = write_instance_submission(tmp_path / "e", "s1", np.zeros((0, 4), bool), [], [])
    assert empty.read_text() == ""
    m, lab, sc = read_instance_submission(empty, num_vertices=4)
    assert m.shape == (0, 4) and lab.size == 0 and sc.size == 0


@pytest.mark.parametrize(
    "labels, match",
    [([0, 20], "ScanNet-20"), ([-100, 1], "ScanNet-20"), ([0.5, 1.0], "integers"), ([[1, 2]], "dimension")],
)
def test_semantic_bad_labels(tmp_path, labels, match):
    with pytest.raises(ValueError, match=match):
        write_semantic_submission(tmp_path, "scene0000_00", np.asarray(labels))


@pytest.mark.parametrize("scene", ["", "a/b", "x y", ".."])
def test_bad_scene_names(tmp_path, scene):
    with pytest.raises(ValueError, match="scene"):
        write_semantic_submission(tmp_path, scene, [1, 2])


@pytest.mark.parametrize(
    "masks, labels, scores, kwargs, match",
    [
        (np.ones((2, 3), bool), [1], [0.5, 0.5], {}, "must match"),
        (np.ones((2, 3), bool), [1, 2], [0.5], {}, "must match"),
        (np.ones(3, bool), [1], [0.5], {}, r"\[K, V\]"),
        (np.full((1, 3), 2), [1], [0.5], {}, "0 and 1"),
        (np.ones((1, 3), bool), [20], [0.5], {}, "ScanNet-20"),
        (np.ones((1, 3), bool), [1], [float("nan")], {}, "finite"),
        (np.ones((1, 3), bool), [1], [0.5], {"mask_dir": "../out"}, "mask_dir"),
    ],
)
def test_instance_bad_input(tmp_path, masks, labels, scores, kwargs, match):
    with pytest.raises(ValueError, match=match):
        write_instance_submission(tmp_path, "scene0000_00", masks, labels, scores, **kwargs)


def test_readers_reject_bad_files(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        read_semantic_submission(tmp_path / "missing.txt")
    (tmp_path / "sem.txt").write_text("1\n2\nthree\n")
    with pytest.raises(ValueError, match="integer"):
        read_semantic_submission(tmp_path / "sem.txt")
    (tmp_path / "sem.txt").write_text("1\n2\n")
    with pytest.raises(ValueError, match="expected 3"):
        read_semantic_submission(tmp_path / "sem.txt", num_vertices=3)

    path = write_instance_submission(tmp_path / "i", "s", np.eye(3, dtype=bool), [1, 2, 3], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="expected 4"):
        read_instance_submission(path, num_vertices=4)
    (tmp_path / "i" / "pred_mask" / "s_001.txt").write_text("0\n1\n")
    with pytest.raises(ValueError, match="expected 3"):
        read_instance_submission(path)
    (tmp_path / "i" / "pred_mask" / "s_001.txt").write_text("0\n2\n0\n")
    with pytest.raises(ValueError, match="0 and 1"):
        read_instance_submission(path)
    (tmp_path / "i" / "pred_mask" / "s_001.txt").unlink()
    with pytest.raises(ValueError, match="not found"):
        read_instance_submission(path)
    for line, match in (("pred_mask/s_000.txt 4", "expected"), ("pred_mask/s_000.txt x 0.5", "int"),
                        ("pred_mask/s_000.txt 4 inf", "finite")):
        path.write_text(line + "\n")
        with pytest.raises(ValueError, match=match):
            read_instance_submission(path)
