"""INS layers: the incremental counterpart of every layer of the UNet (Sec. 3.2, Eq. 5-8).

Residuals travel between layers as a :class:`Msg` — sorted rows of one level and a delta per
row. A row that is new in this step (row ``>= n_prev`` of its level, i.e. ``u in B \\ A_prev``)
carries its *full* value as delta: its previous value is defined as 0, exactly as a sparse
conv ignores inactive sites. With that convention

- linear maps without bias (convs, 1x1 convs, add, concat) map deltas to deltas for old and
  new rows alike; a bias is added on new rows only (biases never enter a residual);
- SSC on a new output row also needs the previous inputs of its *old* neighbours — the
  compensation term ``sum_i W_i x^{t-1}_{u+i}`` of Eq. 5 ("hat" term below);
- every nonlinearity uses Eq. 8, ``dy = g(x_prev + dx) - y_prev`` (``y_prev = 0`` on new rows).

Each layer keeps the current full-feature estimate of its output at every active site. Layers
whose output some later layer reads (``require_prev``) store it in a growth buffer; pointwise
layers (BatchNorm with running statistics, ReLU, LeakyReLU, any elementwise activation),
1x1 convs and concat are *views*: their value at any row is computed from the stored
upstream value, which gives the same numbers as a stored copy without the memory.

Within a step every layer reads previous values only (``value_prev``); stored outputs are
committed once the whole network has run (immediately in a pass from an empty state, where
every row is new and reads of previous values are all zero).

Residual sets per mode (``ctx.mode``):
- ``exact``: SSC outputs ``dilate(B)`` (the kernel footprint of its input set), the
  transposed conv outputs all children of its input set; the result equals a full forward.
- ``ins``: SSC outputs exactly its input set (no dilation, the paper); the transposed conv
  outputs the residual set of its level's skip branch (``up_rule="restrict"``) or all
  children of the parents of that set (``up_rule="siblings"``, one level of siblings, never
  compounding across levels).
- ``ins_np``: as ``ins``, plus neighbour propagation (Eq. 6-7) in every SSC whose weights are
  set: residuals of unchanged input sites ``m`` next to the set are estimated from their
  changed neighbours and used in this conv only (they are not committed).
- The strided conv always outputs the parents of its input set (Sec. 3.2: it dilates).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from insconv.incremental.geometry import Pyramid
from insconv.incremental.growth import GrowBuffer
from insconv.sparse.kernel_map import kernel_offsets
from insconv.sparse.table_conv import FULL_PASS_MAX_PAIRS, PAIR_CONV_MAX_PAIRS, ConvWeight, cached, table_conv

MODES = ("exact", "ins", "ins_np")
UP_RULES = ("restrict", "siblings")


@dataclass
class Msg:
    """Residual of one layer output: ``rows`` int64 ``[R]`` sorted unique rows of ``level``;
    ``delta [R, C]`` (the full value on rows that are new in this step)."""

    level: int
    rows: Tensor
    delta: Tensor


class StepContext:
    """State of one forward pass (a step, a reset, or a read-only query).

    ``n_prev[l]``: rows of level ``l`` before the step (rows at or above are new);
    ``from_empty``: every row is new (reset / refresh); ``memo``: per-step geometry shared
    by layers with the same residual set; ``pending``: stored outputs to commit;
    ``constants``: per-step constants of layers (BatchNorm affines).
    """

    def __init__(self, pyr: Pyramid, mode: str = "ins", up_rule: str = "restrict",
                 from_empty: bool = False, recorder=None) -> None:
        self.pyr = pyr
        self.mode = mode
        self.up_rule = up_rule
        self.from_empty = from_empty
        self.recorder = recorder
        self.n_prev = [0 if from_empty else lv.n_prev for lv in pyr.levels]
        self.pending: list[tuple[StoredOp, Msg]] = []
        self.input_rows: Tensor | None = None
        self.residual_sites = [0] * pyr.num_levels
        self._memo: dict[tuple, tuple[list[Tensor], object]] = {}
        self.constants: dict[tuple, object] = {}
        self._ins_sets: dict[tuple[int, bool], Tensor] = {}

    def behind(self, n_done: dict[int, int]) -> StepContext:
        """A context for layers whose state lags the pyramid: rows ``>= n_done[l]`` of level
        ``l`` count as new (they were added since those layers last ran). Shares the commits,
        constants and statistics of this step; own memo (newness differs)."""
        sub = StepContext.__new__(StepContext)
        sub.__dict__.update(self.__dict__)
        sub.n_prev = [n_done.get(lvl, n) for lvl, n in enumerate(self.n_prev)]
        sub._memo, sub._ins_sets = {}, {}
        return sub

    @property
    def max_pairs(self) -> int:
        """Pair limit of the one-GEMM-per-offset conv path in this pass (:func:`table_conv`)."""
        return FULL_PASS_MAX_PAIRS if self.from_empty else PAIR_CONV_MAX_PAIRS

    def _new_rows(self, level: int, rows: Tensor) -> tuple[Tensor, Tensor] | None:
        """Positions ``[R_new]`` in the sorted ``rows`` of the rows that are new in this step
        and their mask ``[R, 1]`` (None: no new row; memoised per step; not ``from_empty``)."""
        n_prev = self.n_prev[level]
        if self.pyr.levels[level].n == n_prev or rows.numel() == 0:
            return None

        def build():
            start = int(torch.searchsorted(rows, torch.tensor(n_prev, device=rows.device)))
            if start == rows.numel():
                return None
            return torch.arange(start, rows.numel(), device=rows.device), (rows >= n_prev)[:, None]

        return self.memo(("new", level), [rows], build)

    def zero_new(self, level: int, rows: Tensor, values: Tensor) -> Tensor:
        """``values`` with rows that are new in this step set to 0 (their previous value)."""
        if self.from_empty:
            return torch.zeros_like(values)
        new = self._new_rows(level, rows)
        return values if new is None else values.masked_fill(new[1], 0)

    def new_positions(self, level: int, rows: Tensor) -> Tensor:
        """Positions in the sorted ``rows`` of the rows that are new in this step."""
        if self.from_empty:
            return torch.arange(rows.numel(), device=rows.device)
        new = self._new_rows(level, rows)
        return rows.new_zeros(0) if new is None else new[0]

    def memo(self, key: tuple, tensors: list[Tensor], build: Callable[[], object]):
        """Cache ``build()`` for this step under ``key`` plus the identity of ``tensors``."""
        full = key + tuple(id(t) for t in tensors)
        hit = self._memo.get(full)
        if hit is None:
            hit = (tensors, build())  # holding the tensors keeps their ids unique
            self._memo[full] = hit
        return hit[1]

    def note(self, msg: Msg) -> Msg:
        self.residual_sites[msg.level] = max(self.residual_sites[msg.level], msg.rows.numel())
        return msg

    def commit(self, op: StoredOp, msg: Msg) -> None:
        if self.from_empty:
            if msg.rows.numel() == op.cache.n:  # sorted unique rows of 0..n-1, all n of them
                op.cache.data.copy_(msg.delta)
            else:
                op.cache.data[msg.rows] = msg.delta.to(op.cache.dtype)
        else:
            self.pending.append((op, msg))

    def finish(self) -> None:
        """Write every pending residual into its layer's cache."""
        for op, msg in self.pending:
            if msg.rows.numel():
                op.cache.data.index_add_(0, msg.rows, msg.delta.to(op.cache.dtype))
        self.pending.clear()
        self._memo.clear()
        self.constants.clear()

    def ins_set(self, level: int, post: bool) -> Tensor:
        """The residual set ``ins`` mode would use at ``level`` (calibration): ``B_0`` = input
        rows, ``B_{l+1}`` = parents of ``B_l``; ``post`` blocks with the sibling rule use the
        children of ``B_{l+1}``."""
        key = (level, post and self.up_rule == "siblings")
        if key not in self._ins_sets:
            if key[1]:
                s = self.pyr.children(level + 1, self.ins_set(level + 1, False))
            elif level == 0:
                s = self.input_rows
            else:
                s = torch.unique(self.pyr.parents(level - 1, self.ins_set(level - 1, False))[0])
            self._ins_sets[key] = s
        return self._ins_sets[key]


