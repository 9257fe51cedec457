"""Sparse convolution with autograd: output rows grouped by neighbour pattern, gather + GEMM.

For every kernel offset ``k`` with pairs ``(i, o)``: ``out[o] += feats[i] @ weight[k]``.

Execution plan (built once per :class:`KernelMap` and cached on it). Output rows are grouped
by their *pattern*, the set of offsets they have a pair in. On surfaces a few dozen patterns
cover almost every row, so for a group with pattern ``(k_1..k_s)`` the conv is one dense
GEMM: the gathered input rows ``[n, s * C_in]`` (an im2col holding only existing pairs)
times the stacked weights ``weight[k_1..k_s]`` ``[s * C_in, C_out]``, written straight into
the output. There is no scatter-add and every product is a real pair. Rows of rare patterns
(groups below :data:`MIN_GROUP_ROWS`) take the per-offset path: one gather of all their pairs
(offset-major), one GEMM per offset, one scatter-add. A final row permutation restores the
map's output order.

The backward pass uses the plan of the transposed map (for a full submanifold map that is
the same plan with mirrored offsets, free): one im2col gather of ``grad_out`` per chunk feeds
both ``dx`` (the transposed conv) and ``dW``.

Determinism: the plan, the chunking and the summation order depend only on the map and the
shapes, never on the thread count. BLAS libraries are the one place where work is split by
thread in ways that change rounding (MKL re-blocks long reductions by thread count; oneDNN's
bf16 kernels differ on row tails), so every GEMM keeps to shapes measured to be thread-count
invariant (:data:`CPU_MAX_REDUCTION`, :data:`CPU_HALF_MAX_REDUCTION`) and longer reductions
run as a fixed sequence of calls. On CUDA the scatter-add runs per offset, so it never sees a
repeated row (one row per offset) and no result depends on the order of atomic adds; the CPU
scatter-add adds repeated rows in index order, so there one call covers all offsets.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import torch
from torch import Tensor

from insconv.sparse.kernel_map import KernelMap, _pattern_dtype

MIN_GROUP_ROWS = 128
"""Patterns with fewer output rows go through the per-offset path (one-off A/B in one process,
best of 8 - 512 and all-per-offset: the main job's training step 10 % faster than at 32, SSC
fwd + bwd on the 200k-voxel room 4-17 % faster; the bench figure is docs/BENCHMARKS.md,
"Training step")."""
MIN_PLAN_PAIRS = 4096
"""Maps with fewer pairs skip pattern grouping (the plan would cost more than it saves)."""
MAX_PATTERN_OFFSETS = 62
"""Pattern grouping needs one bit per offset in an int64 (k <= 3 kernels; k = 5 is per-offset)."""
CPU_CHUNK_BYTES = 1 << 22
"""Bytes of one gathered chunk on CPU (measured best of 512 KiB - 4 MiB on the reference room)."""
CUDA_CHUNK_BYTES = 1 << 28
CPU_MAX_REDUCTION = 768
"""Longest reduction per fp32 / fp64 BLAS call on CPU, for GEMMs of >= 16 rows and >= 2 columns.

