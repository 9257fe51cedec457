"""Neighbour propagation (Eq. 6-7): estimate residuals of unchanged sites next to the set.

For an unchanged input site ``m`` of an SSC layer (``m in A \\ B`` within the kernel of some
output ``u in B``), ``dx_m ~= gamma * sum_n w_mn dx_n`` over its neighbours ``n in N_m ∩ B``
(the kernel footprint around ``m``), with ``w_mn = softmax_n(l(x_m^{t-1} - x_n^{t-1}))`` and
``l`` a linear layer ``C -> 1``.

Notes on the rule as written in the paper: with a linear ``l`` the ``x_m`` term and the bias
cancel inside the softmax, so the weights depend on ``l(-x_n)`` only; and a convex
combination cannot shrink a residual, although residuals decay away from the changed region
(and are exactly 0 at the first layer, whose inputs outside ``B`` did not change). We keep
Eq. 6-7 and add one fitted gain ``gamma`` per layer (``gamma = 1`` is the paper's rule;
``NeighbourWeights.uniform`` gives the untrained ``l = 0`` average).

The paper does not say how ``l`` is trained. :func:`fit_neighbour_weights` fits ``l`` (and
``gamma`` in closed form) per SSC layer on samples from ``exact`` mode — the true residuals
at the sites the ``ins`` set would truncate — minimising the squared estimate error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass
class NeighbourWeights:
    """Parameters of one SSC layer's neighbour propagation.

    weight ``[C_in]`` and bias ``[]`` of ``l``; gamma ``[]`` the gain of the estimate.
    """

    weight: Tensor
    bias: Tensor
    gamma: Tensor

    @classmethod
    def uniform(cls, channels: int, dtype: torch.dtype = torch.float32, device="cpu") -> NeighbourWeights:
        """``l = 0``, ``gamma = 1``: the plain average of the changed neighbours' residuals."""
        z = torch.zeros((), dtype=dtype, device=device)
        return cls(torch.zeros(channels, dtype=dtype, device=device), z, z + 1)

    def to(self, dtype: torch.dtype | None = None, device=None) -> NeighbourWeights:
        return NeighbourWeights(*(t.to(device=device, dtype=dtype) for t in (self.weight, self.bias, self.gamma)))

    def estimate(self, x_n: Tensor, d_n: Tensor, m_idx: Tensor, n_idx: Tensor, num_sites: int) -> Tensor:
        """Residual estimates ``[Q, C]`` at ``Q = num_sites`` unchanged sites.

        x_n ``[P, C]`` / d_n ``[P, C]``: previous inputs and residuals of the changed sites;
        ``(m_idx, n_idx)`` ``[E]``: the neighbour pairs (every ``m`` in ``0..Q-1`` has at least
        one). The unchanged sites' own inputs and ``bias`` cancel in the softmax (module notes).
        """
        return self.gamma * _weighted_sum(self.weight, x_n, d_n, m_idx, n_idx, num_sites)


def _weighted_sum(w: Tensor, x_n: Tensor, d_n: Tensor, m_idx: Tensor, n_idx: Tensor, q: int) -> Tensor:
    """``sum_n softmax_n(l(x_m - x_n)) d_n`` per unchanged site ``[Q, C]``.

    ``l(x_m)`` and the bias are the same for every ``n`` of one ``m``, so they cancel in the
    softmax: each changed site carries one weight ``exp(-(x_n w) + c)`` (``c`` = one shift for
    the layer, exponents clamped at -80 so no group's sum underflows), and numerator and
    denominator of every group come from one gather and one ``index_add`` of ``[E, C + 1]``
    rows. The weights are computed in float32 at least; the result has ``d_n``'s dtype.
    """
    c = d_n.shape[1]
    acc = torch.promote_types(d_n.dtype, torch.float32)
    s = torch.mv(x_n.to(acc), w.to(acc))  # exponent -(x_n w) shifted by its max: min(s) - s
    e = torch.exp((s.min().detach() - s).clamp(min=-80.0))[:, None] if s.numel() else s[:, None]
    rows = torch.cat([e * d_n.to(acc), e], dim=1)
    sums = torch.zeros(q, c + 1, dtype=acc, device=d_n.device).index_add_(0, m_idx, rows.index_select(0, n_idx))
    return (sums[:, :c] / sums[:, c:]).to(d_n.dtype)