class IncOp(ABC):
    """A layer of the incremental network.

    ``srcs``: the layers it reads; ``level``: the level of its output; ``channels``: its
    output channels. ``value_prev(ctx, rows)`` is the output before this step (0 on new rows),
    ``__call__(ctx, *msgs) -> Msg`` propagates residuals.
    """

    can_store = False

    def __init__(self, name: str, level: int, channels: int, srcs: tuple[IncOp, ...]) -> None:
        self.name = name
        self.level = level
        self.channels = channels
        self.srcs = srcs
        self.stored = False
        self.cache: GrowBuffer | None = None

    def require_prev(self) -> None:
        """Mark that a later layer reads this output's previous values."""
        if self.can_store:
            self.stored = True
        else:
            for s in self.srcs:
                s.require_prev()

    @abstractmethod
    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        """Output before this step at ``rows`` ``[R] -> [R, C]`` (0 on new rows)."""

    @abstractmethod
    def __call__(self, ctx: StepContext, *msgs: Msg) -> Msg:
        """Propagate residual messages of the inputs to the residual of the output."""

    def __repr__(self) -> str:
        kind = "stored" if self.stored else "view"
        return f"{type(self).__name__}({self.name!r}, level={self.level}, C={self.channels}, {kind})"


class StoredOp(IncOp):
    """A layer that stores its output at every active site when a later layer reads it."""

    can_store = True

    def allocate(self, dtype: torch.dtype, device: torch.device) -> None:
        self.cache = GrowBuffer((self.channels,), dtype, device) if self.stored else None

    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        if not self.stored:
            raise RuntimeError(f"{self.name}: output is not stored (no layer required it)")
        if ctx.from_empty:  # committed rows of this pass are not previous values
            return self.cache.data.new_zeros((rows.numel(), self.channels))
        return self.cache.data.index_select(0, rows)  # new rows hold the fill 0 until the commit

    def _emit(self, ctx: StepContext, msg: Msg) -> Msg:
        if self.stored:
            ctx.commit(self, msg)
        return ctx.note(msg)