MKL chooses its reduction blocking by thread count once a reduction exceeds several hundred
terms (measured on this project's machine: results differ between 1 and 2 threads from 864
terms up), and splits even short reductions of GEMMs with very few rows or one column. Below
these limits results are identical for any thread count; longer reductions run as a fixed
sequence of calls."""
CPU_MAX_REDUCTION_FEW_ROWS = 64
"""The same for GEMMs with fewer than 16 rows or a single column."""
CPU_HALF_MAX_REDUCTION = 576
"""bf16 / fp16 GEMMs (oneDNN) are thread-count invariant when their row count is a multiple of
:data:`CPU_HALF_ROW_MULTIPLE` and the reduction is at most this long (measured); other half
precision GEMMs are computed in fp32."""
CPU_HALF_ROW_MULTIPLE = 64
WORKSPACE_MAX_BYTES = 1 << 30
"""Largest plan-order output kept as a reusable per-thread CPU workspace (avoids page faults)."""
PAIR_WORKSPACE_MAX_BYTES = 1 << 26
"""The same for the gathered rows and products of the per-offset pairs (three such buffers;
larger ones are allocated per call, so big scenes do not keep them resident)."""


@dataclass
class _Group:
    offsets: Tensor  # int64 [s]: weight offset of each im2col column block
    s: int
    row_start: int  # first plan row of the group
    rows: int
    gidx_start: int  # gidx[gidx_start : gidx_start + rows * s]: the group's im2col index


@dataclass
class _Plan:
    n_in: int
    n_out: int
    kernel_volume: int
    groups: list[_Group]
    gidx: Tensor  # input row of each grouped pair, row-major im2col order
    rows: Tensor | None  # output row of each plan row (None: plan order = map order)
    inv: Tensor | None  # plan row of each output row
    dense_rows: int  # plan rows [0, dense_rows) are grouped, the rest go per offset
    left_in: Tensor  # per-offset pairs of the remaining rows, CSR by offset ...
    left_out: Tensor  # ... their output as position among the remaining rows ...
    left_out_rows: Tensor  # ... and as output row of the map
    left_slices: list[tuple[int, int, int]]  # (weight offset, start, end)
    _chunk_cache: dict = field(default_factory=dict, repr=False)

    def chunks(self, gi: int, step: int) -> list[tuple[Tensor, int, int, Tensor | None]]:
        """Chunks of group ``gi`` at ``step`` rows: (gather index, first plan row, rows,
        output rows of the map or None). Cached: the hot loops only slice buffers."""
        key = (gi, step)
        out = self._chunk_cache.get(key)
        if out is None:
            g = self.groups[gi]
            out = []
            for a in range(0, g.rows, step):
                r = min(step, g.rows - a)
                lo, first = g.gidx_start + a * g.s, g.row_start + a
                rows = None if self.rows is None else self.rows[first : first + r]
                out.append((self.gidx[lo : lo + r * g.s], first, r, rows))
            self._chunk_cache[key] = out
        return out

    def mirrored(self) -> _Plan:
        """The plan of the transposed map of a symmetric (full submanifold) map.

        Offset k of the transpose holds the pairs of offset K-1-k, so the rows, groups and
        gather indices are the same and only the weight offsets are mirrored.
        """
        last = self.kernel_volume - 1
        groups = [_Group(last - g.offsets, g.s, g.row_start, g.rows, g.gidx_start) for g in self.groups]
        slices = [(last - k, s, e) for k, s, e in self.left_slices]
        return _Plan(self.n_in, self.n_out, self.kernel_volume, groups, self.gidx, self.rows,
                     self.inv, self.dense_rows, self.left_in, self.left_out, self.left_out_rows, slices)


def _index_dtype(n: int, device: torch.device) -> torch.dtype:
    # int32 gather indices halve index traffic on CPU; index_select accepts both.
    return torch.int32 if device.type == "cpu" and n < 2**31 else torch.int64


def _slices(counts) -> list[tuple[int, int, int]]:
    out, start = [], 0
    for k, c in enumerate(counts):
        if c:
            out.append((k, start, start + c))
        start += c
    return out


def _build_plan(kmap: KernelMap) -> _Plan:
    dev = kmap.device
    kv, n_out, p = kmap.kernel_volume, kmap.n_out, kmap.num_pairs
    idt = _index_dtype(max(kmap.n_in, n_out), dev)
    table = kmap._cache.pop("table", None)
    pattern = kmap._cache.pop("pattern", None)
    if p < MIN_PLAN_PAIRS or kv > MAX_PATTERN_OFFSETS or n_out == 0:
        return _Plan(kmap.n_in, n_out, kv, [], kmap.in_idx.new_zeros(0, dtype=idt), None, None, 0,
                     kmap.in_idx.to(idt), kmap.out_idx, kmap.out_idx, kmap.offset_slices())
    if table is None:  # rebuild the neighbour table [K, n_out] from the pairs
        k_of_pair = kmap.offset_of_pairs()
        table = torch.full((kv * n_out,), -1, dtype=torch.int32, device=dev)
        table[k_of_pair * n_out + kmap.out_idx] = kmap.in_idx.to(torch.int32)
        table = table.view(kv, n_out)
    if pattern is None:
        pattern = torch.zeros(n_out, dtype=_pattern_dtype(kv), device=dev)
        for k in range(kv):
            pattern.add_(table[k] >= 0, alpha=1 << k)
    sorted_pattern, order = torch.sort(pattern, stable=True)
    patterns, sizes = torch.unique_consecutive(sorted_pattern, return_counts=True)
    dense = (sizes >= MIN_GROUP_ROWS) & (patterns != 0)
    row_dense = torch.repeat_interleave(dense, sizes)
    rows = torch.cat([order[row_dense], order[~row_dense]]).to(idt)
    dense_rows = int(row_dense.sum())
    flat_table = table.reshape(-1)
    cdt = torch.int32 if kv * n_out < 2**31 else torch.int64
    specs = []
    for pat, size in zip(patterns[dense].tolist(), sizes[dense].tolist()):
        specs.append(([k for k in range(kv) if (pat >> k) & 1], size))
    total = sum(size * len(offs) for offs, size in specs)
    gidx = torch.empty(total, dtype=table.dtype, device=dev)
    groups: list[_Group] = []
    row_start = gidx_start = 0
    for offs, size in specs:
        offsets = torch.tensor(offs, dtype=torch.int64, device=dev)
        # row-major im2col index: entry (r, j) is table[offs[j], rows[row_start + r]]
        cells = rows[row_start : row_start + size, None].to(cdt) + (offsets * n_out).to(cdt)[None, :]
        end = gidx_start + size * len(offs)
        torch.index_select(flat_table, 0, cells.view(-1), out=gidx[gidx_start:end])
        groups.append(_Group(offsets, len(offs), row_start, size, gidx_start))
        row_start += size
        gidx_start = end
    gidx = gidx.to(idt)
    left_rows = rows[dense_rows:]
    tl = table.index_select(1, left_rows)  # [K, rest]
    ins, outs, counts = [], [], []
    for k in range(kv):
        o = (tl[k] >= 0).nonzero().squeeze(1)
        outs.append(o)
        ins.append(tl[k].index_select(0, o))
        counts.append(o.numel())
    left_out = torch.cat(outs)
    inv = torch.empty_like(rows)
    inv[rows] = torch.arange(n_out, dtype=idt, device=dev)
    return _Plan(kmap.n_in, n_out, kv, groups, gidx, rows, inv, dense_rows,
                 torch.cat(ins).to(idt), left_out, left_rows[left_out], _slices(counts))


def conv_plan(kmap: KernelMap) -> _Plan:
    """The execution plan of ``kmap`` (built on first use, then cached on the map)."""
    plan = kmap._cache.get("plan")
    if plan is None:
        origin = kmap._cache.get("transpose_of")
        src = origin() if origin is not None else None
        if src is not None and src._cache.get("symmetric"):
            plan = conv_plan(src).mirrored()
        else:
            plan = _build_plan(kmap)
        kmap._cache["plan"] = plan
    return plan


def _is_half(dtype: torch.dtype) -> bool:
    return dtype in (torch.bfloat16, torch.float16)


def _mm(a: Tensor, b: Tensor, out: Tensor, accumulate: bool = False) -> None:
    """``out (+)= a @ b`` with results independent of the thread count.

    The reduction is split into a fixed sequence of blocks (see :data:`CPU_MAX_REDUCTION`);
    half-precision products whose shape is not known to be thread-count invariant are computed
    in fp32. ``out`` may be wider than ``a`` / ``b`` (fp32 accumulation of bf16 products).
    """
    rows, kdim, cols = a.shape[0], a.shape[1], b.shape[1]
    if (not accumulate and kdim <= CPU_MAX_REDUCTION and rows >= 16 and cols >= 2
            and a.dtype in (torch.float32, torch.float64) and out.dtype == a.dtype):
        torch.mm(a, b, out=out)  # the common case: one call
        return
    if kdim == 0 or rows == 0:
        if not accumulate:
            out.zero_()
        return
    if a.device.type != "cpu":
        step = kdim  # cuBLAS results do not depend on a host thread count
    elif _is_half(a.dtype):
        if rows % CPU_HALF_ROW_MULTIPLE or cols < 2:
            a, b = a.float(), b.float()
            step = CPU_MAX_REDUCTION if rows >= 16 and cols >= 2 else CPU_MAX_REDUCTION_FEW_ROWS
        else:
            step = CPU_HALF_MAX_REDUCTION
    else:
        step = CPU_MAX_REDUCTION if rows >= 16 and cols >= 2 else CPU_MAX_REDUCTION_FEW_ROWS
    same = out.dtype == a.dtype
    for s in range(0, kdim, step):
        e = min(s + step, kdim)
        ab, bb = (a, b) if e - s == kdim else (a[:, s:e], b[s:e])
        if same:
            if s == 0 and not accumulate:
                torch.mm(ab, bb, out=out)
            else:
                out.addmm_(ab, bb)
        elif s == 0 and not accumulate:
            out.copy_(torch.mm(ab, bb))
        else:
            out.add_(torch.mm(ab, bb))


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if _is_half(dtype) else dtype


def _chunk_rows(width: int, dtype: torch.dtype, device: torch.device) -> int:
    """Rows per chunk: the gathered chunk fills the byte budget."""
    budget = CPU_CHUNK_BYTES if device.type == "cpu" else CUDA_CHUNK_BYTES
    rows = max(16, budget // (max(width, 1) * dtype.itemsize))
    if device.type == "cpu" and _is_half(dtype):
        rows = max(CPU_HALF_ROW_MULTIPLE, rows - rows % CPU_HALF_ROW_MULTIPLE)
    return rows


HOST_PARALLEL_MIN_FLOP = 1 << 28
"""fp32 / fp64 plan executions of at least this many FLOP (2 x multiply-adds) run their
pattern groups on several host threads on CPU (below it the hand-off costs more than it
saves; the training steps of the small model stay below it)."""

_host_pool: dict[int, ThreadPoolExecutor] = {}
os.register_at_fork(after_in_child=_host_pool.clear)  # a forked child has none of the threads


def _host_parts(plan: _Plan, cin: int, cout: int, feats: Tensor) -> list[list[int]] | None:
    """Pattern groups split into contiguous parts of about equal work, one per intra-op thread,
    or None to run them in the calling thread.

    Why: the groups' GEMMs are too small for MKL to use a second core well (measured: the
    2-thread forward was barely faster than the 1-thread one), while independent groups on
    separate cores scale. Each part runs its GEMMs single-threaded, so every product is
    computed exactly as at 1 thread: results stay bitwise equal for any thread count. Half
    precision keeps oneDNN's own threading (it scales; single-threaded parts measured slower).
    """
    threads = torch.get_num_threads()
    if feats.device.type != "cpu" or _is_half(feats.dtype) or threads < 2 or len(plan.groups) < 2:
        return None
    work = [g.rows * g.s for g in plan.groups]
    if 2 * sum(work) * cin * cout < HOST_PARALLEL_MIN_FLOP:
        return None
    parts: list[list[int]] = [[] for _ in range(threads)]
    total, acc = sum(work), 0
    for gi, w in enumerate(work):
        parts[min(threads - 1, acc * threads // total)].append(gi)
        acc += w
    parts = [p for p in parts if p]
    return parts if len(parts) > 1 else None


def _on_host_threads(tasks: list) -> None:
    """Run ``tasks`` (callables) on a pool of host threads, each with single-threaded torch
    ops and without autograd (grad mode is per thread; plan execution never records a graph),
    and restore the caller's intra-op thread count afterwards."""
    threads = torch.get_num_threads()
    pool = _host_pool.get(len(tasks))
    if pool is None:
        pool = _host_pool[len(tasks)] = ThreadPoolExecutor(len(tasks), thread_name_prefix="insconv-conv")

    def single(task):
        torch.set_num_threads(1)
        with torch.no_grad():
            task()

    try:
        for f in [pool.submit(single, t) for t in tasks]:
            f.result()
    finally:
        torch.set_num_threads(threads)


