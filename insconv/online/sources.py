"""Network sources of the online pipeline: plain (full) inference and incremental inference.

- :class:`PlainNetwork` runs a standard :class:`~insconv.models.InsConvNet` forward on any set
  of voxels (the ``full``, ``frustum`` and ``blocks`` methods, and the reference forward that
  measures the drift of incremental inference).
- :class:`IncrementalNetwork` adapts an incremental network of :mod:`insconv.incremental`
  (``reset(coords, feats)``, ``step(coords, feats)``, ``refresh()``) to the pipeline.

Every output is a :class:`~insconv.models.SegmentationOutput` on the CPU (the fusion stages
run there) whose ``coords`` say which sites it covers.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from insconv import incremental
from insconv.incremental.network import IncrementalNet
from insconv.models import InsConvNet, SegmentationOutput
from insconv.sparse import SparseTensor

INCREMENTAL_MODES = ("ins", "ins_np", "exact")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _cpu(out: SegmentationOutput) -> SegmentationOutput:
    return SegmentationOutput(
        out.logits.detach().float().cpu(),
        out.embedding.detach().float().cpu(),
        out.uncertainty.detach().float().cpu(),
        out.features.detach().float().cpu(),
        out.coords.detach().cpu(),
    )


def take(out: SegmentationOutput, index: Tensor) -> SegmentationOutput:
    """Rows ``index`` of every field of ``out``."""
    return SegmentationOutput(
        out.logits[index], out.embedding[index], out.uncertainty[index], out.features[index],
        out.coords[index],
    )


class PlainNetwork:
    """Standard sparse-convolution inference with an :class:`InsConvNet` (eval mode).

    Args:
        model: the network (moved to ``device`` and put in eval mode).
        device: where it runs.
    """

    incremental = False

    def __init__(self, model: InsConvNet, device: str | torch.device = "cpu") -> None:
        if not isinstance(model, InsConvNet):
            raise ValueError(f"model must be an InsConvNet, got {type(model).__name__}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.in_channels = int(model.config["in_channels"])

    @torch.no_grad()
    def forward(self, coords: Tensor, feats: Tensor) -> tuple[SegmentationOutput, Tensor]:
        """Full inference on the given voxels.

        Args:
            coords: int32 ``[M, 4]`` unique coordinates (the batch column may split the input
                into independent pieces, as the ``blocks`` method does); feats ``[M, C]``.

        Returns:
            ``(output, order)``: outputs in sorted-site order and ``order`` int64 ``[M]`` with
            ``output row i`` = ``input row order[i]``.
        """
        m = coords.shape[0]
        if m == 0:
            raise ValueError("PlainNetwork.forward: no voxels to infer")
        x = SparseTensor(coords.to(self.device), feats.to(self.device, torch.float32))
        out = self.model(x)
        _sync(self.device)
        order = x.input_order.cpu() if x.input_order is not None else torch.arange(m)
        return _cpu(out), order


class IncrementalNetwork:
    """Adapter around an incremental network of :mod:`insconv.incremental`.

    The wrapped object must provide ``reset(coords, feats)`` (full forward of a scene that
    (re)fills every cache) and ``step(coords, feats)`` (incremental update from the given
    voxels with their current features; voxels whose features did not change enter with a
    zero residual), both returning a :class:`SegmentationOutput` whose ``coords`` are the
    updated sites.

    Args:
        net: the incremental network.
        device: where its caches live.
        reference: plain network with the same weights, for measuring drift (optional).
    """

    incremental = True

    def __init__(self, net, device: str | torch.device = "cpu", reference: PlainNetwork | None = None) -> None:
        for attr in ("reset", "step"):
            if not callable(getattr(net, attr, None)):
                raise ValueError(f"incremental network {type(net).__name__} has no {attr}() method")
        self.net = net
        self.device = torch.device(device)
        self.reference = reference
        self.started = False

    @property
    def in_channels(self) -> int | None:
        """Input channels of the wrapped network's model (None when it does not say)."""
        model = getattr(self.net, "model", None)
        return int(model.config["in_channels"]) if isinstance(model, InsConvNet) else None

    @torch.no_grad()
    def reset(self, coords: Tensor, feats: Tensor) -> SegmentationOutput:
        """Full forward on the whole current scene; caches start from it."""
        out = self.net.reset(coords.to(self.device), feats.to(self.device, torch.float32))
        _sync(self.device)
        self.started = True
        return _cpu(out)

    def set_coarse_lag(self, from_level: int, every: int) -> None:
        """Run the wrapped network's levels ``>= from_level`` every ``every``-th step
        (``IncrementalNet.set_coarse_lag``); raises if it has no such schedule."""
        fn = getattr(self.net, "set_coarse_lag", None)
        if not callable(fn):
            raise ValueError(f"incremental network {type(self.net).__name__} has no coarse-level schedule "
                             "(set_coarse_lag); set coarse_from to null")
        fn(from_level, every)

    @torch.no_grad()
    def flush(self) -> SegmentationOutput | None:
        """Run what the wrapped network holds back (``IncrementalNet.flush``); outputs at the
        updated sites, None when nothing is pending or the network has no such work."""
        fn = getattr(self.net, "flush", None)
        if not self.started or not callable(fn):
            return None
        out = fn()
        _sync(self.device)
        return None if out is None else _cpu(out)

    @torch.no_grad()
    def estimate(self) -> SegmentationOutput | None:
        """The network's current output estimate at every site (None if it cannot report it)."""
        fn = getattr(self.net, "outputs", None)
        if not self.started or not callable(fn):
            return None
        return _cpu(fn())

    def nbytes(self) -> int:
        """Bytes of the incremental state (caches + geometry) when the network reports them."""
        report = getattr(self.net, "memory_report", None)
        return int(report()["total_bytes"]) if callable(report) else 0

    @torch.no_grad()
    def step(self, coords: Tensor, feats: Tensor, complete: bool = False) -> SegmentationOutput:
        """Incremental update from ``coords [M, 4]`` / ``feats [M, C]``; outputs at updated sites.
        ``complete``: nothing is held back in this step (a coarse lag's levels run)."""
        if not self.started:
            raise RuntimeError("IncrementalNetwork.step before reset")
        kw = {"run_coarse": True} if complete and getattr(self.net, "coarse_lag", None) is not None else {}
        out = self.net.step(coords.to(self.device), feats.to(self.device, torch.float32), **kw)
        _sync(self.device)
        return _cpu(out)