class IncInput(StoredOp):
    """The input features at level 0 (always stored: residuals are taken against it)."""

    def __init__(self, channels: int, name: str = "input") -> None:
        super().__init__(name, 0, channels, ())
        self.stored = True

    def __call__(self, ctx: StepContext, msg: Msg) -> Msg:  # type: ignore[override]
        return self._emit(ctx, msg)


def _bias_on_new(ctx: StepContext, out: Tensor, level: int, rows: Tensor, bias: Tensor | None) -> Tensor:
    if bias is not None:
        new = ctx.new_positions(level, rows)
        if new.numel():
            out[new] += bias.to(out.dtype)
    return out


def _shift(table: Tensor, by: int) -> Tensor:
    return torch.where(table >= 0, table + by, table)


@dataclass
class SSCGeometry:
    """Position tables of one SSC step on a residual set ``R`` (shared by equal sets).

    out_rows: output rows ``O`` (``R``, or ``dilate(R)`` in exact mode);
    pos ``[|O|, K]``: positions in ``R`` of each output's neighbours (-1: none / not in R);
    new_pos: positions in ``O`` of the rows new in this step; identity: centre offset when
      ``pos[:, centre] == arange`` (O is R);
    hat_rows ``U``: old neighbours of new outputs; hat / hat_np ``[|O|, K]``: their positions
      in ``[R; U]`` / ``[R; M; U]`` (the compensation term of Eq. 5), -1 elsewhere;
    shell ``M`` / np_m / np_n / pos_np: ``ins_np`` — unchanged neighbours of ``R``, the
      (m, n) neighbour pairs of Eq. 6 (n as positions in ``R``) and positions in ``[R; M]``;
    kmaps: kernel maps of these tables (large sets), shared by the layers using this geometry.
    """

    out_rows: Tensor
    pos: Tensor
    new_pos: Tensor
    identity: int | None = None
    hat_rows: Tensor | None = None
    hat: Tensor | None = None
    shell: Tensor | None = None
    np_m: Tensor | None = None
    np_n: Tensor | None = None
    pos_np: Tensor | None = None
    hat_np: Tensor | None = None
    kmaps: dict = field(default_factory=dict)


