"""Training losses: semantic CE, discriminative, uncertainty BCE, temporal consistency (Eq. 9)."""

from insconv.losses.consistency import ConsistencyLoss, consistency_loss
from insconv.losses.discriminative import (
    DiscriminativeLoss,
    DiscriminativeTerms,
    discriminative_loss,
)
from insconv.losses.semantic import SemanticLoss, balanced_class_weights, semantic_loss
from insconv.losses.total import InsConvLoss, LossTargets
from insconv.losses.uncertainty import (
    UncertaintyLoss,
    UncertaintyTargets,
    uncertainty_loss,
    uncertainty_targets,
)

__all__ = [
    "ConsistencyLoss",
    "DiscriminativeLoss",
    "DiscriminativeTerms",
    "InsConvLoss",
    "LossTargets",
    "SemanticLoss",
    "UncertaintyLoss",
    "UncertaintyTargets",
    "balanced_class_weights",
    "consistency_loss",
    "discriminative_loss",
    "semantic_loss",
    "uncertainty_loss",
    "uncertainty_targets",
]