@dataclass
class NPSamples:
    """Calibration samples of one layer: changed sites (x_n, d_n ``[P, C]``), the true
    residuals of the unchanged sites (t_m ``[Q, C]``), neighbour pairs (m_idx, n_idx ``[E]``)."""

    x_n: Tensor
    d_n: Tensor
    t_m: Tensor
    m_idx: Tensor
    n_idx: Tensor

    @staticmethod
    def cat(items: list[NPSamples]) -> NPSamples:
        po = qo = 0
        mi, ni = [], []
        for s in items:
            mi.append(s.m_idx + qo)
            ni.append(s.n_idx + po)
            po += s.x_n.shape[0]
            qo += s.t_m.shape[0]
        return NPSamples(torch.cat([s.x_n for s in items]), torch.cat([s.d_n for s in items]),
                         torch.cat([s.t_m for s in items]),
                         torch.cat(mi), torch.cat(ni))


def _subsample(x_n: Tensor, d_n: Tensor, t_m: Tensor, m_idx: Tensor, n_idx: Tensor,
               max_sites: int, gen: torch.Generator) -> NPSamples:
    """Keep at most ``max_sites`` unchanged sites (random, seeded) and the changed sites they use."""
    q = t_m.shape[0]
    if q > max_sites:
        keep = torch.zeros(q, dtype=torch.bool)
        keep[torch.randperm(q, generator=gen)[:max_sites]] = True
        keep = keep.to(m_idx.device)
        remap = torch.cumsum(keep, 0) - 1
        sel = keep[m_idx]
        m_idx, n_idx = remap[m_idx[sel]], n_idx[sel]
        t_m = t_m[keep]
    used, n_idx = torch.unique(n_idx, return_inverse=True)
    return NPSamples(x_n[used].detach().cpu(), d_n[used].detach().cpu(), t_m.detach().cpu(),
                     m_idx.cpu(), n_idx.cpu())


@dataclass
class CalibrationRecorder:
    """Collects :class:`NPSamples` per SSC layer while a network steps.

    Two sample kinds (both take the true residuals from ``exact`` mode):

    - the recording net runs in ``exact`` mode (``reference=None``): at each SSC the ``ins``
      residual set ``S`` of that layer is rebuilt from the input rows; the unchanged sites
      are the active neighbours of ``S`` outside it, their target is their exact residual
      and the changed sites carry exact residuals (the frame-to-frame residuals of Eq. 6);
    - the recording net runs in ``ins`` / ``ins_np`` mode and ``reference`` is an ``exact``
      net that has already taken the same step: the changed sites carry the residuals the
      approximate net really propagates and the target at an unchanged site is what its
      conv input should change by, ``x_exact^t - x_cached^{t-1}`` (the on-policy variant).

    At most ``max_sites`` unchanged sites per layer and frame are kept (random, seeded).
    """

    max_sites: int = 2000
    seed: int = 0
    reference: object | None = None
    samples: dict[str, list[NPSamples]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)

    def record(self, op, ctx, msg, geo) -> None:
        if ctx.mode == "exact":
            sample = self._record_exact(op, ctx, msg)
        else:
            sample = self._record_on_policy(op, ctx, msg, geo)
        if sample is not None:
            self.samples.setdefault(op.name, []).append(sample)

    def _record_exact(self, op, ctx, msg) -> NPSamples | None:
        pyr, level, offs = ctx.pyr, op.level, op.offsets.to(msg.rows.device)
        s = ctx.ins_set(level, op.stage == "post")
        if s is None or s.numel() == 0:
            return None
        table = pyr.neighbours(level, s, offs)
        found = pyr.shell(level, s, table, pyr.positions(level, s, table), offs)
        if found is None:
            return None
        _, m, m_idx, n_idx = found
        pr_n = pyr.positions(level, msg.rows, s)
        if bool((pr_n < 0).any()):
            raise RuntimeError(f"{op.name}: exact residual set does not contain the ins set")
        pr_m = pyr.positions(level, msg.rows, m)
        zero = torch.zeros((), dtype=msg.delta.dtype, device=msg.delta.device)
        t_m = torch.where((pr_m >= 0)[:, None], msg.delta[pr_m.clamp(min=0)], zero)
        src = op.srcs[0]
        return _subsample(src.value_prev(ctx, s), msg.delta[pr_n], t_m, m_idx, n_idx,
                          self.max_sites, self._gen)

    def _record_on_policy(self, op, ctx, msg, geo) -> NPSamples | None:
        if self.reference is None:
            raise ValueError("on-policy calibration needs `reference`: an exact-mode net stepped first")
        if geo.shell is None:
            return None
        src = op.srcs[0]
        x_m = src.value_prev(ctx, geo.shell)
        ref = self.reference
        ref_src = ref.ssc_layers[op.name].srcs[0]
        quiet = type(ctx)(ref.pyr, "exact", ref.up_rule)
        t_m = ref_src.value_prev(quiet, geo.shell) - x_m
        return _subsample(src.value_prev(ctx, msg.rows), msg.delta, t_m, geo.np_m, geo.np_n,
                          self.max_sites, self._gen)