def ssc_geometry(ctx: StepContext, level: int, rows: Tensor, offsets: Tensor) -> SSCGeometry:
    pyr, n_prev = ctx.pyr, ctx.n_prev[level]
    centre = offsets.shape[0] // 2
    if ctx.from_empty:  # rows == arange(n): neighbour rows are positions
        return SSCGeometry(rows, pyr.neighbours(level, rows, offsets),
                           torch.arange(rows.numel(), device=rows.device), centre)
    if ctx.mode == "exact":
        out_rows = pyr.dilate(level, rows, offsets)
        table = pyr.neighbours(level, out_rows, offsets)
    else:
        out_rows = rows
        table = pyr.neighbours(level, rows, offsets)
    pos = pyr.positions(level, rows, table)
    geo = SSCGeometry(out_rows, pos, ctx.new_positions(level, out_rows), centre if out_rows is rows else None)
    if geo.new_pos.numel():
        tn = table.index_select(0, geo.new_pos)
        old = (tn >= 0) & (tn < n_prev)
        if bool(old.any()):
            geo.hat_rows = torch.unique(tn[old])
            hat = torch.full_like(table, -1)
            hat[geo.new_pos] = pyr.positions(level, geo.hat_rows, tn)  # -1 on new rows too
            geo.hat = _shift(hat, rows.numel())
    if ctx.mode == "ins_np" or ctx.recorder is not None:
        found = pyr.shell(level, rows, table, pos, offsets)
        if found is not None:
            shell_mask, geo.shell, geo.np_m, geo.np_n = found
            geo.pos_np = torch.where(shell_mask, rows.numel() + pyr.positions(level, geo.shell, table), pos)
            if geo.hat is not None:
                geo.hat_np = _shift(geo.hat, geo.shell.numel())
    return geo


