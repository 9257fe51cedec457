"""Where the time of an incremental step goes, level by level (bench/online.py's room).

Runs the online pipeline over the bench room (same room, trajectory, selection and context
ring as ``bench/online.py``), records every network call, then replays the calls on a fresh
copy of the network: once plainly (the step time), once with a timer around every INS layer.
Per UNet level: scene sites, SSC layers and the bytes of their weights, the mean residual
rows an SSC reads, milliseconds per step in the SSC matmuls (``table_conv``), in the rest of
the SSCs (geometry, neighbour estimate, stored-value reads), in the strided / transposed convs
(their matmuls included) and in the pointwise layers. Then the useful work of every conv's
matmuls (multiply-adds of its pairs, bytes of its non-empty weight slices) and the floor it
sets: each call at the machine's large-GEMM rate (one 2048^3 ``mm``) or at its read bandwidth
(one matrix-vector product over 64 MB, the fastest way to stream a weight), whichever bounds
it; the step time with the matmuls at that floor and the rest as measured closes the table.

    .venv/bin/python bench/online_levels.py --artifact artifacts/m32 --voxels 0.05
    .venv/bin/python bench/online_levels.py --artifact artifacts/m32 --voxels 0.02 --context-radius 0
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import time

import numpy as np
import torch
from benchkit.floors import gemm_rate, read_bandwidth
from benchkit.online_room import add_bench_arguments, bench_networks, bench_sequence, build

import insconv.incremental.layers as layers
import insconv.sparse.table_conv as table_conv
from insconv.online.runner import parse_method

OP_GROUPS = {
    layers.IncSubMConv: "ssc",
    layers.IncDownConv: "down/up",
    layers.IncUpConv: "down/up",
    layers.IncPointwise: "pointwise",
    layers.IncBatchNorm: "pointwise",
    layers.IncAdd: "other",
    layers.IncConcat: "other",
    layers.IncLinear: "other",
}


class LayerTimers:
    """Wall time per (group, level) of the INS layers and of the ``table_conv`` calls inside
    them (``matmul:<group>``), and the residual rows every SSC call reads; installed on the
    layer classes while active. With ``count_work`` (a pass of its own: counting costs time)
    the useful work of every ``table_conv`` call per level instead: multiply-adds of its pairs
    and the bytes of the weight slices of its non-empty offsets (``work[level] = [flops,
    bytes, floor seconds]``, the floor of a call at ``gemm_rate`` FLOP/s and ``bandwidth``
    bytes/s, whichever bounds it)."""

    def __init__(self, count_work: bool = False, gemm_rate: float = 0.0, bandwidth: float = 0.0) -> None:
        self.seconds: dict[tuple[str, int], float] = collections.defaultdict(float)
        self.ssc_rows: dict[int, list[int]] = collections.defaultdict(list)
        self.work: dict[int, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0.0])
        self._count = (gemm_rate, bandwidth) if count_work else None
        self._stack: list[tuple[str, int]] = []
        self._saved: list[tuple[object, str, object]] = []

    def _wrap(self, owner, attr: str, group: str) -> None:
        orig = getattr(owner, attr)

        def timed(op, ctx, *args, **kwargs):
            self._stack.append((group, op.level))
            t0 = time.perf_counter()
            try:
                return orig(op, ctx, *args, **kwargs)
            finally:
                self.seconds[(group, op.level)] += time.perf_counter() - t0
                self._stack.pop()
                if group == "ssc":
                    self.ssc_rows[op.level].append(int(args[0].rows.numel()))

        self._saved.append((owner, attr, orig))
        setattr(owner, attr, timed)

    def __enter__(self) -> LayerTimers:
        for cls, group in OP_GROUPS.items():
            self._wrap(cls, "__call__", group)
        self._wrap(layers.IncPointwise, "after_bn", "pointwise")
        orig_conv = layers.table_conv

        def timed_conv(z, weight, tables, *args, **kwargs):
            t0 = time.perf_counter()
            try:
                return orig_conv(z, weight, tables, *args, **kwargs)
            finally:
                group, level = self._stack[-1] if self._stack else ("none", -1)
                self.seconds[(f"matmul:{group}", level)] += time.perf_counter() - t0
                if self._count is not None:
                    self._add_work(level, z, weight, tables)

        self._saved.append((layers, "table_conv", orig_conv))
        layers.table_conv = timed_conv
        return self

    def _add_work(self, level: int, z: torch.Tensor, weight, tables: list[torch.Tensor]) -> None:
        w = weight.weight if isinstance(weight, table_conv.ConvWeight) else weight
        n_pairs, n_offsets = table_conv._pair_counts(tables)
        flops = 2.0 * n_pairs * w.shape[1] * w.shape[2]
        nbytes = float(n_offsets) * w.shape[1] * w.shape[2] * z.element_size()
        rate, bandwidth = self._count
        work = self.work[level]
        work[0] += flops
        work[1] += nbytes
        work[2] += max(flops / rate, nbytes / bandwidth)

    def __exit__(self, *exc) -> None:
        for owner, attr, orig in reversed(self._saved):
            setattr(owner, attr, orig)
        self._saved.clear()


def record_calls(pipe, seq) -> list[tuple[str, torch.Tensor, torch.Tensor, dict]]:
    """Run ``pipe`` over ``seq``; every ``reset`` / ``step`` of its incremental network as
    ``(name, coords [N, 4], feats [N, C], keyword arguments)``."""
    net, calls = pipe.network.net, []
    originals = {name: getattr(net, name) for name in ("reset", "step")}

    def recorder(name):
        def call(coords, feats, **kwargs):
            calls.append((name, coords.clone(), feats.clone(), kwargs))
            return originals[name](coords, feats, **kwargs)
        return call

    for name in originals:
        setattr(net, name, recorder(name))
    try:
        for i in range(len(seq)):
            fr = seq.frame(i)
            pipe.process(fr.depth, fr.color, seq.intrinsic, seq.pose(i), i)
    finally:
        for name, fn in originals.items():
            setattr(net, name, fn)
    return calls


def replay(net, calls) -> list[float]:
    """Seconds of every ``step`` call of ``calls`` replayed on ``net`` (resets untimed)."""
    times = []
    for name, coords, feats, kwargs in calls:
        t0 = time.perf_counter()
        getattr(net, name)(coords, feats, **kwargs)
        if name == "step":
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxels", type=float, default=0.05)
    ap.add_argument("--method", default="ins_np+unc", help="incremental method of the pipeline")
    add_bench_arguments(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    room, seq, _ = bench_sequence(args)
    pipe = build(args, args.voxels, args.method)
    calls = record_calls(pipe, seq)
    net = bench_networks(args, parse_method(args.method)[0])[0]
    if pipe.network.net.coarse_lag is not None:  # the same schedule: per-step costs are amortised
        net.set_coarse_lag(*pipe.network.net.coarse_lag)
    replay(net, calls)  # warm-up (first-call allocations)
    plain = replay(net, calls)
    timers = LayerTimers()
    with timers:
        timed = replay(net, calls)
    steps = len(timed)
    bw, rate = read_bandwidth(), gemm_rate()
    work = LayerTimers(count_work=True, gemm_rate=rate, bandwidth=bw * 1e9)
    with work:
        replay(net, calls)

    sites = net.pyr.sizes()
    weights = collections.defaultdict(int)
    count = collections.defaultdict(int)
    for op in net.ssc_layers.values():
        weights[op.level] += op.conv_weight.weight.numel() * op.conv_weight.weight.element_size()
        count[op.level] += 1
    ms = {key: 1e3 * v / steps for key, v in timers.seconds.items()}

    print(f"# bench/online_levels.py: room {room.name}, {args.frames} frames {args.width}x{args.height}, "
          f"{100 * args.voxels:.0f} cm, {args.method}, "
          f"{'artifact ' + args.artifact if args.artifact else 'm32, random weights'}, theta {args.theta}, "
          f"context radius {args.context_radius}, coarse lag {pipe.network.net.coarse_lag} (from, every), "
          f"refresh every {args.refresh_every}")
    print(f"# {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}, "
          f"load average {os.getloadavg()[0]:.1f}; read bandwidth (matrix-vector, 64 MB) {bw:.1f} GB/s, "
          f"GEMM rate (2048^3 mm) {rate / 1e9:.0f} GFLOP/s\n")
    print(f"{steps} steps: {1e3 * np.mean(plain):.1f} ms per step (median {1e3 * np.median(plain):.1f}), "
          f"{1e3 * np.mean(timed):.1f} ms with the layer timers\n")
    print("| level | scene sites | SSC layers | SSC weights MB | SSC rows | SSC matmul ms | SSC rest ms "
          "| down/up ms | pointwise ms | other ms | conv GFLOP | weights read MB | conv matmul ms | GEMM floor ms |")
    print("|" + " --- |" * 14)
    total = collections.defaultdict(float)
    for lvl in range(net.num_levels):
        matmul = ms.get(("matmul:ssc", lvl), 0.0)
        flops, nbytes, floor = (v / steps for v in work.work[lvl])
        row = {
            "matmul": matmul, "rest": ms.get(("ssc", lvl), 0.0) - matmul,
            "down/up": ms.get(("down/up", lvl), 0.0), "pointwise": ms.get(("pointwise", lvl), 0.0),
            "other": ms.get(("other", lvl), 0.0), "flops": flops, "bytes": nbytes,
            "conv matmul": matmul + ms.get(("matmul:down/up", lvl), 0.0), "floor": 1e3 * floor,
        }  # fmt: skip
        for key, v in row.items():
            total[key] += v
        rows = np.mean(timers.ssc_rows[lvl]) if timers.ssc_rows[lvl] else 0.0
        print(f"| {lvl} | {sites[lvl]} | {count[lvl]} | {weights[lvl] / 1e6:.1f} | {rows:.0f} | {row['matmul']:.2f} | "
              f"{row['rest']:.2f} | {row['down/up']:.2f} | {row['pointwise']:.2f} | {row['other']:.2f} | "
              f"{flops / 1e9:.3f} | {nbytes / 1e6:.1f} | {row['conv matmul']:.2f} | {row['floor']:.2f} |")
    print(f"| all | {sites[0]} | {sum(count.values())} | {sum(weights.values()) / 1e6:.1f} | | {total['matmul']:.2f} | "
          f"{total['rest']:.2f} | {total['down/up']:.2f} | {total['pointwise']:.2f} | {total['other']:.2f} | "
          f"{total['flops'] / 1e9:.3f} | {total['bytes'] / 1e6:.1f} | {total['conv matmul']:.2f} | "
          f"{total['floor']:.2f} |")
    step = 1e3 * np.mean(plain)
    print(f"\nPer step, amortised. GEMM floor: every conv's useful multiply-adds at the GEMM rate or its "
          f"non-empty weight slices at the read bandwidth, whichever bounds the call. With the conv matmuls at "
          f"their floor and everything else as measured a step would take "
          f"{step - total['conv matmul'] + total['floor']:.1f} ms (measured {step:.1f}).")


if __name__ == "__main__":
    main()