def _mse(est: Tensor, t: Tensor) -> float:
    return float(((est - t) ** 2).sum(dim=1).mean())


def fit_neighbour_weights(samples: NPSamples, steps: int = 200, lr: float = 0.05,
                          dtype: torch.dtype = torch.float32) -> tuple[NeighbourWeights, dict]:
    """Fit ``l`` (Adam on its weight; the bias cancels) and ``gamma`` (closed form, >= 0)
    minimising ``mean_m ||gamma * sum_n w_mn d_n - t_m||^2``.

    Returns the weights (in ``dtype``) and a report: sample counts and the mean squared
    error (per site, summed over channels) without propagation (the ``ins`` truncation),
    with the paper's untrained rule (``l = 0``, ``gamma = 1``) and with the fitted weights.
    """
    s = NPSamples(*(t.to(torch.float64) if t.is_floating_point() else t for t in (
        samples.x_n, samples.d_n, samples.t_m, samples.m_idx, samples.n_idx)))
    c, q = s.x_n.shape[1], s.t_m.shape[0]
    zero = torch.zeros(c, dtype=torch.float64)
    target_energy = float((s.t_m**2).sum())
    mse_none = _mse(torch.zeros_like(s.t_m), s.t_m)
    uniform = _weighted_sum(zero, s.x_n, s.d_n, s.m_idx, s.n_idx, q)
    mse_uniform = _mse(uniform, s.t_m)

    def gain(est: Tensor) -> Tensor:
        den = (est**2).sum()
        if float(den.detach()) == 0.0 or target_energy == 0.0:
            return torch.zeros((), dtype=est.dtype)
        return ((est * s.t_m).sum() / den).clamp(min=0)

    w = zero.clone().requires_grad_(True)
    if target_energy > 0 and steps > 0:
        opt = torch.optim.Adam([w], lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            est = _weighted_sum(w, s.x_n, s.d_n, s.m_idx, s.n_idx, q)
            loss = ((gain(est) * est - s.t_m) ** 2).sum() / target_energy
            loss.backward()
            opt.step()
    with torch.no_grad():
        est = _weighted_sum(w, s.x_n, s.d_n, s.m_idx, s.n_idx, q)
        g = gain(est)
        mse_fit = _mse(g * est, s.t_m)
    report = {
        "unchanged_sites": int(s.t_m.shape[0]), "changed_sites": int(s.x_n.shape[0]),
        "pairs": int(s.m_idx.numel()), "mse_without": mse_none, "mse_uniform": mse_uniform,
        "mse_fitted": mse_fit, "gamma": float(g),
        "relative_fitted": (mse_fit / mse_none) if mse_none > 0 else None,
        "relative_uniform": (mse_uniform / mse_none) if mse_none > 0 else None,
    }
    weights = NeighbourWeights(w.detach().to(dtype), torch.zeros((), dtype=dtype), g.detach().to(dtype))
    return weights, report