class IncSubMConv(StoredOp):
    """INS-SSC (Eq. 5) for :class:`~insconv.sparse.SubMConv3d` (weight ``[k^3, C_in, C_out]``).

    Old output rows: ``dy_u = sum_i W_i dx_{u+i}``; new output rows additionally get
    ``sum_i W_i x^{t-1}_{u+i}`` over old neighbours (and the bias). ``neighbour``: optional
    :class:`~insconv.incremental.neighbour.NeighbourWeights` used in ``ins_np`` mode.
    ``stage``: ``"pre"`` / ``"post"`` (which residual set calibration compares with).
    """

    def __init__(self, module: nn.Module, src: IncOp, name: str, stage: str = "pre") -> None:
        super().__init__(name, src.level, module.out_channels, (src,))
        self.conv_weight = ConvWeight(module.weight)
        self.bias = module.bias
        self.kernel_size = module.kernel_size
        self.dilation = module.dilation
        self.stage = stage
        self.neighbour = None
        self.offsets = kernel_offsets(module.kernel_size, module.dilation)
        src.require_prev()

    @property
    def in_channels(self) -> int:
        return self.conv_weight.weight.shape[1]

    @property
    def neighbour(self):
        return self._neighbour

    @neighbour.setter
    def neighbour(self, weights) -> None:
        """Neighbour-propagation weights (None: none); a zero gain switches propagation off."""
        self._neighbour = weights
        self.neighbour_active = weights is not None and float(weights.gamma) != 0.0

    def __call__(self, ctx: StepContext, msg: Msg) -> Msg:  # type: ignore[override]
        src, rows = self.srcs[0], msg.rows
        offs = self.offsets.to(rows.device)
        geo = ctx.memo(("ssc", self.level, self.kernel_size, self.dilation), [rows],
                       lambda: ssc_geometry(ctx, self.level, rows, offs))
        if ctx.recorder is not None and not ctx.from_empty:
            ctx.recorder.record(self, ctx, msg, geo)
        parts, table, hat = [msg.delta], geo.pos, geo.hat
        if ctx.mode == "ins_np" and geo.pos_np is not None and self.neighbour_active:
            d_m = self.neighbour.estimate(src.value_prev(ctx, rows), msg.delta, geo.np_m, geo.np_n,
                                          geo.shell.numel())
            parts.append(d_m)
            table, hat = geo.pos_np, geo.hat_np
        tables = [table]
        if hat is not None:
            tables.append(hat)
            parts.append(src.value_prev(ctx, geo.hat_rows))
        z = parts[0] if len(parts) == 1 else torch.cat(parts)
        out = table_conv(z, self.conv_weight, tables, geo.identity, geo.kmaps, ctx.max_pairs)
        if self.bias is not None and geo.new_pos.numel():
            out[geo.new_pos] += self.bias.to(out.dtype)
        return self._emit(ctx, Msg(self.level, geo.out_rows, out))


def _down_geometry(ctx: StepContext, level: int, rows: Tensor) -> tuple[Tensor, Tensor, dict]:
    prow, k = ctx.pyr.parents(level, rows)
    parents, ppos = torch.unique(prow, return_inverse=True)
    table = torch.full((parents.numel(), 8), -1, dtype=torch.int64, device=rows.device)
    table[ppos, k] = torch.arange(rows.numel(), device=rows.device)
    return parents, table, {}


class IncDownConv(StoredOp):
    """INS stride-2 conv for :class:`~insconv.sparse.SparseDownConv3d` (weight ``[8, C_in, C_out]``):
    the residual set dilates to the parents of the input set; a new parent has only new
    children, so its full value is the same sum."""

    def __init__(self, module: nn.Module, src: IncOp, name: str) -> None:
        super().__init__(name, src.level + 1, module.out_channels, (src,))
        self.conv_weight = ConvWeight(module.weight)
        self.bias = module.bias

    def __call__(self, ctx: StepContext, msg: Msg, commit: bool = True) -> Msg:  # type: ignore[override]
        """``commit=False``: the residual is returned but not stored (a lagging inner level
        accumulates it and commits the sum when it runs)."""
        parents, table, kmaps = ctx.memo(("down", msg.level), [msg.rows],
                                         lambda: _down_geometry(ctx, msg.level, msg.rows))
        out = table_conv(msg.delta, self.conv_weight, [table], cache=kmaps, max_pairs=ctx.max_pairs)
        out = _bias_on_new(ctx, out, self.level, parents, self.bias)
        msg = Msg(self.level, parents, out)
        return self._emit(ctx, msg) if commit else ctx.note(msg)


