"""IncrementalNet: a trained :class:`~insconv.models.InsConvNet` run incrementally.

The INS graph mirrors the module tree one layer per module (names are the module paths, e.g.
``backbone.body.pre_blocks.0.conv1``) and shares the model's parameters. State: a growing
coordinate pyramid (rows are appended; a site keeps its row until the next refresh) and the
stored layer outputs (growth buffers). A step costs work proportional to its residual sets.

Voxels that disappear from the scene are not removed incrementally: ``remove(coords)`` marks
them, they keep their last features and keep contributing to their neighbours until the next
``refresh()``, which rebuilds the state from the remaining voxels (row ids change then; every
output carries its coordinates).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from insconv.incremental.geometry import Pyramid
from insconv.incremental.layers import (
    MODES,
    UP_RULES,
    IncAdd,
    IncBatchNorm,
    IncConcat,
    IncDownConv,
    IncInput,
    IncLinear,
    IncOp,
    IncPointwise,
    IncSubMConv,
    IncUpConv,
    Msg,
    StepContext,
    StoredOp,
    add_msgs,
)
from insconv.incremental.neighbour import CalibrationRecorder, NeighbourWeights
from insconv.models.segmentation import InsConvNet
from insconv.models.unet import ResidualBlock, UNetLevel
from insconv.sparse.coords import check_coords, pack_keys


@dataclass
class IncrementalOutput:
    """Outputs at a set of level-0 sites (rows in the net's row order).

    coords int32 ``[U, 4]``; rows int64 ``[U]``; logits ``[U, num_classes]``;
    embedding ``[U, embed_dim]``; uncertainty ``[U]`` (logit); features ``[U, m]``.
    """

    coords: Tensor
    rows: Tensor
    logits: Tensor
    embedding: Tensor
    uncertainty: Tensor
    features: Tensor


class IncResidualBlock:
    """INS version of :class:`~insconv.models.unet.ResidualBlock`."""

    def __init__(self, block: ResidualBlock, src: IncOp, name: str, stage: str) -> None:
        self.bn1 = IncBatchNorm(block.bn1, src, f"{name}.bn1")
        self.relu1 = IncPointwise(block.relu1, self.bn1, f"{name}.relu1")
        self.conv1 = IncSubMConv(block.conv1, self.relu1, f"{name}.conv1", stage)
        self.bn2 = IncBatchNorm(block.bn2, self.conv1, f"{name}.bn2")
        self.relu2 = IncPointwise(block.relu2, self.bn2, f"{name}.relu2")
        self.conv2 = IncSubMConv(block.conv2, self.relu2, f"{name}.conv2", stage)
        self.skip = IncLinear(block.skip.linear, src, f"{name}.skip") if block.skip is not None else None
        self.add = IncAdd(self.skip if self.skip is not None else src, self.conv2, f"{name}.add")
        self.out: IncOp = self.add

    def __call__(self, ctx: StepContext, x: Msg) -> Msg:
        h = self.conv1(ctx, self.relu1.after_bn(ctx, x))
        h = self.conv2(ctx, self.relu2.after_bn(ctx, h))
        return self.add(ctx, self.skip(ctx, x) if self.skip is not None else x, h)


class LaggingInner:
    """Schedule and pending state of the inner branch of ``level`` run every ``every``-th step.

    Between its runs the down conv's residuals are summed (``down``) and the residual rows of
    ``level`` and of every finer level collected; the level above sees the inner branch as of
    its last run (zero on sites added since), and the net withholds the outputs of level-0
    sites without that branch (:meth:`complete`). When it runs it takes the summed residual
    against its own state: rows added since its last run (``n_done`` per level) count as new,
    so it ends where running every step would have put it (exact mode: a full forward's
    values), and the transposed convs of ``level`` and the finer levels output on the rows of
    the whole window, so every site the window touched is reported then.
    """

    def __init__(self, level: int, every: int) -> None:
        self.level, self.every = level, every  # checked by IncrementalNet.set_coarse_lag
        self.clear()

    def clear(self) -> None:
        """Drop the window (the state was rebuilt by a full forward)."""
        self._close()
        self.rows: dict[int, Tensor] = {}
        self.ran = False

    def _close(self) -> None:
        self.waited = 0
        self.down: Msg | None = None
        self.n_done: dict[int, int] = {}

    @property
    def pending(self) -> bool:
        return self.down is not None

    def add_rows(self, level: int, rows: Tensor) -> None:
        """Collect this step's residual rows of ``level`` (``<= self.level``)."""
        old = self.rows.get(level)
        self.rows[level] = rows if old is None else torch.unique(torch.cat([old, rows]))

    def take_rows(self, level: int) -> Tensor:
        """The window's residual rows of ``level`` (at the step the inner branch runs)."""
        return self.rows.pop(level)

    def run_next_step(self) -> None:
        """The inner branch runs in the next step whatever the schedule."""
        self.waited = self.every - 1

    def collect(self, ctx: StepContext, d: Msg, skip_rows: Tensor) -> bool:
        """Add one step's down-conv residual ``d`` and skip rows; True when the inner branch
        runs in this step."""
        if self.down is None:  # first step of a window: the inner state is that of the last step
            self.n_done = {lvl: ctx.n_prev[lvl] for lvl in range(self.level, ctx.pyr.num_levels)}
        else:
            d = add_msgs(self.down, d)
        self.down = d
        self.add_rows(self.level, skip_rows)
        self.waited += 1
        return self.waited >= self.every

    def run(self, ctx: StepContext) -> tuple[StepContext, Msg]:
        """Close the window: the context of the lagging layers and the summed residual."""
        ictx, d = ctx.behind(self.n_done), self.down
        self._close()
        self.ran = True
        return ictx, d

    def complete(self, pyr: Pyramid, rows: Tensor) -> Tensor:
        """Bool ``[R]``: level-0 ``rows`` whose ancestor at ``level`` has its inner branch
        (it existed when the window opened)."""
        anc = rows
        for lvl in range(self.level):
            anc = pyr.parents(lvl, anc)[0]
        return anc < self.n_done[self.level]


class IncLevel:
    """INS version of :class:`~insconv.models.unet.UNetLevel` (and everything below it).

    ``window``: the :class:`LaggingInner` of this level's inner branch or of a coarser one
    (None: every branch below runs every step).
    """

    def __init__(self, mod: UNetLevel, src: IncOp, name: str) -> None:
        self.level = src.level
        self.window: LaggingInner | None = None
        x = src
        self.pre = []
        for i, b in enumerate(mod.pre_blocks):
            self.pre.append(IncResidualBlock(b, x, f"{name}.pre_blocks.{i}", "pre"))
            x = self.pre[-1].out
        self.inner: IncLevel | None = None
        self.out: IncOp = x
        if mod.inner is None:
            return
        self.down_bn = IncBatchNorm(mod.down_bn, x, f"{name}.down_bn")
        self.down_relu = IncPointwise(mod.down_relu, self.down_bn, f"{name}.down_relu")
        self.down = IncDownConv(mod.down, self.down_relu, f"{name}.down")
        self.inner = IncLevel(mod.inner, self.down, f"{name}.inner")
        self.up_bn = IncBatchNorm(mod.up_bn, self.inner.out, f"{name}.up_bn")
        self.up_relu = IncPointwise(mod.up_relu, self.up_bn, f"{name}.up_relu")
        self.up = IncUpConv(mod.up, self.up_relu, f"{name}.up")
        self.cat = IncConcat((x, self.up), f"{name}.cat")
        h: IncOp = self.cat
        self.post = []
        for i, b in enumerate(mod.post_blocks):
            self.post.append(IncResidualBlock(b, h, f"{name}.post_blocks.{i}", "post"))
            h = self.post[-1].out
        self.out = h

    def __call__(self, ctx: StepContext, x: Msg) -> Msg:
        for b in self.pre:
            x = b(ctx, x)
        if self.inner is None:
            return x
        win = None if self.window is None or ctx.from_empty else self.window
        lags = win is not None and win.level == self.level
        if win is not None and not lags:
            win.add_rows(self.level, x.rows)
        d = self.down(ctx, self.down_relu.after_bn(ctx, x), commit=not lags)
        if not lags:
            h = self.inner(ctx, d)
            skip_rows = win.take_rows(self.level) if win is not None and win.ran else x.rows
            h = self.up(ctx, self.up_relu.after_bn(ctx, h), skip_rows=skip_rows, down_rows=d.rows)
        elif win.collect(ctx, d, x.rows):
            ictx, d = win.run(ctx)
            ctx.commit(self.down, d)
            h = self.inner(ictx, d)
            h = self.up(ictx, self.up_relu.after_bn(ictx, h), skip_rows=win.take_rows(self.level), down_rows=d.rows)
        else:
            h = Msg(self.level, x.rows[:0], x.delta.new_zeros((0, self.up.channels)))
        h = self.cat(ctx, x, h)
        for b in self.post:
            h = b(ctx, h)
        return h


def _walk(obj, seen: set[int], out: list[IncOp]) -> None:
    for v in vars(obj).values():
        items = v if isinstance(v, list) else [v]
        for it in items:
            if isinstance(it, IncOp) and id(it) not in seen:
                seen.add(id(it))
                out.append(it)
            elif isinstance(it, IncResidualBlock | IncLevel):
                _walk(it, seen, out)


class IncrementalNet:
    """Incremental inference of an :class:`InsConvNet` (eval mode, shared weights).

    mode: ``"exact"`` | ``"ins"`` | ``"ins_np"`` (default for :meth:`step`; see
    :mod:`insconv.incremental.layers`). neighbour: per-SSC-layer
    :class:`NeighbourWeights` for ``ins_np`` (missing layers use no propagation).
    up_rule: ``"restrict"`` | ``"siblings"`` (transposed-conv output set in ``ins`` modes).
    coarse_from / coarse_every: levels ``>= coarse_from`` run every ``coarse_every``-th step
    (:meth:`set_coarse_lag`; default: every step).

    API: :meth:`reset` (full forward, fills every cache), :meth:`step` (residual update),
    :meth:`refresh` (full forward of the current scene), :meth:`remove`, :meth:`outputs`,
    :meth:`scene`, :meth:`memory_report`, :meth:`flush` (run a lagging window now).
    """

    def __init__(self, model: InsConvNet, mode: str = "ins",
                 neighbour: dict[str, NeighbourWeights] | None = None, up_rule: str = "restrict",
                 coarse_from: int | None = None, coarse_every: int = 1) -> None:
        if not isinstance(model, InsConvNet):
            raise ValueError(f"model must be an InsConvNet, got {type(model).__name__}")
        self.model = model.eval()
        param = next(model.parameters())
        self.device, self.dtype = param.device, param.dtype
        self._mode = self._check_mode(mode)
        if up_rule not in UP_RULES:
            raise ValueError(f"up_rule must be one of {UP_RULES}, got {up_rule!r}")
        self.up_rule = up_rule
        bb = model.backbone
        self.num_levels = bb.levels
        self.input = IncInput(bb.in_channels)
        self.stem = IncSubMConv(bb.stem, self.input, "backbone.stem")
        self.body = IncLevel(bb.body, self.stem, "backbone.body")
        self.out_bn = IncBatchNorm(bb.out_bn, self.body.out, "backbone.out_bn")
        self.features = IncPointwise(bb.out_relu, self.out_bn, "backbone.out_relu")
        self.features.require_prev()
        self.ops: list[IncOp] = []
        _walk(self, set(), self.ops)
        self.ssc_layers = {op.name: op for op in self.ops if isinstance(op, IncSubMConv)}
        self.stored_ops = [op for op in self.ops if isinstance(op, StoredOp) and op.stored]
        self.set_neighbour_weights(neighbour or {})
        self.last_stats: dict = {}
        self._window: LaggingInner | None = None
        self._clear()
        self.set_coarse_lag(coarse_from, coarse_every)

    # -- configuration ---------------------------------------------------------------------
    @staticmethod
    def _check_mode(mode: str) -> str:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        return mode

    @property
    def mode(self) -> str:
        """Default mode of :meth:`step` (``exact`` | ``ins`` | ``ins_np``)."""
        return self._mode

    @mode.setter
    def mode(self, mode: str) -> None:
        self._mode = self._check_mode(mode)

    def set_mode(self, mode: str) -> None:
        self.mode = mode

    def set_neighbour_weights(self, weights: dict[str, NeighbourWeights]) -> None:
        """Set the ``ins_np`` weights per SSC layer name (unknown names or shapes raise)."""
        for name in weights:
            if name not in self.ssc_layers:
                raise ValueError(f"neighbour weights for unknown SSC layer {name!r}")
        for name, op in self.ssc_layers.items():
            w = weights.get(name)
            if w is not None and tuple(w.weight.shape) != (op.in_channels,):
                raise ValueError(f"neighbour weights of {name}: weight shape {list(w.weight.shape)}, "
                                 f"layer has {op.in_channels} input channels")
            op.neighbour = None if w is None else w.to(self.dtype, self.device)

    @property
    def neighbour_weights(self) -> dict[str, NeighbourWeights]:
        return {n: op.neighbour for n, op in self.ssc_layers.items() if op.neighbour is not None}

    def set_coarse_lag(self, from_level: int | None, every: int = 1) -> None:
        """Run levels ``>= from_level`` (1 .. levels-1) only every ``every``-th :meth:`step`
        (None or ``every = 1``: every step; see :class:`LaggingInner`). A pending window runs
        first (:meth:`flush`)."""
        if from_level is not None and not 1 <= from_level < self.num_levels:
            raise ValueError(f"coarse_from must be in 1..{self.num_levels - 1}, got {from_level}")
        if every < 1:
            raise ValueError(f"coarse_every must be >= 1, got {every}")
        self.flush()
        window = None if from_level is None or every == 1 else LaggingInner(from_level - 1, every)
        level = self.body
        while level is not None:
            level.window = window if window is not None and level.level <= window.level else None
            level = level.inner
        self._window = window

    @property
    def coarse_lag(self) -> tuple[int, int] | None:
        """``(from_level, every)`` of the coarse lag, or None."""
        return None if self._window is None else (self._window.level + 1, self._window.every)

    def flush(self) -> IncrementalOutput | None:
        """Run the lagging coarse levels now on what they have waited for (no input voxels);
        outputs at every site the window touched, None when nothing is pending."""
        if self._window is None or not self._window.pending:
            return None
        empty = torch.zeros(0, 4, dtype=torch.int32, device=self.device)
        return self.step(empty, torch.zeros(0, self.input.channels, dtype=self.dtype), run_coarse=True)

    @property
    def num_sites(self) -> int:
        return self.pyr.levels[0].n

    # -- state -------------------------------------------------------------------------------
    def _clear(self) -> None:
        if self._window is not None:
            self._window.clear()
        self.pyr = Pyramid(self.num_levels, self.device)
        for op in self.stored_ops:
            op.allocate(self.dtype, self.device)
        self._removed = torch.zeros(0, dtype=torch.int64, device=self.device)

    def _check_input(self, coords: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
        coords = check_coords(coords, "coords").to(self.device)
        if not isinstance(feats, Tensor) or feats.dim() != 2 or feats.shape[1] != self.input.channels:
            shape = list(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
            raise ValueError(f"feats must have shape [N, {self.input.channels}], got {shape}")
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"feats has {feats.shape[0]} rows but coords has {coords.shape[0]}")
        if coords.shape[0] > 1:
            keys = torch.sort(pack_keys(coords)).values
            if bool((keys[1:] == keys[:-1]).any()):
                raise ValueError("coords contain duplicate rows: each voxel may appear once per step")
        return coords, feats.to(self.device, self.dtype)

    def _grow(self) -> None:
        for op in self.stored_ops:
            op.cache.resize(self.pyr.levels[op.level].n)

    def _run(self, coords: Tensor, feats: Tensor, mode: str, from_empty: bool,
             recorder: CalibrationRecorder | None) -> IncrementalOutput:
        t0 = time.perf_counter()
        with torch.no_grad():
            self.pyr.begin_step()
            if self._window is not None:
                self._window.ran = False
            rows = self.pyr.add_sites(coords)
            order = torch.argsort(rows)
            rows, feats = rows[order], feats[order]
            self._grow()
            ctx = StepContext(self.pyr, mode, self.up_rule, from_empty, recorder)
            ctx.input_rows = rows
            delta = feats if from_empty else feats - self.input.cache.data[rows]
            x = self.input(ctx, Msg(0, rows, delta))
            x = self.stem(ctx, x)
            x = self.body(ctx, x)
            f = self.features.after_bn(ctx, x)
            win = self._window
            if win is not None and win.pending and not win.ran:  # withhold sites without a coarse branch
                keep = win.complete(self.pyr, f.rows)
                f = Msg(0, f.rows[keep], f.delta[keep])
            feat = f.delta if from_empty else self.features.value_prev(ctx, f.rows) + f.delta
            out = self._heads(f.rows, feat)
            ctx.finish()
            self.pyr.end_step()
        self.last_stats = {"mode": mode, "input_sites": int(rows.numel()), "scene_sites": self.num_sites,
                           "residual_sites": ctx.residual_sites, "level_sites": self.pyr.sizes(),
                           "seconds": time.perf_counter() - t0}
        return out

    def _heads(self, rows: Tensor, feat: Tensor) -> IncrementalOutput:
        logits, emb, unc = self.model.heads(feat)
        return IncrementalOutput(self.pyr.levels[0].coords[rows], rows, logits, emb, unc, feat)

    # -- public API -----------------------------------------------------------------------------
    def reset(self, coords: Tensor, feats: Tensor) -> IncrementalOutput:
        """Full forward of the scene ``coords [N, 4]`` / ``feats [N, C_in]``; replaces all state.
        Returns outputs at every site (rows ``0..N-1`` in the given order)."""
        coords, feats = self._check_input(coords, feats)
        self._clear()
        return self._run(coords, feats, self.mode, True, None)

    def step(self, coords: Tensor, feats: Tensor, mode: str | None = None,
             recorder: CalibrationRecorder | None = None, run_coarse: bool = False) -> IncrementalOutput:
        """Incremental update from new / changed voxels ``coords [K, 4]`` with their new full
        features ``feats [K, C_in]`` (unchanged voxels may be included: zero residual, but
        they join the residual set). New coordinates are added to the scene. Returns outputs
        at the updated sites (the final level-0 residual set). ``recorder`` (exact mode)
        collects neighbour-propagation calibration samples. ``run_coarse``: a coarse lag's
        levels run in this step whatever their schedule (see :meth:`set_coarse_lag`)."""
        mode = self._check_mode(mode or self.mode)
        coords, feats = self._check_input(coords, feats)
        if self.num_sites == 0:
            return self._run(coords, feats, mode, True, None)
        if self._removed.numel():
            keys = pack_keys(coords)
            self._removed = self._removed[~torch.isin(self._removed, keys)]
        if run_coarse and self._window is not None:
            self._window.run_next_step()
        return self._run(coords, feats, mode, False, recorder)

    def remove(self, coords: Tensor) -> int:
        """Mark voxels as gone; they are dropped at the next :meth:`refresh`. Returns how many
        of them are in the scene."""
        coords = check_coords(coords, "coords").to(self.device)
        present = self.pyr.levels[0].sites.lookup(coords) >= 0
        keys = pack_keys(coords[present])
        self._removed = torch.unique(torch.cat([self._removed, keys]))
        return int(present.sum())

    def refresh(self) -> IncrementalOutput:
        """Full forward of the current scene without the removed voxels (rebuilds all state)."""
        coords, feats = self.scene()
        if self._removed.numel():
            keep = ~torch.isin(pack_keys(coords), self._removed)
            coords, feats = coords[keep], feats[keep]
        coords, feats = coords.clone(), feats.clone()
        self._clear()
        if coords.shape[0] == 0:
            return self.outputs()
        return self._run(coords, feats, self.mode, True, None)

    def scene(self) -> tuple[Tensor, Tensor]:
        """Current level-0 coordinates ``[N, 4]`` and input features ``[N, C_in]`` in row order."""
        lv = self.pyr.levels[0]
        return lv.coords, self.input.cache.data

    def outputs(self, rows: Tensor | None = None) -> IncrementalOutput:
        """Current estimate at level-0 ``rows`` (default: every site)."""
        n = self.num_sites
        if rows is None:
            rows = torch.arange(n, device=self.device)
        ctx = StepContext(self.pyr, self.mode, self.up_rule)
        with torch.no_grad():
            if n == 0:
                feat = torch.zeros(0, self.features.channels, dtype=self.dtype, device=self.device)
            else:
                feat = self.features.value_prev(ctx, rows)
            return self._heads(rows, feat)

    def memory_report(self) -> dict:
        """Bytes held by the state: stored layer outputs (allocated capacity), the coordinate
        pyramid, totals and per level-0 voxel."""
        caches = {op.name: op.cache.nbytes for op in self.stored_ops}
        cache_bytes = sum(caches.values())
        geometry = self.pyr.nbytes
        n = max(self.num_sites, 1)
        used_floats = sum(op.cache.n * op.channels for op in self.stored_ops)
        return {
            "sites": self.pyr.sizes(), "stored_layers": len(caches), "cache_bytes": cache_bytes,
            "geometry_bytes": geometry, "total_bytes": cache_bytes + geometry,
            "bytes_per_voxel": (cache_bytes + geometry) / n, "cache_bytes_per_voxel": cache_bytes / n,
            "cache_values_per_voxel": used_floats / n, "dtype": str(self.dtype).replace("torch.", ""),
            "caches": caches,
        }
