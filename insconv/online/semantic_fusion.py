"""Per-voxel fusion of semantic predictions over time, keyed by voxel coordinate key.

Modes (per voxel, observation ``q`` = a probability vector ``[C]`` with weight ``w_new``):

- ``"average"``: running weighted mean ``p <- (W p + w_new q) / (W + w_new)``, ``W += w_new``.
- ``"log"``: log-probability accumulation (naive-Bayes product of observations)
  ``L <- L + w_new log(max(q, eps))``; probabilities are ``softmax(L / W)``.
- ``"latest"``: the last observation replaces the state.

With ``max_weight`` set, ``W`` is capped (``"average"``: older observations decay like an
exponential moving average once the cap is hit; ``"log"``: ``L`` is rescaled by ``cap / W``).
Labels are the argmax of the fused state (ties: lowest class); unknown voxels get -100.
Keys come from :func:`insconv.sparse.coords.pack_keys`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX
from insconv.incremental.growth import GrowBuffer, KeyRows
from insconv.online._keys import as_tensor, check_keys, query_keys

MODES = ("average", "log", "latest")


class SemanticFusion:
    """Fused semantic state of all voxels seen so far.

    Args:
        num_classes: number of classes ``C``.
        mode: ``"average"``, ``"log"`` or ``"latest"``.
        max_weight: cap on the accumulated weight per voxel (``None`` = unbounded).
        eps: floor of probabilities before ``log`` (``"log"`` mode).
    """

    def __init__(
        self,
        num_classes: int = 20,
        mode: str = "average",
        max_weight: float | None = None,
        eps: float = 1e-6,
    ) -> None:
        if int(num_classes) < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if max_weight is not None and not float(max_weight) > 0:
            raise ValueError(f"max_weight must be > 0 or None, got {max_weight}")
        if not 0 < float(eps) < 1:
            raise ValueError(f"eps must lie in (0, 1), got {eps}")
        self.num_classes = int(num_classes)
        self.mode = mode
        self.max_weight = None if max_weight is None else float(max_weight)
        self.eps = float(eps)
        self.reset()

    def reset(self) -> None:
        """Forget every voxel."""
        self._rows = KeyRows()  # per-voxel state in insertion order
        self._state = GrowBuffer((self.num_classes,), torch.float32, "cpu")
        self._weight = GrowBuffer((), torch.float32, "cpu")

    def __len__(self) -> int:
        return len(self._rows)

    def nbytes(self) -> int:
        """Bytes of the state: key table and per-voxel buffers (allocated capacity)."""
        return self._rows.nbytes + self._state.nbytes + self._weight.nbytes

    def keys(self) -> Tensor:
        """Sorted int64 keys ``[M]`` of every fused voxel."""
        return self._rows.sorted()[0].clone()

    def update(self, keys, probs, weights=None) -> None:
        """Fuse observations ``probs [N, C]`` (rows: probabilities) for unique ``keys [N]``.

        ``weights [N]`` (default 1) must be > 0 and finite.
        """
        k = check_keys(keys)
        n = k.numel()
        p = as_tensor(probs, "probs").cpu()
        if not p.dtype.is_floating_point or p.shape != (n, self.num_classes):
            raise ValueError(
                f"probs must be float [N={n}, C={self.num_classes}], got {p.dtype} {list(p.shape)}"
            )
        p = p.to(torch.float32)
        if not bool(torch.isfinite(p).all()) or bool((p < 0).any()):
            raise ValueError("probs must be finite and non-negative")
        if weights is None:
            w = torch.ones(n, dtype=torch.float32)
        else:
            w = as_tensor(weights, "weights").cpu()
            if w.dtype == torch.bool or w.dtype.is_complex:
                raise ValueError(f"weights must be real numbers, got {w.dtype}")
            w = w.to(torch.float32)
            if w.shape != (n,):
                raise ValueError(f"weights must have shape [N={n}], got {list(w.shape)}")
            if not bool(torch.isfinite(w).all()) or bool((w <= 0).any()):
                raise ValueError("weights must be finite and > 0")
        if n == 0:
            return

        pos = self._rows.find(k)
        new = pos < 0
        if new.any():
            pos[new] = self._rows.add(k[new])
            self._state.resize(len(self._rows))
            self._weight.resize(len(self._rows))

        old_s, old_w = self._state.data[pos], self._weight.data[pos]
        total = old_w + w
        if self.mode == "average":
            s = (old_w.unsqueeze(1) * old_s + w.unsqueeze(1) * p) / total.unsqueeze(1)
        elif self.mode == "log":
            s = old_s + w.unsqueeze(1) * torch.log(p.clamp(min=self.eps))
        else:
            s = p.clone()
            total = w.clone()
        if self.max_weight is not None:
            capped = total.clamp(max=self.max_weight)
            if self.mode == "log":
                s = s * (capped / total).unsqueeze(1)
            total = capped
        self._state.data[pos] = s
        self._weight.data[pos] = total

    def probs(self, keys) -> Tensor:
        """Fused probabilities ``[N, C]`` (rows of zeros for unknown keys)."""
        k = query_keys(keys)
        pos = self._rows.find(k)
        found = pos >= 0
        out = torch.zeros(k.numel(), self.num_classes, dtype=torch.float32)
        if not bool(found.any()):
            return out
        s = self._state.data[pos[found]]
        if self.mode == "log":
            s = torch.softmax(s / self._weight.data[pos[found]].unsqueeze(1), dim=1)
        else:
            s = s / s.sum(dim=1, keepdim=True).clamp(min=1e-12)
        out[found] = s
        return out

    def labels(self, keys) -> Tensor:
        """Fused label per key ``[N]`` int64 (argmax, lowest class on ties; -100 if unknown)."""
        k = query_keys(keys)
        pos = self._rows.find(k)
        found = pos >= 0
        out = torch.full((k.numel(),), IGNORE_INDEX, dtype=torch.int64)
        if bool(found.any()):
            out[found] = self._state.data[pos[found]].argmax(dim=1)
        return out

    def weights(self, keys) -> Tensor:
        """Accumulated weight per key ``[N]`` float32 (0 for unknown keys)."""
        k = query_keys(keys)
        pos = self._rows.find(k)
        found = pos >= 0
        out = torch.zeros(k.numel(), dtype=torch.float32)
        if bool(found.any()):
            out[found] = self._weight.data[pos[found]]
        return out
