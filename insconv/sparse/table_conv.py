"""Convolution over position tables: ``out[o] = sum_k z[t[o, k]] @ W_k`` for tables
``t [n_out, K]`` of input rows (-1 = no input), the form in which the incremental runtime's
convs (INS layers) see their inputs. Three paths by size (:func:`table_conv`): one dense
gather + matmul, one gather of all pairs + a GEMM per offset + one scatter, or the engine's
chunked gather-GEMM-scatter (:func:`insconv.sparse.conv.gather_gemm_scatter`)."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from insconv.sparse.conv import gather_gemm_scatter
from insconv.sparse.kernel_map import KernelMap


def map_from_table(pos: Tensor, n_in: int, n_out: int, identity: int | None = None) -> KernelMap:
    """KernelMap from a table ``pos [n_out, K]`` of input positions (-1 = no pair)."""
    tt = pos.t()
    k_idx, out_idx = (tt >= 0).nonzero(as_tuple=True)
    in_idx = tt[k_idx, out_idx]
    counts = torch.bincount(k_idx, minlength=pos.shape[1]).tolist()
    return KernelMap(in_idx, out_idx, tuple(counts), n_in, n_out, identity)


def cached(cache: dict | None, key: tuple, build: Callable[[], object]):
    """``cache[key]``, built on first use (no cache: built every time)."""
    hit = cache.get(key) if cache is not None else None
    if hit is None:
        hit = build()
        if cache is not None:
            cache[key] = hit
    return hit


def _padded_index(table: Tensor, pad: int) -> Tensor:
    """``table [n, K]`` flattened to ``[n * K]`` with -1 replaced by ``pad``."""
    return torch.where(table >= 0, table, pad).view(-1)


def _pair_counts(tables: list[Tensor]) -> tuple[int, int]:
    """Pairs in ``tables [n_out, K]`` and offsets with at least one pair."""
    per_offset = sum((t >= 0).sum(0) for t in tables)
    return int(per_offset.sum()), int(per_offset.count_nonzero())


def _offset_pairs(tables: list[Tensor], identity: int | None) -> tuple[Tensor, Tensor, list[int], list[int], Tensor]:
    """Pairs of all ``tables [n_out, K]`` sorted by offset, without the first table's
    ``identity`` column: input positions ``[P]``, output positions ``[P]``, the non-empty
    offsets, their pair counts and the group ends of all ``K`` offsets (int32 ``[K]``, for
    ``grouped_mm``); one ``nonzero`` over the tables side by side, offset-major."""
    n_out, k = tables[0].shape
    tt = (torch.cat(tables) if len(tables) > 1 else tables[0]).t().contiguous()  # [K, T * n_out]
    valid = tt >= 0
    if identity is not None:
        valid[identity, :n_out] = False
    kk, o = valid.nonzero(as_tuple=True)
    per_offset = torch.bincount(kk, minlength=k)
    counts = per_offset.tolist()
    ks = [i for i, c in enumerate(counts) if c]
    return (tt.view(-1).index_select(0, kk * tt.shape[1] + o), o.remainder(n_out), ks, [counts[i] for i in ks],
            per_offset.cumsum(0).to(torch.int32))


def _one_grouped_mm(g: Tensor, w: Tensor) -> bool:
    """Whether ``F.grouped_mm`` takes these operands (CPU, float32 / half types, rows of a
    multiple of 16 bytes): one call for all offsets instead of one ``mm`` each (7-10 % less per
    level-0 conv, one-off micro-benchmark)."""
    size = g.element_size()
    return (g.device.type == "cpu" and g.dtype in (torch.float32, torch.bfloat16, torch.float16)
            and (w.shape[1] * size) % 16 == 0 and (w.shape[2] * size) % 16 == 0)


def _pair_conv(z: Tensor, cw: ConvWeight, pairs: tuple, n_out: int, identity: int | None) -> Tensor:
    """One gather of the pairs, the GEMMs of all non-empty offsets (one ``grouped_mm`` where it
    applies, else one ``mm`` per offset), one scatter-add; the ``identity`` offset (``o -> o``)
    is one GEMM on ``z[:n_out]`` straight into the output."""
    in_idx, out_idx, ks, sizes, ends = pairs
    w, w_offsets = cw.stacked(z.dtype), cw.offsets(z.dtype)
    cout = w.shape[2]
    g = z.index_select(0, in_idx)
    if _one_grouped_mm(g, w):
        y = F.grouped_mm(g, w, offs=ends)
    else:
        y = g.new_empty((g.shape[0], cout))
        for gk, yk, k in zip(g.split(sizes), y.split(sizes), ks):
            torch.mm(gk, w_offsets[k], out=yk)
    out = z.new_zeros((n_out, cout)) if identity is None else z[:n_out] @ w_offsets[identity]
    return out.index_add_(0, out_idx, y)


DENSE_WASTE_LIMIT = 1 << 22
"""Wasted multiply-adds (absent pairs x C_in x C_out) up to which a conv is one dense matmul."""
ABSENT_WEIGHT_LIMIT = 1 << 14
"""Weights of absent offsets (``(K - non-empty offsets) x C_in x C_out``) a dense matmul may
read per GEMM the pair path would run (one per non-empty offset, plus its gather and
scatter): tiny residual sets at the coarse levels touch a few of the 27 offsets, and reading
all 27 weight slices (4-5 MB there) costs more than a few small GEMMs."""
FEW_ROWS = 8
"""Output rows up to which the dense matmul reads the weight as ``[C_out, K * C_in]``: for a
handful of rows ``x @ W`` costs 1.2-2.5x ``F.linear(x, W^T)`` on CPU (one-off, M = 1-6,
C = 96-192, weights not in cache); deep levels' residual sets are that small."""
PAIR_CONV_MAX_PAIRS = 1 << 17
"""Pairs up to which a conv on a residual set gathers all its pairs at once (larger: the
engine's chunked plans)."""
FULL_PASS_MAX_PAIRS = 1 << 12
"""The same limit in a pass from an empty state (reset / refresh): there every site is an
output and the engine's neighbour-pattern groups (GEMMs over several offsets at once) beat one
GEMM per offset (one-off paired A/B, m32 on the 144 k-voxel 2 cm bench scene, together with
the single-copy commit of a full pass: reset 3.89 -> 3.55 s, median of 4; a plain full forward
3.27 s)."""