_workspace = threading.local()


def _scratch(slot: str, n: int, c: int, dtype: torch.dtype, device: torch.device,
             max_bytes: int = WORKSPACE_MAX_BYTES) -> Tensor:
    """``[n, c]`` scratch (plan-order results, gathered pair rows, their products): a reused
    per-thread buffer per ``slot`` and dtype on CPU.

    Fresh multi-megabyte CPU allocations are paid in page faults on every call; CUDA has a
    caching allocator already.
    """
    size = n * c
    nbytes = size * dtype.itemsize
    if device.type != "cpu" or nbytes > max_bytes:
        return torch.empty(n, c, dtype=dtype, device=device)
    store = getattr(_workspace, "buffers", None)
    if store is None:
        store = _workspace.buffers = {}
    buf = store.get((slot, dtype))
    if buf is None or buf.numel() < size:
        buf = store[(slot, dtype)] = torch.empty(size, dtype=dtype)
    return buf[:size].view(n, c)


def release_workspace() -> None:
    """Free this thread's CPU scratch buffers (they are rebuilt on the next conv)."""
    _workspace.buffers = {}


def _run_groups(feats: Tensor, weight: Tensor, plan: _Plan, outp: Tensor, group_ids) -> None:
    """The dense pattern groups ``group_ids`` of :func:`_run`, written into their plan rows of
    ``outp`` (disjoint for distinct groups, so groups may run on different host threads)."""
    cin, cout = weight.shape[1], weight.shape[2]
    dev, dt = feats.device, feats.dtype
    half_cpu = _is_half(dt) and dev.type == "cpu"
    gbuf = None
    for gi in group_ids:
        g = plan.groups[gi]
        width = g.s * cin
        wg = weight.index_select(0, g.offsets).reshape(width, cout)
        step = _chunk_rows(width, dt, dev)
        span = min(step, g.rows)
        if half_cpu:  # half GEMMs run on whole multiples of 64 rows
            span += -span % CPU_HALF_ROW_MULTIPLE
        if gbuf is None or gbuf.numel() < span * width:
            gbuf = torch.zeros(span * width, dtype=dt, device=dev)
        full = gbuf[: step * width] if step <= span else None
        for idx, first, r, _ in plan.chunks(gi, step):
            buf = full if r == step else gbuf[: r * width]
            torch.index_select(feats, 0, idx, out=buf.view(r * g.s, cin))
            if half_cpu and r % CPU_HALF_ROW_MULTIPLE:
                # pad to whole row blocks; the extra rows hold stale (finite) data and are dropped
                rp = r + (-r % CPU_HALF_ROW_MULTIPLE)
                res = torch.empty(rp, cout, dtype=dt, device=dev)
                _mm(gbuf[: rp * width].view(rp, width), wg, res)
                outp[first : first + r] = res[:r]
            else:
                _mm(buf.view(r, width), wg, outp[first : first + r])


