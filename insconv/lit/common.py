"""What every LightningModule of the project shares: plain config specs, class names, the
optimizer / schedule from their specs, and the per-class semantic log."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from hydra.utils import instantiate
from lightning.pytorch import LightningModule
from torch import Tensor

from insconv.data.labels import NUM_CLASSES, SCANNET20_CLASSES

DEFAULT_OPTIMIZER = {"_target_": "torch.optim.AdamW", "lr": 1e-3, "weight_decay": 1e-4}


def plain_spec(d: dict | None, what: str) -> dict | None:
    """A copy of a config spec that must arrive as a plain dict (``_convert_: all``)."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise ValueError(f"{what}: expected a plain dict (use _convert_: all), got {type(d).__name__}")
    return dict(d)


def resolve_class_names(class_names: Sequence[str] | None, num_classes: int) -> list[str]:
    """The given names (one per class), else ScanNet-20's, else ``"0" .. "C-1"``."""
    if class_names is None:
        class_names = list(SCANNET20_CLASSES[:num_classes]) if num_classes <= NUM_CLASSES else None
    names = [str(c) for c in class_names] if class_names is not None else [str(i) for i in range(num_classes)]
    if len(names) != num_classes:
        raise ValueError(f"class_names: {len(names)} names for {num_classes} classes")
    return names


def finite(x: Tensor | float) -> float:
    """NaN (no labelled voxel) becomes 0 so monitors and loggers always see a number."""
    v = float(x)
    return 0.0 if math.isnan(v) else v


def semantic_log(scores: dict[str, Tensor], prefix: str, class_names: Sequence[str] | None = None) -> dict[str, float]:
    """``<prefix>/miou``, ``/macc``, ``/oacc`` of :func:`insconv.metrics.semantic.scores_from_confusion`
    scores (``prefix`` e.g. ``val`` or ``val/...`` + suffix handled by the caller), plus
    ``<stem>_iou/<class>`` and ``<stem>_acc/<class>`` for defined classes when ``class_names``."""
    out = {f"{prefix}/{k}": finite(scores[k]) for k in ("miou", "macc", "oacc")}
    if class_names is not None:
        stem = prefix.split("/")[0]
        for c, name in enumerate(class_names):
            for key in ("iou", "acc"):
                if not math.isnan(float(scores[key][c])):
                    out[f"{stem}_{key}/{name.replace(' ', '_')}"] = float(scores[key][c])
    return out


def configure_optimizers(module: LightningModule, optimizer: dict | None, scheduler: dict | None) -> Any:
    """The optimizer of ``optimizer`` (spec with ``_target_``; no weight decay on 1-D parameters)
    and, when ``scheduler`` is given, its schedule (a function of ``(optimizer, total_steps, ...)``
    stepped per ``interval``: step | epoch), in Lightning's return format."""
    spec = dict(optimizer or DEFAULT_OPTIMIZER)
    wd = float(spec.pop("weight_decay", 0.0))
    decay = [p for p in module.parameters() if p.requires_grad and p.dim() > 1]
    no_decay = [p for p in module.parameters() if p.requires_grad and p.dim() <= 1]
    groups = [{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}]
    opt = instantiate(spec, params=groups, _convert_="all")
    if not scheduler:
        return opt
    sched = dict(scheduler)
    interval = sched.pop("interval", "step")
    if interval not in ("step", "epoch"):
        raise ValueError(f"scheduler: field 'interval' must be step|epoch, got {interval!r}")
    trainer = module.trainer
    total = int(trainer.estimated_stepping_batches) if interval == "step" else int(trainer.max_epochs)
    schedule = instantiate(sched, optimizer=opt, total_steps=max(1, total), _convert_="all")
    return {"optimizer": opt, "lr_scheduler": {"scheduler": schedule, "interval": interval}}
