"""The INS-Conv training objective: weighted sum of the four terms, every term reported.

Input contract (rows of every tensor aligned, scenes concatenated, never padded):

network output -- any object with attributes, or a mapping with keys,
    ``logits`` float [N, C], ``embedding`` float [N, D], ``uncertainty`` float [N] logits
    (e.g. :class:`insconv.models.segmentation.SegmentationOutput`; ``uncertainty`` may be
    None when ``uncertainty_weight == 0``).
targets -- :class:`LossTargets` (or a mapping with the same keys):
    ``batch`` int64 [N] scene index; ``semantic`` int64 [N] (0..C-1, ignore -100);
    ``instance`` int64 [N] (0 = none, > 0 unique within a scene); ``corr`` int64 [N] or
    None: for a voxel of a *partial* scene, the row (in this batch) of the voxel at the same
    coordinate in its group's complete scene; -1 for voxels of complete scenes and for
    partial voxels without a match. ``corr=None`` means every scene is complete
    (uncertainty and consistency are then 0).

Which term sees which voxels: semantic and discriminative -- every scene (complete and
partial) with its own labels; uncertainty -- partial voxels with a match; consistency --
partial voxels whose match belongs to a thing instance of the complete scene.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from insconv.losses._common import IGNORE_INDEX, STUFF_CLASSES, check_corr, zero_like_graph
from insconv.losses.consistency import consistency_loss
from insconv.losses.discriminative import discriminative_loss
from insconv.losses.semantic import balanced_class_weights, semantic_loss
from insconv.losses.uncertainty import uncertainty_loss


@dataclass
class LossTargets:
    """Per-voxel batch targets (see the module docstring for the contract)."""

    batch: Tensor
    semantic: Tensor
    instance: Tensor
    corr: Tensor | None = None


def _field(obj: Any, name: str, required: bool = True) -> Any:
    if isinstance(obj, Mapping):
        if name in obj:
            return obj[name]
    elif hasattr(obj, name):
        return getattr(obj, name)
    if required:
        raise ValueError(f"{name}: missing from {type(obj).__name__}")
    return None


class InsConvLoss(nn.Module):
    """total = w_sem * CE + w_disc * discriminative + w_unc * uncertainty BCE + w_con * Eq. 9.

    All constructor arguments are plain numbers / sequences (safe as hparams). A term whose
    weight is 0 is still computed (without gradient) for logging.

    Args:
        semantic_weight, discriminative_weight, uncertainty_weight, consistency_weight: term weights.
        delta_v, delta_d: discriminative pull / push margins; pull_weight, push_weight,
            reg_weight: weights inside the discriminative loss.
        consistency_delta_v: Eq. 9 margin (0.1 in the paper).
        uncertainty_threshold: embedding distance above which a partial voxel is uncertain (0.8).
        uncertainty_pos_weight: optional BCE positive weight.
        class_weights: optional [C] cross-entropy class weights.
        class_balance: when > 0 and no ``class_weights`` are given, the weights are
            :func:`~insconv.losses.semantic.balanced_class_weights` of the training voxel
            counts with this power, set by :meth:`set_class_counts` (the Lightning module does
            this from the data module at setup).
        detach_complete: detach the complete-scene instance means in Eq. 9 (see
            :func:`insconv.losses.consistency.consistency_loss`).
    """

    def __init__(
        self,
        semantic_weight: float = 1.0,
        discriminative_weight: float = 1.0,
        uncertainty_weight: float = 1.0,
        consistency_weight: float = 1.0,
        delta_v: float = 0.1,
        delta_d: float = 1.5,
        pull_weight: float = 1.0,
        push_weight: float = 1.0,
        reg_weight: float = 0.001,
        consistency_delta_v: float = 0.1,
        uncertainty_threshold: float = 0.8,
        uncertainty_pos_weight: float | None = None,
        class_weights: Sequence[float] | None = None,
        class_balance: float = 0.0,
        detach_complete: bool = False,
        stuff_classes: Sequence[int] = STUFF_CLASSES,
        ignore_index: int = IGNORE_INDEX,
    ) -> None:
        super().__init__()
        self.weights = {
            "semantic": float(semantic_weight),
            "discriminative": float(discriminative_weight),
            "uncertainty": float(uncertainty_weight),
            "consistency": float(consistency_weight),
        }
        for k, w in self.weights.items():
            if not w >= 0.0:
                raise ValueError(f"{k}_weight: must be >= 0, got {w}")
        self.delta_v, self.delta_d = float(delta_v), float(delta_d)
        self.pull_weight, self.push_weight = float(pull_weight), float(push_weight)
        self.reg_weight = float(reg_weight)
        self.consistency_delta_v = float(consistency_delta_v)
        self.uncertainty_threshold = float(uncertainty_threshold)
        self.uncertainty_pos_weight = None if uncertainty_pos_weight is None else float(uncertainty_pos_weight)
        self.detach_complete = bool(detach_complete)
        self.stuff_classes = tuple(int(c) for c in stuff_classes)
        self.ignore_index = int(ignore_index)
        if not float(class_balance) >= 0.0:
            raise ValueError(f"class_balance: must be >= 0, got {class_balance}")
        self.class_balance = float(class_balance) if class_weights is None else 0.0
        w = None if class_weights is None else torch.as_tensor(list(class_weights), dtype=torch.float32)
        self.register_buffer("class_weights", w, persistent=False)

    def set_class_counts(self, counts: Sequence[int]) -> list[float] | None:
        """Balance the cross-entropy by training voxel counts ``[C]`` (no-op unless
        ``class_balance > 0``); returns the weights set, or None."""
        if self.class_balance <= 0.0:
            return None
        w = balanced_class_weights(counts, self.class_balance)
        self.class_weights = torch.tensor(w, dtype=torch.float32)  # a buffer: moves with the module
        return w

    def forward(self, output: Any, targets: LossTargets | Mapping) -> tuple[Tensor, dict[str, Tensor]]:
        """Returns (total scalar with graph, dict of detached scalars).

        Dict keys: total, semantic, discriminative, disc_pull, disc_push, disc_reg,
        uncertainty, consistency (unweighted terms), uncertainty_pos_rate (fraction of
        positive labels among the labelled partial voxels; 0 when none), uncertainty_voxels.
        """
        logits = _field(output, "logits")
        emb = _field(output, "embedding")
        unc = _field(output, "uncertainty", required=False)
        batch = _field(targets, "batch")
        semantic = _field(targets, "semantic")
        instance = _field(targets, "instance")
        corr = _field(targets, "corr", required=False)
        if unc is None and self.weights["uncertainty"] > 0:
            raise ValueError("uncertainty: missing from the network output but uncertainty_weight > 0")
        if corr is not None:
            check_corr(corr, batch)

        terms: dict[str, Tensor] = {}
        total = zero_like_graph(logits, emb)

        def run(name: str, fn):
            with torch.set_grad_enabled(torch.is_grad_enabled() and self.weights[name] > 0):
                return fn()

        sem = run("semantic", lambda: semantic_loss(logits, semantic, self.class_weights, self.ignore_index))
        terms["semantic"] = sem
        disc = run("discriminative", lambda: discriminative_loss(
            emb, instance, batch, semantic, self.delta_v, self.delta_d, self.pull_weight,
            self.push_weight, self.reg_weight, self.stuff_classes, self.ignore_index,
        ))
        terms["discriminative"] = disc.total
        terms["disc_pull"], terms["disc_push"], terms["disc_reg"] = disc.pull, disc.push, disc.reg

        zero = logits.new_zeros(())
        if corr is not None and unc is not None:
            rows = torch.nonzero(corr >= 0).squeeze(1)
            unc_loss, unc_t = run("uncertainty", lambda: uncertainty_loss(
                unc[rows], logits[rows], emb[rows], logits, emb, corr[rows],
                self.uncertainty_threshold, self.uncertainty_pos_weight,
            ))
            n_valid = unc_t.valid.sum()
            terms["uncertainty"] = unc_loss
            terms["uncertainty_pos_rate"] = unc_t.target.sum() / n_valid.clamp_min(1)
            terms["uncertainty_voxels"] = n_valid.to(logits.dtype)
        else:
            terms["uncertainty"] = zero
            terms["uncertainty_pos_rate"] = zero
            terms["uncertainty_voxels"] = zero
        if corr is not None:
            terms["consistency"] = run("consistency", lambda: consistency_loss(
                emb, instance, batch, corr, semantic, self.consistency_delta_v,
                self.detach_complete, self.stuff_classes, self.ignore_index,
            ))
        else:
            terms["consistency"] = zero

        for name, w in self.weights.items():
            if w > 0:
                total = total + w * terms[name]
        out = {"total": total.detach()}
        out.update({k: v.detach() for k, v in terms.items()})
        return total, out