class IncUpConv(StoredOp):
    """INS transposed stride-2 conv for :class:`~insconv.sparse.SparseUpConv3d`.

    Output at fine row ``u`` is ``W_{k(u)} x_{parent(u)}``. Output set: all children of the
    input set (exact); the skip branch's residual set ``skip_rows`` (``restrict``); or all
    children of the down conv's output set ``down_rows`` (``siblings``). A new fine row with
    an old parent also gets ``W_k x^{t-1}_{parent}`` (Eq. 5, second case).
    """

    def __init__(self, module: nn.Module, src: IncOp, name: str) -> None:
        super().__init__(name, src.level - 1, module.out_channels, (src,))
        self.conv_weight = ConvWeight(module.weight)
        self.bias = module.bias
        src.require_prev()

    def __call__(self, ctx: StepContext, msg: Msg, skip_rows: Tensor | None = None,  # type: ignore[override]
                 down_rows: Tensor | None = None) -> Msg:
        lvl, pyr = self.level, ctx.pyr
        if ctx.from_empty:
            out_rows = torch.arange(pyr.levels[lvl].n, device=msg.rows.device)
        elif ctx.mode == "exact" or skip_rows is None:
            out_rows = pyr.children(lvl + 1, msg.rows)
        elif ctx.up_rule == "siblings":
            out_rows = pyr.children(lvl + 1, down_rows if down_rows is not None else msg.rows)
        else:
            out_rows = skip_rows
        prow, k = pyr.parents(lvl, out_rows)
        ipos = prow if ctx.from_empty else pyr.positions(lvl + 1, msg.rows, prow)
        n_out = out_rows.numel()
        table = torch.full((n_out, 8), -1, dtype=torch.int64, device=out_rows.device)
        table[torch.arange(n_out, device=out_rows.device), k] = ipos
        parts, tables = [msg.delta], [table]
        new = ctx.new_positions(lvl, out_rows)
        if new.numel() and not ctx.from_empty:
            old = new[prow[new] < ctx.n_prev[lvl + 1]]
            if old.numel():
                u, u_pos = torch.unique(prow[old], return_inverse=True)
                hat = torch.full_like(table, -1)
                hat[old, k[old]] = msg.rows.numel() + u_pos
                parts.append(self.srcs[0].value_prev(ctx, u))
                tables.append(hat)
        out = table_conv(torch.cat(parts) if len(parts) > 1 else parts[0], self.conv_weight, tables,
                         max_pairs=ctx.max_pairs)
        out = _bias_on_new(ctx, out, lvl, out_rows, self.bias)
        return self._emit(ctx, Msg(lvl, out_rows, out))


def union_rows(msgs: tuple[Msg, ...]) -> tuple[Tensor, list[Tensor | None]]:
    """Union of the rows of messages of one level and each message's positions in it
    (None where a message already has exactly those rows). When every non-empty message has
    the same rows, the union is that very tensor (so geometry memoised on it is reused, e.g.
    by the post blocks of a level whose lagging inner branch sent nothing)."""
    rows = next((m.rows for m in msgs if m.rows.numel()), msgs[0].rows)
    if all(m.rows is rows or m.rows.numel() == 0 or (m.rows.numel() == rows.numel() and bool(torch.equal(m.rows, rows)))
           for m in msgs):
        return rows, [None if m.rows.numel() == rows.numel() else m.rows for m in msgs]
    u, inverse = torch.unique(torch.cat([m.rows for m in msgs]), return_inverse=True)
    return u, list(inverse.split([m.rows.numel() for m in msgs]))


def spread(delta: Tensor, p: Tensor | None, n: int) -> Tensor:
    if p is None:
        return delta
    out = delta.new_zeros((n, delta.shape[1]))
    out[p] = delta
    return out


def add_msgs(a: Msg, b: Msg) -> Msg:
    """Sum of two residual messages of one level, on the union of their rows."""
    rows, pos = union_rows((a, b))
    n = rows.numel()
    return Msg(a.level, rows, spread(a.delta, pos[0], n) + spread(b.delta, pos[1], n))


class IncAdd(StoredOp):
    """Residual add (linear: residuals pass through; the row set is the union)."""

    def __init__(self, a: IncOp, b: IncOp, name: str) -> None:
        if a.channels != b.channels or a.level != b.level:
            raise ValueError(f"{name}: add needs equal channels and level")
        super().__init__(name, a.level, a.channels, (a, b))

    def __call__(self, ctx: StepContext, a: Msg, b: Msg) -> Msg:  # type: ignore[override]
        return self._emit(ctx, add_msgs(a, b))


