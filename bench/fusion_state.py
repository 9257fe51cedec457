"""Per-frame cost of the fusion states against the number of voxels they hold.

A scene of ``M`` fused voxels (random keys, 20 classes, 50 instances), then frames of the
online pipeline's shape: ``--new`` new voxels plus ``--seen`` re-observed ones per frame,
fused into :class:`SemanticFusion` and :class:`InstanceFusion` (contact gate and adjacency
merge as in ``conf/online``). Prints the median milliseconds per frame of each update.

    .venv/bin/python bench/fusion_state.py                     # 25 k, 150 k, 1 M voxels
    .venv/bin/python bench/fusion_state.py --voxels 3000000
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from insconv.online.instance_fusion import InstanceFusion
from insconv.online.semantic_fusion import SemanticFusion
from insconv.sparse.coords import pack_keys


def scene_keys(n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` unique voxel keys of a random scene (int64, :func:`pack_keys` layout)."""
    side = int(round((4 * n) ** (1 / 3))) + 2
    flat = torch.randperm(side ** 3, generator=gen)[:n]
    xyz = torch.stack([flat // (side * side), (flat // side) % side, flat % side], 1)
    return pack_keys(torch.cat([torch.zeros(n, 1, dtype=torch.int64), xyz], 1).to(torch.int32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxels", type=int, nargs="+", default=[25_000, 150_000, 1_000_000])
    ap.add_argument("--new", type=int, default=500, help="new voxels per frame")
    ap.add_argument("--seen", type=int, default=1700, help="re-observed voxels per frame")
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"# bench/fusion_state.py: {args.new} new + {args.seen} re-observed voxels per frame, "
          f"{args.frames} frames, median; {platform.machine()}, torch {torch.__version__}, 1 thread\n")
    print("| voxels held | semantic update ms | instance update ms |")
    print("| --- | --- | --- |")
    for m in args.voxels:
        gen = torch.Generator().manual_seed(0)
        keys = scene_keys(m + args.new * args.frames, gen)
        sem = SemanticFusion(20)
        sem.update(keys[:m], torch.rand(m, 20, generator=gen))
        inst = InstanceFusion(contact_radius=1, merge_adjacent=True, release_unassigned=False)
        ids = torch.randint(1, 51, (m,), generator=gen)
        inst.update(keys[:m], ids, torch.randn(50, 8, generator=gen), torch.randint(0, 20, (m,), generator=gen))
        t_sem, t_inst = [], []
        for i in range(args.frames):
            new = keys[m + i * args.new: m + (i + 1) * args.new]
            k = torch.unique(torch.cat([new, keys[torch.randint(0, m, (args.seen,), generator=gen)]]))
            t0 = time.perf_counter()
            sem.update(k, torch.rand(k.numel(), 20, generator=gen))
            t1 = time.perf_counter()
            inst.update(k, torch.randint(0, 4, (k.numel(),), generator=gen), torch.randn(3, 8, generator=gen),
                        torch.randint(0, 20, (k.numel(),), generator=gen))
            t2 = time.perf_counter()
            t_sem.append(t1 - t0)
            t_inst.append(t2 - t1)
        print(f"| {m} | {1e3 * np.median(t_sem):.2f} | {1e3 * np.median(t_inst):.2f} |")


if __name__ == "__main__":
    main()
