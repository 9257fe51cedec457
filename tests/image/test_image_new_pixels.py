"""Exact new-pixel 2D inference: the dense run's logits at the wanted pixels, from less work."""

import pytest
import torch

from insconv.image import ImageSegNet
from insconv.image.new_pixels import logits_at


def _net(depth: int) -> ImageSegNet:
    torch.manual_seed(depth)
    net = ImageSegNet(num_classes=5, width=4, depth=depth)
    with torch.no_grad():  # non-trivial BatchNorm statistics
        net.train()(torch.rand(4, 3, 60, 80))
    return net.eval()


def _masks(h: int, w: int) -> dict[str, torch.Tensor]:
    blob = torch.zeros(h, w, dtype=torch.bool)
    blob[5:12, 60:70] = True
    blob[40, 63] = True
    corners = torch.zeros(h, w, dtype=torch.bool)
    corners[0, 0] = corners[h - 1, w - 1] = True
    band = torch.zeros(h, w, dtype=torch.bool)
    band[:, -6:] = True
    return {"blob": blob, "corners": corners, "band": band, "all": torch.ones(h, w, dtype=torch.bool)}


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_logits_equal_the_dense_run_at_the_wanted_pixels(depth):
    net = _net(depth)
    image = torch.rand(3, 61, 83)  # not a multiple of the stride: the dense run pads, so does this
    with torch.no_grad():
        dense = net(image[None])[0]
    for name, mask in _masks(61, 83).items():
        run = logits_at(net, image, mask, dense_above=1.0)
        assert run.pixels.tolist() == torch.nonzero(mask.reshape(-1)).squeeze(1).tolist(), name
        assert torch.allclose(run.logits, dense[:, mask].T, atol=1e-5), name
        assert 0 < run.needed_fraction <= run.work_fraction <= 1.0 and not run.dense
        assert all(n <= p for n, p in zip(run.needed, run.positions)), name
    assert logits_at(net, image, _masks(61, 83)["band"], dense_above=1.0).work_fraction < 0.6  # a tenth of the width
    full = logits_at(net, torch.rand(3, 64, 96), torch.ones(64, 96, dtype=torch.bool), dense_above=1.0)
    assert full.needed == full.dense_positions  # (a size of a multiple of the stride: no padding)


def test_the_dense_run_serves_masks_whose_boxes_cost_more():
    """Above ``dense_above`` of the dense work the dense run computes the wanted pixels: the same logits."""
    net = _net(2)
    image = torch.rand(3, 61, 83)
    corners = _masks(61, 83)["corners"]
    boxed, dense = logits_at(net, image, corners, dense_above=1.0), logits_at(net, image, corners)
    assert not boxed.dense and dense.dense and dense.work_fraction == 1.0
    assert dense.needed == boxed.needed and dense.needed_fraction < 0.5  # two corners need little, their box all
    assert torch.allclose(dense.logits, boxed.logits, atol=1e-5)


def test_no_pixels_no_work_and_training_mode_is_refused():
    net = _net(2)
    run = logits_at(net, torch.rand(3, 20, 24), torch.zeros(20, 24, dtype=torch.bool))
    assert run.logits.shape == (0, 5) and run.work_fraction == 0.0
    with pytest.raises(ValueError, match="eval mode"):
        logits_at(net.train(), torch.rand(3, 20, 24), torch.ones(20, 24, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"mask \[H, W\] expected"):
        logits_at(net.eval(), torch.rand(3, 20, 24), torch.ones(20, 25, dtype=torch.bool))
