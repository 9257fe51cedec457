"""ImageSegNet: shapes for any image size, the receptive-field bound, and that it can learn."""

import pytest
import torch

from insconv.image import ImageSegNet


@pytest.mark.parametrize("size", [(16, 16), (37, 53), (60, 80)])
def test_logits_have_the_input_size(size):
    net = ImageSegNet(num_classes=5, width=4, depth=3).eval()
    out = net(torch.rand(2, 3, *size))
    assert out.shape == (2, 5, *size) and torch.isfinite(out).all()


def test_an_input_pixel_changes_outputs_only_within_the_receptive_radius():
    torch.manual_seed(1)
    net = ImageSegNet(num_classes=3, width=4, depth=3).eval()
    r = net.receptive_radius
    x = torch.rand(1, 3, 2 * r + 40, 2 * r + 48)
    cy, cx = r + 17, r + 21
    y2 = x.clone()
    y2[0, :, cy, cx] += 1.0
    with torch.no_grad():
        d = (net(x) - net(y2)).abs().amax(1)[0]
    rows, cols = torch.nonzero(d > 0, as_tuple=True)
    assert rows.numel() > 0
    assert int((rows - cy).abs().max()) <= r and int((cols - cx).abs().max()) <= r
    # the bound is not loose by more than the strides' asymmetry
    assert int((rows - cy).abs().max()) >= r // 2


def test_bad_input_is_refused():
    net = ImageSegNet(width=4, depth=2)
    with pytest.raises(ValueError, match=r"expected images \[B, 3, H, W\]"):
        net(torch.rand(3, 16, 16))
    with pytest.raises(ValueError, match="depth and width"):
        ImageSegNet(depth=0)


def test_it_fits_a_two_class_image():
    """Left half class 0 (dark), right half class 1 (bright, with noise): fitted in 60 steps."""
    torch.manual_seed(0)
    net = ImageSegNet(num_classes=2, width=4, depth=2)
    x = torch.rand(4, 3, 24, 32) * 0.3
    x[..., 16:] += 0.5
    y = torch.zeros(4, 24, 32, dtype=torch.long)
    y[..., 16:] = 1
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss = torch.nn.functional.cross_entropy(net(x), y)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    acc = (net(x).argmax(1) == y).float().mean()
    assert loss.item() < 0.2 * first and float(acc) > 0.95