class ConvWeight:
    """A conv weight ``[K, C_in, C_out]`` (shared with the model) and, on demand per dtype,
    its detached stacked form, its per-offset views ``K x [C_in, C_out]`` and its
    ``[C_out, K * C_in]`` layout for :data:`FEW_ROWS` matmuls (a copy), rebuilt when the
    weight changes (in place, or moved)."""

    def __init__(self, weight: Tensor) -> None:
        self.weight = weight
        self._layouts: dict[tuple[str, torch.dtype], tuple[tuple, object]] = {}

    def _layout(self, kind: str, dtype: torch.dtype, build: Callable[[Tensor], object]):
        key = (self.weight._version, self.weight.data_ptr(), self.weight.device)
        hit = self._layouts.get((kind, dtype))
        if hit is None or hit[0] != key:
            hit = (key, build(self.weight.detach().to(dtype)))
            self._layouts[(kind, dtype)] = hit
        return hit[1]

    def stacked(self, dtype: torch.dtype) -> Tensor:
        """The weight ``[K, C_in, C_out]`` in ``dtype``, detached and contiguous (``grouped_mm``)."""
        return self._layout("stacked", dtype, lambda w: w.contiguous())

    def offsets(self, dtype: torch.dtype) -> tuple[Tensor, ...]:
        """Per-offset weights ``K x [C_in, C_out]`` (views of :meth:`stacked`)."""
        return self._layout("offsets", dtype, lambda w: tuple(self.stacked(dtype).unbind(0)))

    def transposed(self, dtype: torch.dtype) -> Tensor:
        """The weight as ``[C_out, K * C_in]`` (contiguous copy)."""
        def build(w: Tensor) -> Tensor:
            k, cin, cout = w.shape
            return w.permute(2, 0, 1).reshape(cout, k * cin).contiguous()

        return self._layout("transposed", dtype, build)


def table_conv(z: Tensor, weight: Tensor | ConvWeight, tables: list[Tensor], identity: int | None = None,
               cache: dict | None = None, max_pairs: int = PAIR_CONV_MAX_PAIRS) -> Tensor:
    """``out[o] = sum_t sum_k z[t[o, k]] @ W_k`` over position tables ``t [n_out, K]`` into
    ``z [N, C_in]`` (-1 = no input); weight ``[K, C_in, C_out]`` (or its :class:`ConvWeight`).

    Three paths by size: a dense gather ``[n_out, K * C_in]`` and one matmul while the absent
    pairs cost at most :data:`DENSE_WASTE_LIMIT` multiply-adds and the absent offsets'
    weights at most :data:`ABSENT_WEIGHT_LIMIT` per GEMM saved; up to
    ``max_pairs`` pairs (:data:`PAIR_CONV_MAX_PAIRS`; :data:`FULL_PASS_MAX_PAIRS` in passes from
    an empty state) one gather of the pairs, the GEMMs of the non-empty offsets (one
    ``grouped_mm`` where it applies, :func:`_pair_conv`) and one scatter-add (measured 1.5-3x
    faster than the engine on residual sets); above it
    (full passes) the engine's chunked gather-GEMM-scatter. ``identity``: the first table's
    centre column is ``o -> o`` (``z[o]`` for ``o < n_out``). ``cache``: per-table index
    structures and maps (kept by the caller with the tables), shared by the layers of a
    residual set.
    """
    n_out, k = tables[0].shape
    cin, n_in = z.shape[1], z.shape[0]
    cw = weight if isinstance(weight, ConvWeight) else ConvWeight(weight)
    w = cw.weight.to(z.dtype)
    if n_out == 0:
        return z.new_zeros((0, w.shape[2]))
    tkey = tuple(id(t) for t in tables)
    n_pairs, n_offsets = cached(cache, ("n_pairs", *tkey), lambda: _pair_counts(tables))
    per_offset = cin * w.shape[2]
    if ((n_out * k - n_pairs) * per_offset <= DENSE_WASTE_LIMIT
            and (k - n_offsets) * per_offset <= ABSENT_WEIGHT_LIMIT * (n_offsets + 2)):
        zp = torch.cat([z, z.new_zeros((1, cin))])
        g = None
        for t in tables:
            gi = zp.index_select(0, cached(cache, ("padded", id(t), n_in), lambda t=t: _padded_index(t, n_in)))
            g = gi if g is None else g.add_(gi)
        if n_out <= FEW_ROWS:
            return F.linear(g.view(n_out, k * cin), cw.transposed(z.dtype))
        return g.view(n_out, k * cin) @ w.reshape(k * cin, -1)
    if n_pairs <= max_pairs:
        pairs = cached(cache, ("pairs", *tkey, identity), lambda: _offset_pairs(tables, identity))
        return _pair_conv(z, cw, pairs, n_out, identity)
    out = None
    for i, t in enumerate(tables):
        ident = identity if i == 0 and n_in == n_out else None
        kmap = cached(cache, (id(t), n_in, ident), lambda t=t, ident=ident: map_from_table(t, n_in, n_out, ident))
        o = gather_gemm_scatter(z, w, kmap)
        out = o if out is None else out + o
    return out