def _gather(src: Tensor, idx: Tensor, slot: str) -> Tensor:
    """``src[idx]`` into the scratch buffer ``slot``."""
    out = _scratch(slot, idx.shape[0], src.shape[1], src.dtype, src.device, PAIR_WORKSPACE_MAX_BYTES)
    torch.index_select(src, 0, idx, out=out)
    return out


def _offset_products(rows: Tensor, weight: Tensor, slices: list[tuple[int, int, int]], dtype: torch.dtype) -> Tensor:
    """``rows[s:e] @ weight[k]`` for every ``(k, s, e)`` of ``slices``: ``[P, C_out]`` in ``dtype``.

    The rows of all offsets are gathered once (offset-major) and scattered by
    :func:`_scatter_pairs`; only the GEMMs run per offset.
    """
    out = _scratch("pair_products", rows.shape[0], weight.shape[2], dtype, rows.device, PAIR_WORKSPACE_MAX_BYTES)
    for k, s, e in slices:
        _mm(rows[s:e], weight[k].contiguous(), out[s:e])
    return out


def _scatter_pairs(acc: Tensor, out_rows: Tensor, products: Tensor, slices: list[tuple[int, int, int]]) -> None:
    """``acc[out_rows[p]] += products[p]`` for the offset-major pairs of ``slices``.

    CPU: one ``index_add_``, which adds repeated rows in index order, i.e. each output row's
    terms in offset order, as one scatter per offset would. CUDA: one scatter per offset (no
    repeated row within one), so no result depends on the order of atomic adds.
    """
    if acc.device.type == "cpu":
        acc.index_add_(0, out_rows, products)
        return
    for _, s, e in slices:
        acc.index_add_(0, out_rows[s:e], products[s:e])


