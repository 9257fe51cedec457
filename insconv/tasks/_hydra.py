"""Helpers shared by the task functions: instantiate callback / logger groups, resolve paths."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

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
