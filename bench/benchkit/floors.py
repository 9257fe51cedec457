"""The machine's floors measured beside a benchmark: best-of-N timing, read bandwidth, large-GEMM
rate."""

from __future__ import annotations

import time

import torch


def best_time(fn, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn()``."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def read_bandwidth(mbytes: int = 64, repeats: int = 5) -> float:
    """GB/s of one float32 matrix-vector product over ``mbytes`` of matrix (best of repeats)."""
    a = torch.randn(mbytes * (1 << 20) // 4 // 4096, 4096)
    x = torch.randn(4096)
    return a.numel() * 4 / best_time(lambda: torch.mv(a, x), repeats) / 1e9


def gemm_rate(n: int = 2048, repeats: int = 3) -> float:
    """FLOP/s of one large float32 ``mm`` (``n x n`` by ``n x n``, best of repeats): the
    machine's best GEMM rate, an upper bound for the small GEMMs of a step."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2.0 * n**3 / best_time(lambda: torch.mm(a, b), repeats)