def _run(feats: Tensor, weight: Tensor, plan: _Plan) -> Tensor:
    """Plan execution: ``[n_in, C_in] -> [n_out, C_out]`` (no autograd, dtype of ``feats``).

    ``weight`` ``[K, C_in, C_out]`` may be a non-contiguous view (the transposed weights of
    the backward pass): only small per-group copies of it are made.
    """
    cin, cout = weight.shape[1], weight.shape[2]
    dev, dt = feats.device, feats.dtype
    if cin == 0 or cout == 0 or plan.n_in == 0 or plan.n_out == 0:
        return torch.zeros(plan.n_out, cout, dtype=dt, device=dev)
    if plan.rows is None:
        outp = None
    else:
        outp = _scratch("plan_order", plan.n_out, cout, dt, dev)
    parts = _host_parts(plan, cin, cout, feats)
    if parts is None:
        _run_groups(feats, weight, plan, outp, range(len(plan.groups)))
    else:
        _on_host_threads([lambda gis=gis: _run_groups(feats, weight, plan, outp, gis) for gis in parts])
    if plan.dense_rows < plan.n_out:
        acc_dt = _acc_dtype(dt)
        n_left = plan.n_out - plan.dense_rows
        if plan.rows is None and acc_dt == dt:
            acc = out = torch.zeros(plan.n_out, cout, dtype=dt, device=dev)
        else:
            acc = torch.zeros(n_left, cout, dtype=acc_dt, device=dev)
        rows_in = _gather(feats, plan.left_in, "pair_rows")
        _scatter_pairs(acc, plan.left_out, _offset_products(rows_in, weight, plan.left_slices, acc_dt),
                       plan.left_slices)
        if plan.rows is None:
            return acc.to(dt)
        outp[plan.dense_rows :] = acc
    out = torch.empty(plan.n_out, cout, dtype=dt, device=dev)
    torch.index_select(outp, 0, plan.inv, out=out)
    return out


