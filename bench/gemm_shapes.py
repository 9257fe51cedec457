"""How close the GEMM routines torch can call come to the machine's floor at an incremental step's shapes.

An SSC layer of UNet level l (m32: C = 32 (l + 1) channels, 27 offsets) on M residual rows is at
most one dense product ``[M, 27 C] x [27 C, C]``. Its floor is its multiply-adds at the machine's
large-GEMM rate (one 2048^3 ``mm``) or its weight bytes at the read bandwidth (a matrix-vector
product over 64 MB), whichever is longer. Per level this script times that product with every
routine below, the weights cycled through ``--cold-mb`` of copies so that each is read from memory
as in a step (a step reads ~100 MB of weights), and prints floor / time (1 = at the floor):

- ``mm``: ``x @ W``; ``linear``: ``F.linear(x, W^T)``; ``W^T x^T``: ``W^T @ x^T`` (contiguous);
- ``mkl packed`` / ``onednn packed``: the weight packed once for M rows (``torch.ops.mkl`` /
  ``torch.ops.mkldnn`` linear ops, private: ``n/a`` where this torch lacks them);
- ``bf16 linear``: ``F.linear`` on bf16 copies (against the fp32 floor).

Default rows per level: the mean SSC rows of the 5 cm bench room with the trained m32
(``bench/online_levels.py``, docs/BENCHMARKS.md session 12).

    .venv/bin/python bench/gemm_shapes.py --threads 1
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
import torch.nn.functional as F
from benchkit.floors import best_time, gemm_rate, read_bandwidth

KERNEL_VOLUME = 27


def best_seconds(fn: Callable[[object], object], items: list, repeats: int) -> float:
    """Best over ``repeats`` of one pass of ``fn`` over all ``items``, per item."""
    return best_time(lambda: [fn(item) for item in items], repeats) / len(items)


def packed_routines(weights_t: list[torch.Tensor], rows: int) -> dict[str, tuple[Callable, list] | None]:
    """The packed-weight routines (``None`` where this torch does not provide them)."""
    out: dict[str, tuple[Callable, list] | None] = {}
    try:
        packed = [(torch.ops.mkl._mkl_reorder_linear_weight(w, rows), w) for w in weights_t]
        out["mkl packed"] = (lambda x, pw: torch.ops.mkl._mkl_linear(x, pw[0], pw[1], None, rows), packed)
    except (AttributeError, RuntimeError):
        out["mkl packed"] = None
    try:
        packed = [torch.ops.mkldnn._reorder_linear_weight(w, rows) for w in weights_t]
        out["onednn packed"] = (lambda x, pw: torch.ops.mkldnn._linear_pointwise(x, pw, None, "none", [], ""), packed)
    except (AttributeError, RuntimeError):
        out["onednn packed"] = None
    return out


def level_fractions(channels: int, rows: int, cold_bytes: float, rate: float, bandwidth: float,
                    repeats: int) -> tuple[float, float, dict[str, float | None]]:
    """Weight MB, floor in us and floor / time of every routine for one level's dense product."""
    k = KERNEL_VOLUME * channels
    weight_bytes = k * channels * 4
    copies = max(2, int(cold_bytes // weight_bytes))
    weights = [torch.randn(k, channels) for _ in range(copies)]
    weights_t = [w.t().contiguous() for w in weights]
    x = torch.randn(rows, k)
    xt = x.t().contiguous()
    floor = max(2.0 * rows * k * channels / rate, weight_bytes / bandwidth)
    routines: dict[str, tuple[Callable, list] | None] = {
        "mm": (lambda x, w: x @ w, weights),
        "linear": (lambda x, w: F.linear(x, w), weights_t),
        "W^T x^T": (lambda _x, w: w @ xt, weights_t),
        **packed_routines(weights_t, rows),
        "bf16 linear": (lambda x, w: F.linear(x, w), [w.to(torch.bfloat16) for w in weights_t]),
    }
    fractions: dict[str, float | None] = {}
    for name, routine in routines.items():
        if routine is None:
            fractions[name] = None
            continue
        fn, items = routine
        xin = x.to(torch.bfloat16) if name.startswith("bf16") else x
        fn(xin, items[0])  # warm-up (packing caches, first-call allocations)
        fractions[name] = floor / best_seconds(lambda w, fn=fn, xin=xin: fn(xin, w), items, repeats)
    return weight_bytes / 1e6, 1e6 * floor, fractions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--m", type=int, default=32, help="channels of level 0; level l has m (l + 1)")
    ap.add_argument("--rows", type=int, nargs="+", default=[761, 467, 136, 47, 15, 6, 3],
                    help="residual rows per level (one level per value)")
    ap.add_argument("--cold-mb", type=float, default=128.0, help="weight copies cycled per level (MB)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    bandwidth, rate = read_bandwidth() * 1e9, gemm_rate()
    print(f"# bench/gemm_shapes.py: {args.threads} threads, torch {torch.__version__}, GEMM rate (2048^3 mm) "
          f"{rate / 1e9:.0f} GFLOP/s, read bandwidth (matrix-vector, 64 MB) {bandwidth / 1e9:.1f} GB/s, "
          f"weights cycled through {args.cold_mb:.0f} MB per level\n")
    print("Floor / time of one dense SSC product [M, 27 C] x [27 C, C] (1 = at the floor):\n")
    names = None
    for level, rows in enumerate(args.rows):
        channels = args.m * (level + 1)
        mb, floor_us, fractions = level_fractions(channels, rows, args.cold_mb * 1e6, rate, bandwidth, args.repeats)
        if names is None:
            names = list(fractions)
            print("| level | C | rows M | weight MB | floor us | " + " | ".join(names) + " |")
            print("|" + " --- |" * (5 + len(names)))
        cells = " | ".join("n/a" if fractions[n] is None else f"{fractions[n]:.2f}" for n in names)
        print(f"| {level} | {channels} | {rows} | {mb:.1f} | {floor_us:.0f} | {cells} |")


if __name__ == "__main__":
    main()
