"""Labelled frames for the 2D network, read from scans written in ScanNet's exported layout."""

import numpy as np
import pytest
import torch
from data.roomkit import write_tiny_scan

from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.scene import SkippedFrameWarning
from insconv.data.train.datamodule import FrameDataModule
from insconv.data.train.frames import FrameAugment, FrameDataset, collate_frames


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    seqs = {}
    for i, name in enumerate(["scene0000_00", "scene0001_00", "scene0002_00"]):
        seqs[name] = write_tiny_scan(root, name, seed=i, n=6)[1]
    (root / "scannetv2_train.txt").write_text("scene0000_00\nscene0001_00\n")
    (root / "scannetv2_val.txt").write_text("scene0002_00\n")
    return root, seqs


def test_items_are_the_frames_with_their_labels(scans):
    root, seqs = scans
    ds = FrameDataset([ScanNetDataset(root).frames("scene0000_00")], frame_step=2, train=False)
    assert len(ds) == 3
    image, sem, mask = ds[1]
    ref = seqs["scene0000_00"].frame(2)
    assert mask is None  # no data.pixel_masks
    assert image.shape == (3, 60, 80) and image.dtype == torch.float32 and sem.shape == (60, 80)
    assert torch.equal(sem, torch.from_numpy(ref.semantic))
    # colour round-trips through JPEG: close to the rendered frame, in [0, 1]
    assert float((image * 255 - torch.from_numpy(ref.color).permute(2, 0, 1).float()).abs().mean()) < 12
    assert float(image.min()) >= 0 and float(image.max()) <= 1


def test_augmentation_is_keyed_by_seed_epoch_and_index(scans):
    root, _ = scans
    seq = ScanNetDataset(root).frames("scene0001_00")
    aug = FrameAugment(flip=0.5, crop=(32, 48), brightness=0.1, contrast=0.2)
    ds = FrameDataset([seq], train=True, seed=3, augment=aug)
    a, b = ds[(2, 5)], ds[(2, 5)]
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert a[0].shape == (3, 32, 48) and a[1].shape == (32, 48)
    assert any(not torch.equal(ds[(2, e)][0], a[0]) for e in range(6, 9))
    # a flip-only crop of the whole frame: labels mirrored exactly
    plain = FrameDataset([seq], train=False)[2][1]
    flips = FrameDataset([seq], train=True, augment=FrameAugment(flip=1.0, brightness=0, contrast=0, color_gain=0))
    assert torch.equal(flips[(2, 0)][1], plain.flip(1))
    with pytest.raises(ValueError, match="crop 64x96 .* larger than the frame 60x80"):
        FrameDataset([seq], augment=FrameAugment(crop=(64, 96)))[(0, 0)]


def test_an_unreadable_frame_is_skipped_with_a_warning(scans, tmp_path):
    import shutil

    root, _ = scans
    copy = tmp_path / "scans" / "scene0000_00"
    shutil.copytree(root / "scans" / "scene0000_00", copy)
    (copy / "color" / "1.jpg").write_bytes(b"not a jpeg")
    ds = FrameDataset([ScanNetDataset(tmp_path).frames("scene0000_00")], train=False)
    with pytest.warns(SkippedFrameWarning, match=r"scene0000_00 frame 1: .*1.jpg"):
        image, sem, _ = ds[1]
    assert float(image.abs().sum()) == 0 and bool((sem == -100).all())


def test_unlabelled_sequences_and_mixed_sizes_are_refused(scans, tmp_path):
    root, _ = scans
    seq = ScanNetDataset(root).frames("scene0000_00")
    seq._has_labels = False
    with pytest.raises(ValueError, match=r"without per-pixel labels .*scene0000_00"):
        FrameDataset([seq])
    with pytest.raises(ValueError, match=r"different sizes \[\(30, 40\), \(60, 80\)\]"):
        collate_frames([(torch.zeros(3, 60, 80), torch.zeros(60, 80), None),
                        (torch.zeros(3, 30, 40), torch.zeros(30, 40), None)])


def test_the_data_module_splits_counts_and_batches(scans):
    root, _ = scans
    dm = FrameDataModule(dataset="scannet", root=str(root), val_frame_step=2, batch_size=4, val_batch_size=2,
                         augment={"crop": [32, 48]})  # fmt: skip
    assert dm.split_names() == (["scene0000_00", "scene0001_00"], ["scene0002_00"])
    dm.setup("fit")
    assert len(dm.train_set) == 12 and len(dm.val_set) == 3
    counts = np.array(dm.class_counts(20))
    assert counts.sum() > 0 and counts[1] > 0  # the floor is in every frame
    batches = list(dm.train_dataloader())
    assert len(batches) == 3 and batches[0].image.shape == (4, 3, 32, 48)
    val = list(dm.val_dataloader())
    assert [len(b) for b in val] == [2, 1] and val[0].image.shape == (2, 3, 60, 80)
    with pytest.raises(ValueError, match="synthetic | scannet"):
        FrameDataModule(dataset="scenenn")
    with pytest.raises(ValueError, match="no scan folders"):
        FrameDataModule(dataset="scannet", root=str(root / "absent")).split_names()
