"""SCN's sparse form of the 2D network: a pixel set convolved with the project's sparse engine on the
z = 0 plane, outputs in the given pixel order, read from the set alone."""

import pytest
import torch
import torch.nn.functional as F

from insconv.image.sparse_network import SparsePixelNet, network_kind, pixel_set
from insconv.sparse import SparseTensor, SubMConv3d


def _net(depth: int = 2) -> SparsePixelNet:
    torch.manual_seed(depth)
    net = SparsePixelNet(num_classes=5, width=4, depth=depth)
    images, masks = torch.rand(2, 3, 24, 32), torch.rand(2, 24, 32) < 0.5
    with torch.no_grad():  # non-trivial BatchNorm statistics
        net.train().image_logits(images, masks)
    return net.eval()


def test_a_submanifold_conv_on_the_pixel_plane_is_a_3x3_conv():
    """On every pixel of an image, the engine's 3x3x3 submanifold conv equals conv2d with its in-plane taps."""
    torch.manual_seed(0)
    image = torch.rand(1, 4, 9, 11)
    coords, values = pixel_set(image, torch.ones(1, 9, 11, dtype=torch.bool))
    conv = SubMConv3d(4, 6, 3)
    out = conv(SparseTensor(coords, values)).feats
    planar = conv.weight.detach().reshape(3, 3, 3, 4, 6)[:, :, 1].permute(3, 2, 0, 1)  # (v, u) taps at z = 0
    ref = F.conv2d(image, planar, padding=1)[0].permute(1, 2, 0).reshape(-1, 6)
    assert torch.allclose(out, ref, atol=1e-5)


def test_outputs_follow_the_pixel_order_and_each_image_is_its_own_set():
    net = _net()
    images, masks = torch.rand(2, 3, 24, 32), torch.rand(2, 24, 32) < 0.3
    with torch.no_grad():
        both = net.image_logits(images, masks)
        alone = torch.cat([net.image_logits(images[i: i + 1], masks[i: i + 1]) for i in range(2)])
        coords, colors = pixel_set(images, masks)
        perm = torch.randperm(coords.shape[0])
        shuffled = net(coords[perm], colors[perm])
    assert both.shape == (int(masks.sum()), 5)
    assert torch.allclose(both, alone, atol=1e-5)
    assert torch.allclose(shuffled, both[perm], atol=1e-5)
    # nothing outside the set is read: other colours there change nothing
    other = torch.where(masks[:, None], images, torch.rand_like(images))
    with torch.no_grad():
        assert torch.allclose(net.image_logits(other, masks), both, atol=1e-6)
    assert network_kind(net) == "sparse"
    with pytest.raises(ValueError, match=r"images \[B, C, H, W\] and masks \[B, H, W\]"):
        pixel_set(images, masks[0])


def test_it_fits_a_two_class_pixel_set():
    torch.manual_seed(0)
    net = SparsePixelNet(num_classes=2, width=4, depth=2)
    image = torch.zeros(1, 3, 32, 32)
    image[:, :, :, 16:] = 1.0
    target = torch.zeros(32, 32, dtype=torch.int64)
    target[:, 16:] = 1
    mask = torch.rand(1, 32, 32) < 0.4
    opt = torch.optim.Adam(net.parameters(), lr=0.02)
    for _ in range(60):
        loss = F.cross_entropy(net.image_logits(image, mask), target[mask[0]])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net.eval().image_logits(image, mask).argmax(1)
    assert (pred == target[mask[0]]).float().mean() > 0.95
