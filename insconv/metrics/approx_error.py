"""Approximation error of incremental inference against a full forward on the same sites.

Rows of the two tensors must be aligned (same sites, same order). ``full`` is the reference.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def _check_pair(name: str, a: Tensor, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name}: incremental {tuple(a.shape)} and full {tuple(b.shape)} differ in shape")
    if a.dim() != 2:
        raise ValueError(f"{name}: expected [N, C], got {tuple(a.shape)}")


@torch.no_grad()
def feature_error(incremental: Tensor, full: Tensor, eps: float = 1e-12) -> dict[str, float]:
    """Errors of features ``incremental`` vs ``full`` (both [N, C]).

    Returns floats (0 for N = 0):
        max_abs  = max |a - b|;
        max_rel  = max |a - b| / max |b| (scale-free, robust to near-zero entries);
        max_row_rel = max_i ||a_i - b_i|| / max(||b_i||, eps) (worst site, L2 per row);
        mean_abs = mean |a - b|; mse = mean (a - b)^2 (the paper's Table 5 number).
    """
    _check_pair("features", incremental, full)
    if incremental.numel() == 0:
        return {"max_abs": 0.0, "max_rel": 0.0, "max_row_rel": 0.0, "mean_abs": 0.0, "mse": 0.0}
    a = incremental.double()
    b = full.double()
    d = a - b
    max_abs = d.abs().max()
    return {
        "max_abs": float(max_abs),
        "max_rel": float(max_abs / b.abs().max().clamp_min(eps)),
        "max_row_rel": float((d.norm(dim=1) / b.norm(dim=1).clamp_min(eps)).max()),
        "mean_abs": float(d.abs().mean()),
        "mse": float((d * d).mean()),
    }


@torch.no_grad()
def semantic_error(incremental_logits: Tensor, full_logits: Tensor) -> dict[str, float]:
    """Divergence of semantic predictions (logits [N, C]).

    Returns floats (0 for N = 0): ``kl`` = mean_i KL(p_full,i || p_inc,i) (nats);
    ``changed_argmax`` = fraction of sites whose argmax differs.
    """
    _check_pair("logits", incremental_logits, full_logits)
    if incremental_logits.shape[0] == 0:
        return {"kl": 0.0, "changed_argmax": 0.0}
    log_p = F.log_softmax(full_logits.double(), dim=1)
    log_q = F.log_softmax(incremental_logits.double(), dim=1)
    kl = (log_p.exp() * (log_p - log_q)).sum(1).clamp_min(0.0)
    changed = incremental_logits.argmax(1) != full_logits.argmax(1)
    return {"kl": float(kl.mean()), "changed_argmax": float(changed.double().mean())}


def approx_error(
    incremental: Tensor,
    full: Tensor,
    incremental_logits: Tensor | None = None,
    full_logits: Tensor | None = None,
) -> dict[str, float]:
    """:func:`feature_error` of the features plus, when logits are given, :func:`semantic_error`."""
    out = feature_error(incremental, full)
    if (incremental_logits is None) != (full_logits is None):
        raise ValueError("incremental_logits / full_logits: give both or neither")
    if incremental_logits is not None:
        if incremental_logits.shape[0] != incremental.shape[0]:
            raise ValueError("incremental_logits: rows must match the features")
        out.update(semantic_error(incremental_logits, full_logits))
    return out


class ApproxErrorTracker:
    """Per-frame approximation errors over a sequence: means over frames, and the worst frame.

    ``update`` takes the arguments of :func:`approx_error` and returns that frame's dict;
    ``compute`` returns ``{key: mean over frames}``, ``{max_<key>: max over frames}`` and
    ``frames``. Frames are weighted equally (the paper averages MSE per frame); a key is
    averaged over the frames that reported it (logits may be given on some frames only).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._sum: dict[str, float] = {}
        self._max: dict[str, float] = {}
        self._n: dict[str, int] = {}
        self.frames = 0

    def update(self, *args: Tensor | None, **kwargs: Tensor | None) -> dict[str, float]:
        err = approx_error(*args, **kwargs)
        for k, v in err.items():
            self._sum[k] = self._sum.get(k, 0.0) + v
            self._max[k] = max(self._max.get(k, -math.inf), v)
            self._n[k] = self._n.get(k, 0) + 1
        self.frames += 1
        return err

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {"frames": float(self.frames)}
        for k, v in self._sum.items():
            out[k] = v / self._n[k]
            out[f"max_{k}"] = self._max[k]
        return out
