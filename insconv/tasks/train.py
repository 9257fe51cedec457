"""Training task: ``train(cfg) -> float`` (the optimised metric), behind train.py.

Composes nothing itself: the config (``conf/train.yaml``) arrives resolved by Hydra (or by
``hydra.compose`` in tests). Seeds everything (workers included), builds data module, model,
callbacks, loggers and trainer from their ``_target_`` specs, fits (resuming from
``ckpt_path``: ``last`` or a path), validates the best checkpoint, writes ``train.json``
into the run directory and returns ``cfg.optimized_metric``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.strategies.launchers.multiprocessing import _MultiProcessingLauncher
from omegaconf import DictConfig

from insconv.json_io import write_json
from insconv.lit.callbacks import TorchThreads
from insconv.tasks._hydra import instantiate_group, output_dir, to_primitive

log = logging.getLogger(__name__)


def build_data_and_model(cfg: DictConfig) -> tuple[Any, Any]:
    """(datamodule, LightningModule) from the config."""
    datamodule = instantiate(cfg.data)
    in_channels = cfg.model.get("in_channels")
    if in_channels is None:
        in_channels = datamodule.in_channels
    elif int(in_channels) != datamodule.in_channels:
        raise ValueError(
            f"model.in_channels={in_channels} but data.features {list(cfg.data.features)} give "
            f"{datamodule.in_channels} channels (leave model.in_channels null)"
        )
    image2d = getattr(datamodule, "image2d", None)  # the 3D input's 2D network, recorded in the checkpoint
    extra = {} if image2d is None else {"image2d": image2d.record()}
    return datamodule, instantiate(cfg.model, in_channels=int(in_channels), loss=to_primitive(cfg.get("loss")),
                                   **extra)  # fmt: skip


def build(cfg: DictConfig) -> tuple[Any, Any, Any]:
    """(datamodule, LightningModule, Trainer) from the config."""
    datamodule, model = build_data_and_model(cfg)
    callbacks = instantiate_group(cfg.get("callbacks"), "callbacks")
    callbacks.append(TorchThreads(cfg.get("threads")))
    loggers = instantiate_group(cfg.get("logger"), "logger")
    if not loggers:
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, _convert_="all")
    for lg in trainer.loggers:
        lg.log_hyperparams({k: to_primitive(cfg.get(k)) for k in ("data", "loss", "trainer", "seed", "tags")})
    return datamodule, model, trainer


def train(cfg: DictConfig) -> float:
    """Fit, validate the best checkpoint, return ``cfg.optimized_metric`` (float)."""
    t0 = time.perf_counter()
    if cfg.get("seed") is not None:
        L.seed_everything(int(cfg.seed), workers=True)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    datamodule, model, trainer = build(cfg)
    metrics: dict[str, float] = {}
    if cfg.get("train", True):
        trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
        metrics.update({k: float(v) for k, v in trainer.callback_metrics.items()})
    ckpt = trainer.checkpoint_callback if isinstance(trainer.checkpoint_callback, ModelCheckpoint) else None
    best = ckpt.best_model_path if ckpt is not None else ""
    if cfg.get("validate_best", True) and best and not trainer.fast_dev_run:
        log.info("validating the best checkpoint %s", best)
        validator = trainer
        if isinstance(getattr(trainer.strategy, "launcher", None), _MultiProcessingLauncher):
            # After a ddp_spawn fit, validating with this process's module scored the best checkpoint
            # far below the fit and eval.py (12.7 and 14.7 % against 19.5 and 20.7 %, two runs of 80-160
            # epochs, 2026-12-22; short runs agree), and new spawned processes' loggers rewrite the
            # fit's files: a fresh module and data module on one device, as eval.py, agree with both
            datamodule, model = build_data_and_model(cfg)
            validator = L.Trainer(accelerator=trainer.accelerator, devices=1, logger=False, enable_progress_bar=False,
                                  enable_model_summary=False, callbacks=[TorchThreads(cfg.get("threads"))])  # fmt: skip
        validator.validate(model, datamodule=datamodule, ckpt_path=best, verbose=False)
        metrics.update({k: float(v) for k, v in validator.callback_metrics.items()})
    name = cfg.get("optimized_metric")
    if name and name not in metrics:
        raise ValueError(f"optimized_metric {name!r} was not logged; have {sorted(metrics)}")
    value = float(metrics[name]) if name else float("nan")
    last = ckpt.last_model_path if ckpt is not None else ""
    if ckpt is not None and not last and ckpt.dirpath and (Path(ckpt.dirpath) / "last.ckpt").is_file():
        last = str(Path(ckpt.dirpath) / "last.ckpt")  # ddp_spawn: the path was set in a worker
    epochs, step = trainer.current_epoch, trainer.global_step
    if last and Path(last).is_file():  # the loop state of spawned workers lives only in the checkpoint
        state = torch.load(last, map_location="cpu", weights_only=True, mmap=True)
        epochs, step = int(state["epoch"]) + 1, int(state["global_step"])
    if trainer.is_global_zero:
        write_json(output_dir(cfg) / "train.json", {
            "optimized_metric": name, "value": value, "metrics": metrics, "best_checkpoint": best,
            "last_checkpoint": last, "epochs": epochs, "global_step": step,
            "seconds": time.perf_counter() - t0,
        })  # fmt: skip
    log.info("%s = %.4f (%.0f s)", name, value, time.perf_counter() - t0)
    return value
