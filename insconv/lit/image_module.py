"""LightningModule of the 2D network: :class:`insconv.image.ImageSegNet` (or its sparse form on the
pixels each frame brings new) trained with per-pixel (class-balanced) cross-entropy on labelled
frames (:class:`insconv.data.train.frames.FrameBatch`); training mIoU of the augmented crops,
validation mIoU / mAcc / oAcc and per-class IoU of whole frames (of their new pixels for the
sparse form). Constructor arguments are plain primitives, as for
:class:`insconv.lit.module.InsConvLitModule`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import torch
from lightning.pytorch import LightningModule
from torch import Tensor
from torchmetrics import MeanMetric

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES
from insconv.data.train.frames import FrameBatch
from insconv.image.sparse_network import IMAGE_NETWORKS
from insconv.lit.common import configure_optimizers, finite, plain_spec, resolve_class_names, semantic_log
from insconv.losses.semantic import balanced_class_weights, semantic_loss
from insconv.metrics import SemanticMetrics

log = logging.getLogger(__name__)

IMAGE_LOSS_KEYS = ("class_balance", "class_weights")


class ImageSegLitModule(LightningModule):
    """Training / validation of :class:`ImageSegNet` on :class:`FrameBatch` batches.

    Args:
        in_channels, num_classes, width, depth: the network (see ImageSegNet).
        network: ``dense`` (:class:`ImageSegNet`, whole frames) or ``sparse``
            (:class:`~insconv.image.sparse_network.SparsePixelNet`, SCN's sparse form: trained and
            evaluated on the pixels each frame brings new, ``FrameBatch.mask``, from ``data.pixel_masks``).
        loss: ``class_balance`` (CE weights ``(median_f / f_c)^p`` from the training frames'
            pixel counts, 0: none) and / or fixed ``class_weights`` [C].
        optimizer, scheduler: specs as for :class:`insconv.lit.module.InsConvLitModule`.
        class_names, ignore_index: per-class metric names; the label metrics skip.
    """

    def __init__(
        self,
        in_channels: int = 3,
        num_classes: int = NUM_CLASSES,
        width: int = 16,
        depth: int = 4,
        loss: dict | None = None,
        optimizer: dict | None = None,
        scheduler: dict | None = None,
        class_names: Sequence[str] | None = None,
        ignore_index: int = IGNORE_INDEX,
        network: str = "dense",
    ) -> None:
        super().__init__()
        if network not in IMAGE_NETWORKS:
            raise ValueError(f"network: one of {sorted(IMAGE_NETWORKS)}, got {network!r}")
        loss = {k: v for k, v in (plain_spec(loss, "loss") or {}).items() if k != "_target_"}
        unknown = sorted(set(loss) - set(IMAGE_LOSS_KEYS))
        if unknown:
            raise ValueError(f"loss: the 2D network takes {list(IMAGE_LOSS_KEYS)}, got {unknown} (use loss=image)")
        self.save_hyperparameters(
            {"in_channels": int(in_channels), "num_classes": int(num_classes), "width": int(width),
             "depth": int(depth), "loss": loss, "optimizer": plain_spec(optimizer, "optimizer"),
             "scheduler": plain_spec(scheduler, "scheduler"),
             "class_names": resolve_class_names(class_names, num_classes),
             "ignore_index": int(ignore_index), "network": network}  # fmt: skip
        )
        self.net = IMAGE_NETWORKS[network](int(in_channels), int(num_classes), int(width), int(depth))
        self.class_balance = float(loss.get("class_balance", 0.0))
        weights = loss.get("class_weights")
        self.register_buffer("class_weights", None if weights is None else torch.tensor(weights, dtype=torch.float32),
                             persistent=False)  # fmt: skip
        self.train_metrics = SemanticMetrics(num_classes, ignore_index)
        self.val_metrics = SemanticMetrics(num_classes, ignore_index)
        self.val_loss = MeanMetric()

    def setup(self, stage: str) -> None:
        """Class-balanced weights from the data module's training pixel counts (once, at fit)."""
        if stage != "fit" or self.class_balance <= 0 or self.class_weights is not None:
            return
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is not None and hasattr(dm, "class_counts"):
            w = balanced_class_weights(dm.class_counts(self.hparams.num_classes), self.class_balance)
            self.class_weights = torch.tensor(w, dtype=torch.float32, device=self.device)
            log.info("class-balanced cross-entropy (power %.2f): weights %s", self.class_balance,
                     " ".join(f"{v:.2f}" for v in w))  # fmt: skip

    def forward(self, batch: FrameBatch) -> tuple[Tensor, Tensor]:
        """(logits float [P, num_classes], labels int64 [P]) of the pixels the network serves: every
        pixel of the batch (dense), the masked ones (sparse)."""
        if self.hparams.network == "dense":
            logits = self.net(batch.image)
            return logits.permute(0, 2, 3, 1).reshape(-1, logits.shape[1]), batch.semantic.reshape(-1)
        if batch.mask is None:
            raise ValueError("network: sparse is trained on the pixels each frame brings new: set data.pixel_masks")
        return self.net.image_logits(batch.image, batch.mask), batch.semantic[batch.mask]

    def _loss(self, logits: Tensor, target: Tensor) -> Tensor:
        return semantic_loss(logits, target, self.class_weights, self.hparams.ignore_index)

    def training_step(self, batch: FrameBatch, batch_idx: int) -> Tensor | None:
        if batch.mask is not None and not bool(batch.mask.any()):
            return None  # no new pixels in any crop: nothing to learn from
        logits, target = self(batch)
        loss = self._loss(logits, target)
        self.train_metrics.update(logits.detach().argmax(1), target)
        self.log("train/semantic", loss, on_step=True, on_epoch=True, batch_size=len(batch))
        return loss

    def on_train_epoch_end(self) -> None:
        s = self.train_metrics.compute()
        self.log("train/miou", finite(s["miou"]), sync_dist=True, prog_bar=True)
        self.log("train/oacc", finite(s["oacc"]), sync_dist=True)
        self.train_metrics.reset()

    def validation_step(self, batch: FrameBatch, batch_idx: int) -> None:
        if batch.mask is not None and not bool(batch.mask.any()):
            return
        logits, target = self(batch)
        self.val_loss.update(self._loss(logits, target), weight=len(batch))
        self.val_metrics.update(logits.argmax(1), target)

    def on_validation_epoch_end(self) -> None:
        out = semantic_log(self.val_metrics.compute(), "val", self.hparams.class_names)
        out["val/semantic"] = float(self.val_loss.compute())
        self.val_metrics.reset()
        self.val_loss.reset()
        for k, v in out.items():
            self.log(k, torch.tensor(v, dtype=torch.float32, device=self.device), sync_dist=True,
                     prog_bar=k in ("val/miou", "val/semantic"))  # fmt: skip

    def configure_optimizers(self) -> Any:
        return configure_optimizers(self, self.hparams.optimizer, self.hparams.scheduler)
