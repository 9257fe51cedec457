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
        run = logits_at(net, image, mask)
        assert run.pixels.tolist() == torch.nonzero(mask.reshape(-1)).squeeze(1).tolist(), name
        assert torch.allclose(run.logits, dense[:, mask].T, atol=1e-5), name
        assert 0 < run.work_fraction <= 1.0
    assert logits_at(net, image, _masks(61, 83)["band"]).work_fraction < 0.6  # a band of a tenth of the width


def test_no_pixels_no_work_and_training_mode_is_refused():
    net = _net(2)
    run = logits_at(net, torch.rand(3, 20, 24), torch.zeros(20, 24, dtype=torch.bool))
    assert run.logits.shape == (0, 5) and run.work_fraction == 0.0
    with pytest.raises(ValueError, match="eval mode"):
        logits_at(net.train(), torch.rand(3, 20, 24), torch.ones(20, 24, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"mask \[H, W\] expected"):
        logits_at(net.eval(), torch.rand(3, 20, 24), torch.ones(20, 25, dtype=torch.bool))
