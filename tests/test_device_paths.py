"""The network on every available device: a small fit, run-to-run determinism of training,
incremental ``exact`` equal to the full forward there and to the CPU's outputs.

``make gpu-check`` runs these with ``-k cuda`` (with tests/sparse: the engine against the dense
reference on the device); on a machine without CUDA only the ``cpu`` cases run.
"""

from __future__ import annotations

import pytest
import torch
from incremental.inckit import scene_sequence, tiny_model
from sparse.sparsekit import DEVICES

from insconv.incremental import IncrementalNet
from insconv.incremental.sequences import random_scene
from insconv.incremental.validate import full_forward
from insconv.losses import InsConvLoss, LossTargets
from insconv.models import InsConvNet
from insconv.sparse import SparseTensor


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _labelled_scene(device: str):
    """A small random surface scene, its colour and labels from the geometry: 4 classes by
    (x, z) half, one instance per class. Returns (SparseTensor, LossTargets)."""
    coords, feats = random_scene(12, num_rects=5, seed=3, channels=3)
    xyz = coords[:, 1:].float()
    semantic = (xyz[:, 2] > xyz[:, 2].median()).long() + 2 * (xyz[:, 0] > xyz[:, 0].median()).long()
    feats = feats + torch.nn.functional.one_hot(semantic, 4)[:, :3].float()
    x = SparseTensor(coords.to(device), feats.to(device))
    order = x.input_order if x.input_order is not None else torch.arange(len(coords))
    sem = semantic[order.cpu()].to(device)
    targets = LossTargets(x.coords[:, 0].long(), sem, sem.clone())
    return x, targets


def _model(device: str, seed: int = 0) -> InsConvNet:
    torch.manual_seed(seed)
    return InsConvNet(in_channels=3, m=8, levels=3, reps=1, num_classes=4, embed_dim=3).to(device)


@pytest.mark.parametrize("device", DEVICES)
def test_small_fit_on_the_device(device):
    x, targets = _labelled_scene(device)
    net = _model(device)
    crit = InsConvLoss(uncertainty_weight=0.0, consistency_weight=0.0)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss, _ = crit(net(x), targets)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    net.eval()
    with torch.no_grad():
        acc = float((net(x).logits.argmax(1) == targets.semantic).float().mean())
    assert losses[-1] < 0.5 * losses[0] and acc > 0.9, (losses[0], losses[-1], acc)


@pytest.mark.parametrize("device", DEVICES)
def test_training_steps_repeat_bit_for_bit(device):
    def run() -> tuple[torch.Tensor, list[torch.Tensor]]:
        x, targets = _labelled_scene(device)
        net = _model(device, seed=1)
        crit = InsConvLoss(consistency_weight=0.0)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-2)
        for _ in range(3):
            loss, _ = crit(net(x), targets)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return net(x).logits.detach(), [p.grad.clone() for p in net.parameters() if p.grad is not None]

    (a, ga), (b, gb) = run(), run()
    assert torch.equal(a, b)
    assert len(ga) == len(gb) and all(torch.equal(u, v) for u, v in zip(ga, gb))


@pytest.mark.parametrize("device", DEVICES)
def test_incremental_exact_equals_full_forward_on_the_device(device):
    model = tiny_model(torch.float32, m=4, levels=3, reps=1).to(device)
    cpu_model = tiny_model(torch.float32, m=4, levels=3, reps=1)
    seq = scene_sequence(frames=6, size=10, seed=2, dtype=torch.float32)
    net = IncrementalNet(model, mode="exact")
    net.reset(seq.frames[0].coords, seq.frames[0].feats)
    for fr in seq.frames[1:]:
        net.step(fr.coords, fr.feats)
        coords, feats = net.scene()
        out = net.outputs()
        assert out.logits.device.type == torch.device(device).type
        ref = full_forward(model, coords, feats)
        cpu = full_forward(cpu_model, coords.cpu(), feats.cpu())
        for k in ("features", "logits", "embedding", "uncertainty"):
            assert (getattr(out, k) - ref[k]).abs().max().item() < 1e-4, k
            assert (getattr(out, k).cpu() - cpu[k]).abs().max().item() < 1e-4, k
