"""LightningModule: InsConvNet + InsConvLoss, AdamW/Adam with a per-step schedule; training
mIoU of the complete members as trained (augmented crops); validation mIoU / mAcc per class,
instance AP / AP@50 / AP@25 of the online clustering, loss terms and uncertainty AUROC.

Every constructor argument is a plain number, string, list or dict (specs with ``_target_``
for the loss, optimizer and scheduler), so ``save_hyperparameters`` stores primitives and
``load_from_checkpoint(..., weights_only=True)`` works.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from typing import Any

import torch
import torch.distributed as dist
from hydra.utils import instantiate
from lightning.pytorch import LightningModule
from torch import Tensor
from torchmetrics import MeanMetric, SumMetric
from torchmetrics.classification import BinaryAUROC

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES, THING_CLASSES
from insconv.data.train.collate import GroupBatch
from insconv.lit.common import configure_optimizers, finite, plain_spec, resolve_class_names, semantic_log
from insconv.losses import InsConvLoss, LossTargets, uncertainty_targets
from insconv.metrics import InstanceAPEvaluator, SemanticMetrics
from insconv.models import InsConvNet, SegmentationOutput, average_running_statistics, recalibrate_batchnorm
from insconv.online.clustering import InstanceClusterer
from insconv.sparse import data_parallel_world

log = logging.getLogger(__name__)

LOGGED_TERMS = ("total", "semantic", "discriminative", "disc_pull", "disc_push", "disc_reg",
                "uncertainty", "consistency", "uncertainty_pos_rate")  # fmt: skip
PROGRESS_BAR_METRICS = ("val/miou", "val/ap50", "val/semantic")


class InsConvLitModule(LightningModule):
    """Training / validation of :class:`InsConvNet` on :class:`GroupBatch` batches.

    Args:
        in_channels, m, levels, reps, num_classes, embed_dim: the network (see InsConvNet).
        loss: InsConvLoss keyword arguments, optionally with ``_target_``.
        optimizer: spec with ``_target_`` (torch.optim class) and its arguments; weight decay
            is not applied to 1-D parameters (norms, biases).
        scheduler: None or spec with ``_target_`` (a function of ``(optimizer, total_steps,
            ...)``, see :mod:`insconv.lit.schedules`) and ``interval`` (step | epoch).
        class_names: names for per-class metrics (default ScanNet-20).
        ignore_index: label ignored by metrics.
        clustering: :class:`InstanceClusterer` keyword arguments of the validation instance
            metrics (as ``eval.py`` clusters); min_region_size: smallest evaluated instance, voxels.
        bn_recalibration: before each validation of a fit, BatchNorm running statistics are
            recomputed (equal-weight average) from the last this-many training batches of the
            epoch with the current weights, so validation and checkpoints use statistics of
            the final weights rather than an EMA over the last few groups (0 = off).
        image2d: with the ``image2d`` input, the record of the 2D network that made its image
            features (:meth:`insconv.image.scene_features.ImageFeatures.record`); kept in the
            checkpoint for export and the online pipeline, unused in training.
    """

    def __init__(
        self,
        in_channels: int = 3,
        m: int = 16,
        levels: int = 5,
        reps: int = 1,
        num_classes: int = NUM_CLASSES,
        embed_dim: int = 8,
        loss: dict | None = None,
        optimizer: dict | None = None,
        scheduler: dict | None = None,
        class_names: Sequence[str] | None = None,
        ignore_index: int = IGNORE_INDEX,
        clustering: dict | None = None,
        min_region_size: int = 10,
        bn_recalibration: int = 32,
        image2d: dict | None = None,
    ) -> None:
        super().__init__()
        loss, optimizer = plain_spec(loss, "loss"), plain_spec(optimizer, "optimizer")
        scheduler = plain_spec(scheduler, "scheduler")
        class_names = resolve_class_names(class_names, num_classes)
        self.save_hyperparameters(
            {"in_channels": int(in_channels), "m": int(m), "levels": int(levels), "reps": int(reps),
             "num_classes": int(num_classes), "embed_dim": int(embed_dim), "loss": loss,
             "optimizer": optimizer, "scheduler": scheduler, "class_names": class_names,
             "ignore_index": int(ignore_index), "clustering": plain_spec(clustering, "clustering"),
             "min_region_size": int(min_region_size), "bn_recalibration": int(bn_recalibration),
             "image2d": None if image2d is None else dict(image2d)}  # fmt: skip
        )
        self.net = InsConvNet(int(in_channels), int(m), int(levels), int(reps), int(num_classes), int(embed_dim))
        self.criterion = self._build_loss(loss)
        self.class_names = class_names
        self.val_terms = torch.nn.ModuleDict({k: MeanMetric() for k in LOGGED_TERMS})
        if bn_recalibration < 0:
            raise ValueError(f"bn_recalibration: must be >= 0, got {bn_recalibration}")
        self._recent: deque[GroupBatch] = deque(maxlen=max(1, int(bn_recalibration)))
        self.train_complete = SemanticMetrics(num_classes, ignore_index)
        self.val_complete = SemanticMetrics(num_classes, ignore_index)
        self.val_partial = SemanticMetrics(num_classes, ignore_index)
        self.val_auroc = BinaryAUROC(thresholds=200)
        self.val_unc_pos = SumMetric()
        self.val_unc_count = SumMetric()
        spec = {k: v for k, v in (clustering or {}).items() if k != "_target_"}
        self.clusterer = InstanceClusterer(**spec)
        things = [c for c in THING_CLASSES if c < num_classes]
        self.val_instances = (InstanceAPEvaluator(things, int(min_region_size), class_names=class_names)
                              if things else None)  # fmt: skip

    @staticmethod
    def _build_loss(spec: dict | None) -> InsConvLoss:
        spec = dict(spec or {})
        if "_target_" in spec:
            return instantiate(spec, _convert_="all")
        return InsConvLoss(**spec)

    def setup(self, stage: str) -> None:
        """Class-balanced cross-entropy (``loss.class_balance > 0``): weights from the training
        split's voxel counts, which the data module provides."""
        if stage != "fit" or self.criterion.class_balance <= 0 or self.criterion.class_weights is not None:
            return  # validation / test use the loss only for logging; weights are set once
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is not None and hasattr(dm, "class_counts"):
            w = self.criterion.set_class_counts(dm.class_counts(self.hparams.num_classes))
            log.info("class-balanced cross-entropy (power %.2f): weights %s", self.criterion.class_balance,
                     " ".join(f"{v:.2f}" for v in w))  # fmt: skip

    # ------------------------------------------------------------------ forward / losses
    def forward(self, batch: GroupBatch) -> SegmentationOutput:
        return self.net(batch.sparse())

    @staticmethod
    def targets(batch: GroupBatch) -> LossTargets:
        return LossTargets(batch.batch, batch.semantic, batch.instance, batch.corr)

    def on_train_epoch_start(self) -> None:
        self._recent.clear()  # this epoch's batches only, so a run resumed at an epoch start agrees

    def training_step(self, batch: GroupBatch, batch_idx: int) -> Tensor:
        if self.hparams.bn_recalibration:
            self._recent.append(batch)
        out = self(batch)
        loss, terms = self.criterion(out, self.targets(batch))
        # keep every head in the graph when its term has weight 0 (DDP needs a gradient for
        # every parameter); adds exactly zero
        loss = loss + 0.0 * (out.uncertainty.sum() + out.embedding.sum() + out.logits.sum())
        complete = batch.row_complete
        self.train_complete.update(out.logits.detach()[complete].argmax(1), batch.semantic[complete])
        logged = {f"train/{k}": terms[k] for k in LOGGED_TERMS}
        self.log_dict(logged, on_step=True, on_epoch=True, batch_size=batch.num_groups)
        self.log("train/voxels", float(batch.coords.shape[0]), on_step=True, on_epoch=False,
                 batch_size=batch.num_groups)  # fmt: skip
        return loss

    def on_train_epoch_end(self) -> None:
        s = self.train_complete.compute()
        self.log("train/miou", finite(s["miou"]), sync_dist=True, prog_bar=True)
        self.log("train/oacc", finite(s["oacc"]), sync_dist=True)
        self.train_complete.reset()

    def on_validation_epoch_start(self) -> None:
        if self.trainer.state.fn == "fit" and not self.trainer.sanity_checking:
            recalibrate_batchnorm(self.net, [b.sparse() for b in self._recent])
            average_running_statistics(self.net)  # every process validates with the same statistics

    # ------------------------------------------------------------------ validation
    def validation_step(self, batch: GroupBatch, batch_idx: int) -> None:
        out = self(batch)
        _, terms = self.criterion(out, self.targets(batch))
        for k in LOGGED_TERMS:
            self.val_terms[k].update(terms[k], weight=batch.num_groups)
        complete = batch.row_complete
        pred = out.logits.argmax(1)
        self.val_complete.update(pred[complete], batch.semantic[complete])
        self.val_partial.update(pred[~complete], batch.semantic[~complete])
        if self.val_instances is not None:
            self._add_instances(batch, out)
        rows = torch.nonzero(batch.corr >= 0).squeeze(1)
        if rows.numel():
            t = uncertainty_targets(out.logits[rows], out.embedding[rows], out.logits, out.embedding,
                                    batch.corr[rows], self.criterion.uncertainty_threshold)  # fmt: skip
            target = t.target.long()
            self.val_auroc.update(torch.sigmoid(out.uncertainty[rows]), target)
            self.val_unc_pos.update(target.sum().float())
            self.val_unc_count.update(torch.tensor(float(rows.numel()), device=target.device))

    @torch.no_grad()
    def _add_instances(self, batch: GroupBatch, out: SegmentationOutput) -> None:
        """Cluster each complete member as the online pipeline does; add it to the AP evaluator."""
        offsets = batch.offsets.tolist()
        for b in torch.nonzero(batch.member_complete).squeeze(1).tolist():
            rows = slice(offsets[b], offsets[b + 1])
            clusters = self.clusterer(out.coords[rows].cpu(), torch.softmax(out.logits[rows].float(), 1).cpu(),
                                      out.embedding[rows].float().cpu())  # fmt: skip
            self.val_instances.add_clusters(batch.semantic[rows].cpu(), batch.instance[rows].cpu(), clusters)

    def _gather_instances(self) -> None:
        """With several processes, every one gets the scenes of all (AP is not a mean over them)."""
        world = data_parallel_world()
        if self.val_instances is None or world == 1:
            return
        parts: list = [None] * world
        dist.all_gather_object(parts, self.val_instances.summaries())
        self.val_instances.reset()
        for p in parts:
            self.val_instances.add_summaries(p)

    def on_validation_epoch_end(self) -> None:
        log: dict[str, Tensor | float] = {}
        self._gather_instances()
        if self.val_instances is not None and len(self.val_instances):
            ap = self.val_instances.compute()
            log.update({f"val/{k}": finite(torch.tensor(ap[k])) for k in ("ap", "ap50", "ap25")})
            self.val_instances.reset()
        for k in LOGGED_TERMS:
            log[f"val/{k}"] = self.val_terms[k].compute()
            self.val_terms[k].reset()
        log.update(semantic_log(self.val_complete.compute(), "val", self.class_names))
        log.update({f"{k}_partial": v for k, v in semantic_log(self.val_partial.compute(), "val").items()})
        self.val_complete.reset()
        self.val_partial.reset()
        pos, count = float(self.val_unc_pos.compute()), float(self.val_unc_count.compute())
        if 0 < pos < count:  # AUROC is defined only with both classes present
            log["val/unc_auroc"] = self.val_auroc.compute()
        log["val/unc_pos_rate"] = pos / count if count > 0 else 0.0
        self.val_auroc.reset()
        self.val_unc_pos.reset()
        self.val_unc_count.reset()
        for k, v in log.items():
            self.log(k, torch.as_tensor(v, dtype=torch.float32, device=self.device), sync_dist=True,
                     prog_bar=k in PROGRESS_BAR_METRICS)  # fmt: skip

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self) -> Any:
        return configure_optimizers(self, self.hparams.optimizer, self.hparams.scheduler)