def _backward(
    feats: Tensor, grad_out: Tensor, weight: Tensor, plan_t: _Plan, need_dx: bool, need_dw: bool
) -> tuple[Tensor | None, Tensor | None]:
    """Gradients of ``out = conv(feats, weight)`` from the plan of the *transposed* map.

    One gather of ``grad_out`` in im2col form per chunk feeds both products:
    ``dx = im2col(grad_out) @ stack(W^T)`` (the transposed conv) and, since a row ``u`` of
    that plan is an input row of the forward map, ``dW[k] += feats[u]^T im2col_k(grad_out)``.
    dW accumulates in float32 for bf16 / fp16 (the caller casts it).
    """
    cin, cout = weight.shape[1], weight.shape[2]
    dev, dt = feats.device, feats.dtype
    acc_dt = _acc_dtype(dt)
    half_cpu = _is_half(dt) and dev.type == "cpu"
    kv = plan_t.kernel_volume
    wt = weight.transpose(1, 2)  # [K, C_out, C_in]: the weights of the transposed conv
    gw = torch.zeros(kv, cin, cout, dtype=acc_dt, device=dev) if need_dw else None
    gw_t = torch.zeros(kv, cout, cin, dtype=acc_dt, device=dev) if need_dw else None  # groups
    dx = None
    if cin == 0 or cout == 0 or plan_t.n_in == 0 or plan_t.n_out == 0:
        if need_dx:
            dx = torch.zeros(plan_t.n_out, cin, dtype=dt, device=dev)
        return dx, gw
    outp = None
    if need_dx and plan_t.rows is not None:
        outp = _scratch("plan_order", plan_t.n_out, cin, dt, dev)
    gbuf = xbuf = None
    for gi, g in enumerate(plan_t.groups):
        width = g.s * cout
        wg = wt.index_select(0, g.offsets).reshape(width, cin) if need_dx else None
        # dW stack of the group: [C_in, width] (GEMM rows = C_in, measured faster) unless C_in
        # is tiny, then [width, C_in] (few-row GEMMs would need short reduction blocks)
        wide = cin >= 16
        stack = None
        if need_dw:
            stack = torch.zeros((cin, width) if wide else (width, cin), dtype=acc_dt, device=dev)
        step = _chunk_rows(width, dt, dev)
        span = min(step, g.rows)
        if half_cpu:
            span += -span % CPU_HALF_ROW_MULTIPLE
        if gbuf is None or gbuf.numel() < span * width:
            gbuf = torch.zeros(span * width, dtype=dt, device=dev)
        if need_dw and (xbuf is None or xbuf.numel() < span * cin):
            xbuf = torch.empty(span * cin, dtype=dt, device=dev)
        for idx, first, r, out_rows in plan_t.chunks(gi, step):
            rows = slice(first, first + r)
            torch.index_select(grad_out, 0, idx, out=gbuf[: r * width].view(r * g.s, cout))
            cols = gbuf[: r * width].view(r, width)
            if need_dx:
                if half_cpu and r % CPU_HALF_ROW_MULTIPLE:
                    rp = r + (-r % CPU_HALF_ROW_MULTIPLE)
                    res = torch.empty(rp, cin, dtype=dt, device=dev)
                    _mm(gbuf[: rp * width].view(rp, width), wg, res)
                    outp[rows] = res[:r]
                else:
                    _mm(cols, wg, outp[rows])
            if need_dw:
                xr = xbuf[: r * cin].view(r, cin)
                torch.index_select(feats, 0, out_rows, out=xr)
                ca, xa = (cols.float(), xr.float()) if _is_half(dt) else (cols, xr)
                if wide:  # [C_in, width] += feats rows^T @ im2col
                    _mm(xa.t(), ca, stack, accumulate=True)
                else:  # [width, C_in] += im2col^T @ feats rows
                    _mm(ca.t(), xa, stack, accumulate=True)
        if need_dw:
            if wide:
                gw.index_add_(0, g.offsets, stack.view(cin, g.s, cout).transpose(0, 1).contiguous())
            else:
                gw_t.index_add_(0, g.offsets, stack.view(g.s, cout, cin))
    acc = None
    if need_dx and plan_t.dense_rows < plan_t.n_out:
        n_left = plan_t.n_out - plan_t.dense_rows
        if plan_t.rows is None and acc_dt == dt:
            acc = torch.zeros(plan_t.n_out, cin, dtype=dt, device=dev)
        else:
            acc = torch.zeros(n_left, cin, dtype=acc_dt, device=dev)
    if plan_t.left_slices:
        g_left = _gather(grad_out, plan_t.left_in, "pair_rows")
        if need_dx:
            _scatter_pairs(acc, plan_t.left_out, _offset_products(g_left, wt, plan_t.left_slices, acc_dt),
                           plan_t.left_slices)
        if need_dw:
            x_left = _gather(feats, plan_t.left_out_rows, "pair_inputs").to(acc_dt)
            g_left = g_left.to(acc_dt)
            for k, s, e in plan_t.left_slices:
                x_rows, g32 = x_left[s:e], g_left[s:e]
                if cin >= 16 or cin >= cout:  # the long reduction wants the larger side as GEMM rows
                    _mm(x_rows.t(), g32, gw[k], accumulate=True)
                else:
                    tmp = torch.zeros(cout, cin, dtype=acc_dt, device=dev)
                    _mm(g32.t(), x_rows, tmp, accumulate=True)
                    gw[k] += tmp.t()
    if need_dw:
        gw += gw_t.transpose(1, 2)
    if need_dx:
        if plan_t.rows is None:
            dx = acc.to(dt)
        else:
            if acc is not None:
                outp[plan_t.dense_rows :] = acc
            dx = torch.empty(plan_t.n_out, cin, dtype=dt, device=dev)
            torch.index_select(outp, 0, plan_t.inv, out=dx)
    return dx, gw


