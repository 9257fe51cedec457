"""Read a training checkpoint without Lightning or Hydra: the network and its plain hparams.

A checkpoint of :class:`insconv.lit.module.InsConvLitModule` stores the network weights under
``state_dict["net.*"]`` and the constructor arguments (plain numbers, strings, lists, dicts)
under ``hyper_parameters``, so ``torch.load(weights_only=True)`` suffices.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from insconv.models import NET_CONFIG_KEYS, InsConvNet


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True`` (ValueError when unreadable)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: checkpoint file not found")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"{p}: cannot load checkpoint with weights_only=True ({e})") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ValueError(f"{p}: not an insconv training checkpoint (missing state_dict / hyper_parameters)")
    return ckpt


def load_network(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[InsConvNet, dict[str, Any]]:
    """The trained :class:`InsConvNet` (eval mode) and the checkpoint's hyper-parameters."""
    ckpt = read_checkpoint(path, map_location)
    hp = dict(ckpt["hyper_parameters"])
    missing = [k for k in NET_CONFIG_KEYS if k not in hp]
    if missing:
        raise ValueError(f"{path}: hyper_parameters lack {missing}")
    net = InsConvNet(**{k: int(hp[k]) for k in NET_CONFIG_KEYS})
    state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    net.load_state_dict(state)
    return net.eval(), hp
