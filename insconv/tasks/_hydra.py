"""Helpers shared by the task functions: instantiate callback / logger groups, resolve paths
and the compute device."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def instantiate_group(cfg: DictConfig | None, what: str) -> list[Any]:
    """Objects of a config group whose entries each carry ``_target_`` (None entries skipped)."""
    out: list[Any] = []
    if not cfg:
        return out
    if not isinstance(cfg, DictConfig):
        raise ValueError(f"{what}: expected a mapping of name -> {{_target_: ...}}, got {type(cfg).__name__}")
    for name, spec in cfg.items():
        if spec is None:
            continue
        if not isinstance(spec, DictConfig) or "_target_" not in spec:
            raise ValueError(f"{what}.{name}: missing _target_")
        log.info("instantiating %s.%s <%s>", what, name, spec._target_)
        out.append(instantiate(spec, _convert_="all"))
    return out


def to_primitive(cfg: DictConfig | Any) -> Any:
    """Resolved plain containers (what checkpoints and loggers may store)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


def output_dir(cfg: DictConfig) -> Path:
    """The run directory (``paths.output_dir``)."""
    try:
        d = cfg.paths.output_dir
    except Exception as e:  # noqa: BLE001 - the hydra resolver fails outside a Hydra run
        raise ValueError(f"paths.output_dir: cannot resolve ({e}); set it explicitly") from None
    return Path(d)


def torch_device(name: str | None) -> torch.device:
    """The ``device`` setting (None: cpu) as a ``torch.device``; ValueError naming the setting
    when it is not a device or its backend is not available in this torch build."""
    try:
        device = torch.device(name or "cpu")
    except RuntimeError as e:
        raise ValueError(f"device={name}: not a torch device ({e})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name}: CUDA is not available (torch {torch.__version__}); use device=cpu")
    return device