def _check(feats: Tensor, weight: Tensor, kmap: KernelMap) -> None:
    if not isinstance(feats, Tensor) or not isinstance(weight, Tensor):
        raise ValueError("feats and weight must be torch.Tensors")
    if weight.dim() != 3 or weight.shape[0] != kmap.kernel_volume:
        raise ValueError(
            f"weight must have shape [K={kmap.kernel_volume}, C_in, C_out], got {list(weight.shape)}"
        )
    if feats.dim() != 2 or feats.shape[1] != weight.shape[1]:
        raise ValueError(f"feats [N, C_in={weight.shape[1]}] expected, got {list(feats.shape)}")
    if feats.shape[0] != kmap.n_in:
        raise ValueError(f"feats has {feats.shape[0]} rows but the kernel map expects {kmap.n_in} inputs")
    if feats.device != weight.device or feats.device != kmap.in_idx.device:
        raise ValueError(
            f"feats ({feats.device}), weight ({weight.device}) and kernel map ({kmap.in_idx.device}) "
            "must be on one device"
        )
    if not feats.dtype.is_floating_point:
        raise ValueError(f"feats must be floating point, got {feats.dtype}")


def gather_gemm_scatter(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """``out [n_out, C_out] = sum_k scatter(gather(feats, in_k) @ weight[k], out_k)`` (no autograd).

    bf16 products accumulate in float32 inside each GEMM; the result has the dtype of ``feats``.
    """
    w = weight.to(feats.dtype)
    return _run(feats.contiguous(), w, conv_plan(kmap))


def weight_gradient(feats: Tensor, grad_out: Tensor, kmap: KernelMap, kernel_volume: int) -> Tensor:
    """``dW[k] = feats[in_k]^T @ grad_out[out_k]``: ``[K, C_in, C_out]`` (dtype of ``feats``)."""
    if kernel_volume != kmap.kernel_volume:
        raise ValueError(f"kernel_volume {kernel_volume} does not match the map ({kmap.kernel_volume})")
    feats = feats.contiguous()
    grad_out = grad_out.to(feats.dtype).contiguous()
    w = feats.new_empty(kernel_volume, feats.shape[1], grad_out.shape[1])  # shape only
    _, gw = _backward(feats, grad_out, w, conv_plan(kmap.transpose()), False, True)
    return gw.to(feats.dtype)


class _SparseConvFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return _run(feats, weight, conv_plan(kmap))

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.to(feats.dtype).contiguous()
        need_dx, need_dw = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if not (need_dx or need_dw):
            return None, None, None
        dx, gw = _backward(feats, grad_out, weight, conv_plan(kmap.transpose()), need_dx, need_dw)
        return dx, (gw.to(weight.dtype) if gw is not None else None), None


def sparse_conv(feats: Tensor, weight: Tensor, kmap: KernelMap, bias: Tensor | None = None) -> Tensor:
    """Sparse convolution ``[n_in, C_in] -> [n_out, C_out]`` over ``kmap`` with autograd.

    weight: ``[K, C_in, C_out]`` where offset ``k`` follows :func:`kernel_offsets` order.
    An empty input or map gives a zero-row (or all-bias) output; it never raises for emptiness.
    Under ``torch.autocast`` the conv runs in the autocast dtype (bf16 on CPU).
    """
    _check(feats, weight, kmap)
    if bias is not None:
        if not isinstance(bias, Tensor) or bias.shape != (weight.shape[2],):
            raise ValueError(f"bias must have shape [{weight.shape[2]}]")
        if bias.device != feats.device:
            raise ValueError(f"bias is on {bias.device} but feats on {feats.device}")
    feats = feats.contiguous()
    if torch.is_autocast_enabled(feats.device.type):
        dtype = torch.get_autocast_dtype(feats.device.type)
        feats, weight = feats.to(dtype), weight.to(dtype)
        with torch.autocast(feats.device.type, enabled=False):
            out = _SparseConvFn.apply(feats, weight, kmap)
    else:
        out = _SparseConvFn.apply(feats, weight.to(feats.dtype), kmap)
    if bias is not None:
        out = out + bias.to(out.dtype)
    return out
