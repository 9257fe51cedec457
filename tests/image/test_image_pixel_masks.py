"""New-pixel masks: the pixels of each frame whose voxel its TSDF change set adds or changes, cached
per scan and carried by the frame dataset through its crops and flips."""

import numpy as np
import pytest
import torch
from data.roomkit import write_tiny_scan

from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.recon.tsdf import ReconstructionConfig, TSDFReconstructor
from insconv.data.train.frames import FrameAugment, FrameDataset, collate_frames
from insconv.image import backproject_pixels
from insconv.image.pixel_masks import PixelMasks, new_pixel_masks
from insconv.sparse.coords import pack_grid

VOXEL = 0.1


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    root = tmp_path_factory.mktemp("pixel_masks")
    write_tiny_scan(root, "scene0000_00", n=6)
    return root, ScanNetDataset(root).frames("scene0000_00")


def test_masks_are_the_pixels_of_each_frames_change_set(scan):
    _, seq = scan
    cfg = ReconstructionConfig(voxel_size=VOXEL)
    masks, new_only = new_pixel_masks(seq, cfg), new_pixel_masks(seq, cfg, changed=False)
    recon = TSDFReconstructor(cfg)
    for i in range(len(seq)):
        fr = seq.frame(i)
        cs = recon.integrate(fr.depth, fr.color, seq.intrinsic, seq.pose(i))
        pix, grid = backproject_pixels(fr.depth, seq.intrinsic, seq.pose(i), VOXEL)
        want = np.zeros(fr.depth.size, bool)
        want[pix.numpy()[np.isin(pack_grid(grid.numpy()), pack_grid(cs.grid))]] = True
        np.testing.assert_array_equal(masks[i].reshape(-1), want)
    assert masks[0].sum() > 0.8 * (seq.frame(0).depth > 0).sum()  # the first frame: (almost) every pixel is new
    assert (new_only <= masks).all()


def test_the_cache_holds_them_and_the_dataset_crops_them_with_the_frame(scan, tmp_path):
    _, seq = scan
    store = PixelMasks(tmp_path, voxel_size=VOXEL)
    assert store.ensure([seq]) == 1 and store.ensure([seq]) == 0  # computed once
    full = new_pixel_masks(seq, ReconstructionConfig(voxel_size=VOXEL))
    np.testing.assert_array_equal(PixelMasks(tmp_path, voxel_size=VOXEL).mask(seq.name, 3), full[3])
    aug = FrameAugment(flip=1.0, crop=(60, 80), brightness=0, contrast=0, color_gain=0)
    image, _, mask = FrameDataset([seq], train=True, augment=aug, masks=store)[(3, 0)]
    assert torch.equal(mask, torch.from_numpy(full[3][:, ::-1].copy()))  # mirrored with the frame
    batch = collate_frames([FrameDataset([seq], train=False, masks=store)[i] for i in (1, 2)])
    assert batch.mask.shape == (2, 60, 80) and torch.equal(batch.mask[0], torch.from_numpy(full[1]))
    with pytest.raises(ValueError, match=r"scene0001_00_100mm.npz: missing file"):
        store.mask("scene0001_00", 0)