class IncConcat(IncOp):
    """Channel concat of skip and upsampled branch (a view over its inputs' values)."""

    def __init__(self, srcs: tuple[IncOp, ...], name: str) -> None:
        super().__init__(name, srcs[0].level, sum(s.channels for s in srcs), tuple(srcs))

    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        return torch.cat([s.value_prev(ctx, rows) for s in self.srcs], dim=1)

    def __call__(self, ctx: StepContext, *msgs: Msg) -> Msg:
        rows, pos = union_rows(msgs)
        n = rows.numel()
        return ctx.note(Msg(self.level, rows, torch.cat([spread(m.delta, p, n) for m, p in zip(msgs, pos)], 1)))


class IncBatchNorm(IncOp):
    """BatchNorm with running statistics: ``y = a x + b`` per channel; ``dy = a dx`` on old
    rows and the full ``a x + b`` on new rows (a view over its input's value)."""

    def __init__(self, module: nn.BatchNorm1d, src: IncOp, name: str) -> None:
        super().__init__(name, src.level, module.num_features, (src,))
        if module.running_mean is None or module.running_var is None:
            raise ValueError(f"{name}: BatchNorm without running statistics has no INS counterpart")
        self.module = module
        self._cached: tuple | None = None

    def _affine(self, ctx: StepContext, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``(scale, shift)`` ``[C]`` each, looked up once per step."""
        return cached(ctx.constants, (id(self), dtype), lambda: self._compute_affine(dtype))

    def _compute_affine(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        m = self.module
        params = [t for t in (m.running_mean, m.running_var, m.weight, m.bias) if t is not None]
        key = (dtype, m.eps, *(id(t) for t in params), *(t._version for t in params))
        if self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        scale = torch.rsqrt(m.running_var.to(dtype) + m.eps)
        if m.weight is not None:
            scale = scale * m.weight.to(dtype)
        shift = -m.running_mean.to(dtype) * scale
        if m.bias is not None:
            shift = shift + m.bias.to(dtype)
        scale, shift = scale.detach(), shift.detach()
        self._cached = (key, (scale, shift))
        return scale, shift

    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        x = self.srcs[0].value_prev(ctx, rows)
        scale, shift = self._affine(ctx, x.dtype)
        return ctx.zero_new(self.level, rows, torch.addcmul(shift, x, scale))

    def __call__(self, ctx: StepContext, msg: Msg) -> Msg:  # type: ignore[override]
        scale, shift = self._affine(ctx, msg.delta.dtype)
        if ctx.from_empty:  # every row is new
            return ctx.note(Msg(self.level, msg.rows, torch.addcmul(shift, msg.delta, scale)))
        out = _bias_on_new(ctx, msg.delta * scale, self.level, msg.rows, shift)
        return ctx.note(Msg(self.level, msg.rows, out))


def activation_fn(module: nn.Module) -> Callable[[Tensor], Tensor]:
    """Elementwise function of an activation module (``torch.nn`` activations, including the
    sparse wrappers ``SparseReLU`` / ``SparseLeakyReLU``, whose own forward takes a SparseTensor)."""
    if isinstance(module, nn.ReLU):
        return F.relu
    if isinstance(module, nn.LeakyReLU):
        slope = module.negative_slope
        return lambda x: F.leaky_relu(x, slope)
    for cls in type(module).__mro__:
        if cls.__module__ == "torch.nn.modules.activation" and cls is not nn.Module:
            return lambda x, _c=cls, _m=module: _c.forward(_m, x)
    raise ValueError(f"no INS counterpart for {type(module).__name__}: not an elementwise activation")


class IncPointwise(IncOp):
    """Any elementwise nonlinearity ``g`` by Eq. 8: ``dy = g(x_prev + dx) - y_prev`` (a view).
    ``keeps_zero``: ``g(0) = 0`` (ReLU, LeakyReLU), so new rows need no masking."""

    def __init__(self, fn: Callable[[Tensor], Tensor] | nn.Module, src: IncOp, name: str) -> None:
        super().__init__(name, src.level, src.channels, (src,))
        self.fn = activation_fn(fn) if isinstance(fn, nn.Module) else fn
        self.keeps_zero = bool((self.fn(torch.zeros(1)) == 0).all())
        src.require_prev()

    def _g_prev(self, ctx: StepContext, rows: Tensor, x_prev: Tensor) -> Tensor:
        y = self.fn(x_prev)
        return y if self.keeps_zero else ctx.zero_new(self.level, rows, y)

    def _memo_prev(self, ctx: StepContext, rows: Tensor, build: Callable[[], Tensor]) -> Tensor:
        """Previous output at ``rows``, memoised per step and row set: the conv reading this
        output asks for the rows this layer has just updated (previous values do not change
        within a step). Not in a pass from an empty state (all zeros, and full-size)."""
        return build() if ctx.from_empty else ctx.memo(("prev", id(self)), [rows], build)

    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        return self._memo_prev(ctx, rows, lambda: self._g_prev(ctx, rows, self.srcs[0].value_prev(ctx, rows)))

    def __call__(self, ctx: StepContext, msg: Msg) -> Msg:  # type: ignore[override]
        if ctx.from_empty:  # previous values are all 0: the plain layer
            return ctx.note(Msg(self.level, msg.rows, self.fn(msg.delta)))
        x_prev = self.srcs[0].value_prev(ctx, msg.rows)
        y_prev = self._memo_prev(ctx, msg.rows, lambda: self._g_prev(ctx, msg.rows, x_prev))
        return ctx.note(Msg(self.level, msg.rows, self.fn(x_prev + msg.delta) - y_prev))

    def after_bn(self, ctx: StepContext, msg: Msg) -> Msg:
        """``self(ctx, bn(ctx, msg))`` in one pass, ``bn`` being this layer's source
        :class:`IncBatchNorm` and ``msg`` the residual of its input: with ``c`` the previous
        input (0 on new rows), ``dy = g(a (c + dx) + b) - g(a c + b)`` (second term 0 on new rows)."""
        bn = self.srcs[0]
        if not isinstance(bn, IncBatchNorm):
            raise TypeError(f"{self.name}: after_bn needs a BatchNorm source, got {type(bn).__name__}")
        scale, shift = bn._affine(ctx, msg.delta.dtype)
        if ctx.from_empty:  # previous values are all 0: the plain BatchNorm + activation
            return ctx.note(Msg(self.level, msg.rows, self.fn(torch.addcmul(shift, msg.delta, scale))))
        c = bn.srcs[0].value_prev(ctx, msg.rows)
        y_prev = self._memo_prev(ctx, msg.rows,
                                 lambda: ctx.zero_new(self.level, msg.rows, self.fn(torch.addcmul(shift, c, scale))))
        return ctx.note(Msg(self.level, msg.rows, self.fn(torch.addcmul(shift, c + msg.delta, scale)) - y_prev))


class IncLinear(IncOp):
    """Per-site linear map (1x1 conv, heads): ``dy = W dx``, plus the bias on new rows (a view)."""

    def __init__(self, module: nn.Linear, src: IncOp, name: str) -> None:
        super().__init__(name, src.level, module.out_features, (src,))
        self.weight = module.weight
        self.bias = module.bias

    def value_prev(self, ctx: StepContext, rows: Tensor) -> Tensor:
        x = self.srcs[0].value_prev(ctx, rows)
        return ctx.zero_new(self.level, rows, F.linear(x, self.weight.to(x.dtype),
                                                       None if self.bias is None else self.bias.to(x.dtype)))

    def __call__(self, ctx: StepContext, msg: Msg) -> Msg:  # type: ignore[override]
        out = msg.delta @ self.weight.to(msg.delta.dtype).t()
        return ctx.note(Msg(self.level, msg.rows, _bias_on_new(ctx, out, self.level, msg.rows, self.bias)))
