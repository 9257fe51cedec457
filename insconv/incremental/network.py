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


class IncLevel:
    """INS version of :class:`~insconv.models.unet.UNetLevel` (and everything below it)."""

    def __init__(self, mod: UNetLevel, src: IncOp, name: str) -> None:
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
        d = self.down(ctx, self.down_relu.after_bn(ctx, x))
        h = self.inner(ctx, d)
        h = self.up(ctx, self.up_relu.after_bn(ctx, h), skip_rows=x.rows, down_rows=d.rows)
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

    API: :meth:`reset` (full forward, fills every cache), :meth:`step` (residual update),
    :meth:`refresh` (full forward of the current scene), :meth:`remove`, :meth:`outputs`,
    :meth:`scene`, :meth:`memory_report`.
    """

    def __init__(self, model: InsConvNet, mode: str = "ins",
                 neighbour: dict[str, NeighbourWeights] | None = None, up_rule: str = "restrict") -> None:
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
        self._clear()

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

    @property
    def num_sites(self) -> int:
        return self.pyr.levels[0].n

    # -- state -------------------------------------------------------------------------------
    def _clear(self) -> None:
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
            feat = self.features.value_prev(ctx, f.rows) + f.delta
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
             recorder: CalibrationRecorder | None = None) -> IncrementalOutput:
        """Incremental update from new / changed voxels ``coords [K, 4]`` with their new full
        features ``feats [K, C_in]`` (unchanged voxels may be included: zero residual, but
        they join the residual set). New coordinates are added to the scene. Returns outputs
        at the updated sites (the final level-0 residual set). ``recorder`` (exact mode)
        collects neighbour-propagation calibration samples."""
        mode = self._check_mode(mode or self.mode)
        coords, feats = self._check_input(coords, feats)
        if self.num_sites == 0:
            return self._run(coords, feats, mode, True, None)
        if self._removed.numel():
            keys = pack_keys(coords)
            self._removed = self._removed[~torch.isin(self._removed, keys)]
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
