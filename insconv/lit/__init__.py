"""Lightning glue: the LightningModule (``insconv.lit.module``), LR schedules, callbacks, and a
Lightning-free checkpoint reader (``insconv.lit.checkpoint``). Importing the package imports
neither Lightning nor Hydra."""

from __future__ import annotations

from pathlib import Path

import torch

from insconv.lit.checkpoint import read_network
from insconv.models import InsConvNet


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> InsConvNet:
    """The trained network of a training checkpoint or state dict (eval mode), read with
    weights_only=True (:func:`insconv.lit.checkpoint.read_network`)."""
    return read_network(path, map_location=map_location)[0]


__all__ = ["load_model"]