def plain_from_incremental(net, device: str | torch.device = "cpu") -> PlainNetwork:
    """A :class:`PlainNetwork` with the weights of an incremental network.

    Uses ``net.model`` (the wrapped :class:`InsConvNet`) when the incremental network exposes
    it, else ``net.to_model()``.
    """
    model = getattr(net, "model", None)
    if not isinstance(model, InsConvNet) and callable(getattr(net, "to_model", None)):
        model = net.to_model()
    if not isinstance(model, InsConvNet):
        raise ValueError(
            f"{type(net).__name__} exposes no InsConvNet (.model or .to_model()); "
            "cannot build the plain reference network"
        )
    return PlainNetwork(model, device)


def load_artifact(path: str | Path, mode: str, device: str | torch.device = "cpu"):
    """Load an exported artifact: ``(incremental network in mode, plain network)``."""
    if mode not in INCREMENTAL_MODES:
        raise ValueError(f"incremental mode must be one of {INCREMENTAL_MODES}, got {mode!r}")
    net = incremental.load(path, device, mode=mode)
    return net, plain_from_incremental(net, device)


def incremental_from_model(model: InsConvNet, mode: str, device: str | torch.device = "cpu"):
    """An incremental network (``mode``) sharing the weights of a plain :class:`InsConvNet`
    (no neighbour-propagation weights: ``ins_np`` then propagates nothing extra; exported
    artifacts carry fitted ones)."""
    if mode not in INCREMENTAL_MODES:
        raise ValueError(f"incremental mode must be one of {INCREMENTAL_MODES}, got {mode!r}")
    return IncrementalNet(model.to(torch.device(device)), mode=mode)
