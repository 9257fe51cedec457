"""INS-Conv segmentation network: UNet backbone + semantic / embedding / uncertainty heads."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from insconv.models.unet import SparseUNet
from insconv.sparse import SparseTensor


@dataclass
class SegmentationOutput:
    """Per-site outputs, rows aligned with the input tensor's (sorted) sites.

    logits [N, num_classes]; embedding [N, embed_dim]; uncertainty [N] (logit);
    features [N, m] (last-layer backbone features); coords int32 [N, 4].
    """

    logits: Tensor
    embedding: Tensor
    uncertainty: Tensor
    features: Tensor
    coords: Tensor


class Heads(nn.Module):
    """Per-site linear heads on backbone features ``[N, m]``."""

    def __init__(self, in_channels: int, num_classes: int, embed_dim: int) -> None:
        super().__init__()
        self.semantic = nn.Linear(in_channels, num_classes)
        self.embedding = nn.Linear(in_channels, embed_dim)
        self.uncertainty = nn.Linear(in_channels, 1)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.semantic(features), self.embedding(features), self.uncertainty(features).squeeze(1)


NET_CONFIG_KEYS = ("in_channels", "m", "levels", "reps", "num_classes", "embed_dim")
"""The constructor arguments of :class:`InsConvNet` (its ``config``, what checkpoints and
artifacts store)."""


class InsConvNet(nn.Module):
    """The trainable network; all constructor arguments are plain ints (checkpoint-friendly)."""

    def __init__(
        self,
        in_channels: int = 3,
        m: int = 32,
        levels: int = 7,
        reps: int = 2,
        num_classes: int = 20,
        embed_dim: int = 8,
    ) -> None:
        super().__init__()
        self.config = dict(zip(NET_CONFIG_KEYS, (in_channels, m, levels, reps, num_classes, embed_dim), strict=True))
        self.backbone = SparseUNet(in_channels, m, levels, reps)
        self.heads = Heads(m, num_classes, embed_dim)

    def forward(self, x: SparseTensor) -> SegmentationOutput:
        feats = self.backbone(x)
        logits, emb, unc = self.heads(feats.feats)
        return SegmentationOutput(logits, emb, unc, feats.feats, feats.coords)
