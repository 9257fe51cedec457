"""Training-step benchmark: the small model and m32 on the reference room at 5 cm and 2 cm.

Reference room: ``bench/sparse_conv.py`` (4.0 x 3.5 x 2.5 m, floor, walls, 5 boxes, rotated
15 degrees), voxelized at 5 cm and 2 cm, labelled from its geometry (floor, walls, one
instance per box) with class-coloured RGB. One training step is what ``train.py`` does per
batch: a group (the complete room + 2 partial scenes at completeness 1/3 and 2/3, sweep
prefixes) through forward, the four INS-Conv losses, backward and an AdamW step. Median over
timed rounds after a warm-up. Each case runs in a fresh subprocess so its peak memory is its
own: CPU peak RSS (and its rise over the pre-step baseline), CUDA ``max_memory_allocated``.
voxels/s = voxels in the step / median step time. With spconv installed, the same UNet on
spconv (1 thread) is timed beside it: forward always, the full step where its backward runs
(spconv's CPU backward needs CUDA).

    .venv/bin/python bench/train_step.py             # all cases (tens of minutes on 2 cores)
    .venv/bin/python bench/train_step.py --quick     # 5 cm only, 1 timed round
    .venv/bin/python bench/train_step.py --quick --main-job  # + the main job's own batches (data/synthetic)

``--main-job`` adds the batches of ``make train`` itself: the composed training config
(conf/train.yaml: its data module, model size and losses) on the built synthetic set, loaded in
the benchmark process (loader seconds per group, i.e. what the one loader worker must keep
under the step), and the step's sparse-conv arithmetic (pairs x C_in x C_out, forward, dx and
dW) at this core's measured fp32 GEMM rate: the step's floor were every conv a peak-rate GEMM.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from benchkit.room import BOXES, ROOM, room_points

from insconv.data.scene import Scene  # noqa: E402
from insconv.data.train.collate import collate_groups  # noqa: E402
from insconv.data.train.groups import GroupBuilder, MemorySource  # noqa: E402
from insconv.losses import InsConvLoss, LossTargets  # noqa: E402
from insconv.models import InsConvNet  # noqa: E402

MODELS = {"small": dict(m=16, levels=5, reps=1), "m32": dict(m=32, levels=7, reps=2)}
BOX_CLASSES = (6, 2, 3, 9, 4)  # table, cabinet, bed, bookshelf, chair
PALETTE = {0: (200, 200, 190), 1: (150, 110, 80), 2: (40, 80, 200), 3: (220, 60, 60), 4: (40, 180, 60),
           6: (230, 200, 40), 9: (120, 60, 160)}  # fmt: skip


def reference_scene(voxel: float, step: float = 0.005) -> Scene:
    """The reference room's surface samples with geometry labels, voxel-pooled later."""
    pts = room_points(step).double().numpy()
    lx, ly, _ = ROOM
    th = math.radians(15.0)
    c, s = math.cos(th), math.sin(th)
    centre = np.array([lx / 2, ly / 2, 0.0])
    local = (pts - centre) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) + centre  # undo the rotation
    sem = np.zeros(len(pts), np.int64)
    inst = np.zeros(len(pts), np.int64)
    sem[local[:, 2] < 0.5 * voxel] = 1
    tol = 1e-6
    for k, (x0, y0, x1, y1, h) in enumerate(BOXES):
        inside = ((local[:, 0] >= x0 - tol) & (local[:, 0] <= x1 + tol) & (local[:, 1] >= y0 - tol)
                  & (local[:, 1] <= y1 + tol) & (local[:, 2] <= h + tol) & (local[:, 2] > 0.5 * voxel))  # fmt: skip
        sem[inside], inst[inside] = BOX_CLASSES[k], k + 1
    rng = np.random.default_rng(0)
    col = np.array([PALETTE[int(v)] for v in sem], np.float64) + rng.normal(0, 10, (len(pts), 3))
    return Scene(coords=pts.astype(np.float32), colors=np.clip(col, 0, 255).astype(np.uint8),
                 semantic=sem, instance=inst, name="reference")  # fmt: skip


def reference_batch(voxel: float):
    builder = GroupBuilder(voxel_size=voxel, num_partial=2, augment=None, partial_source="sweep")
    group = builder.build(MemorySource("reference", reference_scene(voxel)), np.random.default_rng(0),
                          levels=[1 / 3, 2 / 3], augment=False)  # fmt: skip
    return collate_groups([group])


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --------------------------------------------------------------------------------------------
# the same UNet on spconv
# --------------------------------------------------------------------------------------------


def spconv_unet(spconv, in_channels: int, m: int, levels: int, reps: int):
    """SparseUNet's layout (pre-activation blocks, stride-2 down / inverse up, concat skips)."""
    nn = torch.nn

    class Block(nn.Module):
        def __init__(self, cin, cout, key):
            super().__init__()
            self.bn1, self.bn2 = nn.BatchNorm1d(cin), nn.BatchNorm1d(cout)
            self.c1 = spconv.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
            self.c2 = spconv.SubMConv3d(cout, cout, 3, bias=False, indice_key=key)
            self.skip = nn.Linear(cin, cout, bias=False) if cin != cout else None

        def forward(self, x):
            h = self.c1(x.replace_feature(torch.relu(self.bn1(x.features))))
            h = self.c2(h.replace_feature(torch.relu(self.bn2(h.features))))
            skip = x.features if self.skip is None else self.skip(x.features)
            return h.replace_feature(h.features + skip)

    class Level(nn.Module):
        def __init__(self, chans, depth):
            super().__init__()
            c = chans[0]
            self.pre = nn.ModuleList(Block(c, c, f"s{depth}") for _ in range(reps))
            self.inner = None
            if len(chans) > 1:
                self.dbn, self.ubn = nn.BatchNorm1d(c), nn.BatchNorm1d(chans[1])
                self.down = spconv.SparseConv3d(c, chans[1], 2, 2, bias=False, indice_key=f"d{depth}")
                self.inner = Level(chans[1:], depth + 1)
                self.up = spconv.SparseInverseConv3d(chans[1], c, 2, bias=False, indice_key=f"d{depth}")
                self.post = nn.ModuleList(Block(2 * c if i == 0 else c, c, f"s{depth}") for i in range(reps))

        def forward(self, x):
            for b in self.pre:
                x = b(x)
            if self.inner is None:
                return x
            h = self.inner(self.down(x.replace_feature(torch.relu(self.dbn(x.features)))))
            h = self.up(h.replace_feature(torch.relu(self.ubn(h.features))))
            h = h.replace_feature(torch.cat([x.features, h.features], 1))
            for b in self.post:
                h = b(h)
            return h

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = spconv.SubMConv3d(in_channels, m, 3, bias=False, indice_key="s0")
            self.body = Level([m * (i + 1) for i in range(levels)], 0)
            self.bn = nn.BatchNorm1d(m)
            self.heads = nn.Linear(m, 20 + 8 + 1)

        def forward(self, x):
            f = torch.relu(self.bn(self.body(self.stem(x)).features))
            out = self.heads(f)
            return out[:, :20], out[:, 20:28], out[:, 28]

    return Net()


# --------------------------------------------------------------------------------------------
# one case (runs in its own process)
# --------------------------------------------------------------------------------------------


def run_case(model: str, voxel: float, engine: str, threads: int, rounds: int, warmup: int, device: str,
             precision: str = "fp32") -> dict:
    """One case; ``precision`` bf16 runs forward and losses under ``torch.autocast`` (bf16)."""
    torch.set_num_threads(threads)
    dev = torch.device(device)
    batch = reference_batch(voxel).to(dev)
    n = int(batch.coords.shape[0])
    complete = int(batch.offsets[1])
    crit = InsConvLoss()
    targets = LossTargets(batch.batch, batch.semantic, batch.instance, batch.corr)
    spec = MODELS[model]
    res = {"model": model, "voxel": voxel, "engine": engine, "threads": threads, "device": device,
           "precision": precision, "voxels": n, "complete_voxels": complete}  # fmt: skip
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    if engine == "insconv":
        net = InsConvNet(3, **spec).to(dev)
        x = batch.sparse()

        def forward():
            return net(x)

        def outputs(o):
            return o
    else:
        import spconv.pytorch as spconv

        net = spconv_unet(spconv, 3, **spec).to(dev)
        grid = batch.coords.clone()
        grid[:, 1:] -= grid[:, 1:].min(0).values
        shape = [int(v) + 2 ** spec["levels"] for v in grid[:, 1:].max(0).values]
        shape = [s + (-s) % 2 ** spec["levels"] for s in shape]

        def forward():
            xs = spconv.SparseConvTensor(batch.feats, grid, shape, batch.num_members)
            return net(xs)

        def outputs(o):
            from types import SimpleNamespace

            return SimpleNamespace(logits=o[0], embedding=o[1], uncertainty=o[2])
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    params = sum(p.numel() for p in net.parameters())
    res["params"] = params

    def step():
        with autocast:
            loss, _ = crit(outputs(forward()), targets)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    base = _rss_mib()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    kinds = {"step": step, "forward": lambda: forward()}
    for kind in ("step", "forward"):
        try:
            times = []
            for r in range(warmup + rounds):
                sync()
                t0 = time.perf_counter()
                if kind == "forward":
                    with torch.no_grad(), autocast:
                        kinds[kind]()
                else:
                    kinds[kind]()
                sync()
                if r >= warmup:
                    times.append(time.perf_counter() - t0)
            res[f"{kind}_s"] = statistics.median(times)
        except Exception as e:  # noqa: BLE001 - reported in the table, not hidden
            res[f"{kind}_error"] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:80]}"
    res["peak_rss_mib"] = _peak_rss_mib()
    res["step_rss_mib"] = res["peak_rss_mib"] - base
    if dev.type == "cuda":
        res["cuda_peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return res


def gemm_peak_gflops(threads: int, device: str) -> float:
    """Best fp32 GEMM rate of this device at ``threads`` (square 1024 products, best of 5)."""
    torch.set_num_threads(threads)
    dev = torch.device(device)
    a, b = torch.randn(1024, 1024, device=dev), torch.randn(1024, 1024, device=dev)
    best = math.inf
    for _ in range(6):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if dev.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * 1024**3 / best / 1e9


def conv_multiply_adds(net: torch.nn.Module, x) -> int:
    """Multiply-adds of one forward of ``net`` on ``x`` in its sparse convs (pairs x C_in x C_out)."""
    from insconv.sparse import SparseDownConv3d, SparseUpConv3d, SubMConv3d

    total = [0]

    def hook(module, inputs, _output):
        t = inputs[-1] if isinstance(module, SparseUpConv3d) else inputs[0]
        kmap = t.submanifold_map(module.kernel_size, module.dilation) if isinstance(module, SubMConv3d) else t.down()[1]
        total[0] += kmap.num_pairs * module.in_channels * module.out_channels

    handles = [m.register_forward_hook(hook) for m in net.modules()
               if isinstance(m, (SubMConv3d, SparseDownConv3d, SparseUpConv3d))]  # fmt: skip
    with torch.no_grad():
        net(x)
    for h in handles:
        h.remove()
    return total[0]


def run_main_job(overrides: list[str], threads: int, rounds: int, warmup: int, device: str) -> dict:
    """The main job's own batches (conf/train.yaml composed with ``overrides``), loaded here."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    repo = Path(__file__).resolve().parents[1]
    with initialize_config_dir(config_dir=str(repo / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.root_dir={repo}", *overrides, "data.num_workers=0",
                                          "data.persistent_workers=false"])  # fmt: skip
    torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    dev = torch.device(device)
    dm = instantiate(cfg.data)
    dm.setup("fit")
    def epochs():  # as many epochs of the training loader as the rounds need
        while True:
            yield from dm.train_dataloader()

    loader = epochs()
    n_batches = warmup + rounds
    t0 = time.perf_counter()
    batches = [next(loader) for _ in range(n_batches)]
    load_s = (time.perf_counter() - t0) / (n_batches * cfg.data.batch_size)
    crit = instantiate(cfg.loss)
    crit.set_class_counts(dm.class_counts())
    net = InsConvNet(dm.in_channels, m=cfg.model.m, levels=cfg.model.levels, reps=cfg.model.reps,
                     num_classes=cfg.model.num_classes, embed_dim=cfg.model.embed_dim).to(dev)  # fmt: skip
    opt = torch.optim.AdamW(net.parameters(), lr=float(cfg.model.optimizer.lr))
    batches = [b.to(dev) for b in batches]
    macs = [conv_multiply_adds(net, b.sparse()) for b in batches[warmup:]]

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    base = _rss_mib()
    steps, fwds = [], []
    for r, b in enumerate(batches):
        x = b.sparse()  # fresh kernel maps, as every training batch has
        sync()
        t = time.perf_counter()
        loss, _ = crit(net(x), LossTargets(b.batch, b.semantic, b.instance, b.corr))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        if r >= warmup:
            steps.append(time.perf_counter() - t)
            x = b.sparse()
            t = time.perf_counter()
            with torch.no_grad():
                net(x)
            sync()
            fwds.append(time.perf_counter() - t)
    voxels = [int(b.coords.shape[0]) for b in batches[warmup:]]
    peak = gemm_peak_gflops(threads, device)
    return {"model": "small (main job)", "voxel": cfg.data.voxel_size, "engine": "insconv", "threads": threads,
            "device": device, "params": sum(p.numel() for p in net.parameters()),
            "voxels": int(statistics.median(voxels)), "complete_voxels": int(statistics.median(
                [int(b.row_complete.sum()) for b in batches[warmup:]])),
            "step_s": statistics.median(steps), "forward_s": statistics.median(fwds),
            "voxels_per_s": sum(voxels) / sum(steps), "loader_s_per_group": load_s,
            "groups_per_step": int(cfg.data.batch_size), "conv_gflop_step": 3 * 2 * statistics.median(macs) / 1e9,
            "gemm_peak_gflops": peak, "peak_rss_mib": _peak_rss_mib(),
            "step_rss_mib": _peak_rss_mib() - base}  # fmt: skip


def _spconv_available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except Exception:  # noqa: BLE001
        return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--voxels", nargs="+", type=float, default=[0.05, 0.02])
    ap.add_argument("--threads", type=int, default=1, help="insconv CPU threads (default 1; spconv always 1)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-spconv", action="store_true")
    ap.add_argument("--precisions", nargs="+", default=["fp32"], choices=["fp32", "bf16"],
                    help="fp32 (default) and / or bf16 autocast of the reference-room cases")
    ap.add_argument("--quick", action="store_true", help="5 cm only, 1 timed round")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--main-job", action="store_true", help="also time the main job's batches (built data/synthetic)")
    ap.add_argument("--override", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                    help="Hydra overrides of the main job's config (e.g. data.max_voxels=10000)")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # model:voxel:engine:precision (child)
    args = ap.parse_args()
    if args.case == "main":
        print(json.dumps(run_main_job(args.override, args.threads, args.rounds, args.warmup, args.device)))
        return
    if args.case:
        model, voxel, engine, precision = args.case.split(":")
        threads = 1 if engine == "spconv" else args.threads
        print(json.dumps(run_case(model, float(voxel), engine, threads, args.rounds, args.warmup, args.device,
                                  precision)))  # fmt: skip
        return
    if args.quick:
        args.voxels, args.rounds = [0.05], 1
    engines = ["insconv"] + (["spconv"] if not args.no_spconv and _spconv_available() else [])
    cases = [(f"{model}:{voxel}:{engine}:{prec}", dict(model=model, voxel=voxel, engine=engine, precision=prec))
             for voxel in args.voxels for model in args.models for engine in engines
             for prec in args.precisions if engine == "insconv" or prec == "fp32"]  # fmt: skip
    if args.main_job:
        cases.append(("main", dict(model="small (main job)", voxel=0.05, engine="insconv")))
    results = []
    for case, spec in cases:
        cmd = [sys.executable, __file__, "--case", case, "--threads", str(args.threads), "--rounds", str(args.rounds),
               "--warmup", str(args.warmup), "--device", args.device]  # fmt: skip
        if args.override:
            cmd += ["--override", *args.override]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        if p.returncode != 0:
            results.append({**spec, "step_error": p.stderr.strip().splitlines()[-1][:100] if p.stderr else "failed"})
        else:
            results.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(f"  {case}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    print(f"## Training step ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
          f"{torch.__version__}, device {args.device}; insconv at {args.threads} thread(s), "
          "spconv at 1)\n")  # fmt: skip
    print("Group = complete reference room + partial scenes at 1/3 and 2/3 (sweep prefixes); step = forward,"
          " 4 losses, backward, AdamW. Median of", args.rounds, "round(s) after", args.warmup, "warm-up.\n")
    mem_col = "CUDA peak MiB" if args.device.startswith("cuda") else "peak RSS MiB (step rise)"
    print(f"| model | voxel | engine | precision | params | voxels / step (complete) | step s | voxels/s | forward s "
          f"| {mem_col} |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        step = f"{r['step_s']:.2f}" if "step_s" in r else f"n/a ({r.get('step_error', '?')})"
        vps = f"{r['voxels'] / r['step_s']:,.0f}" if "step_s" in r else "-"
        fwd = f"{r['forward_s']:.2f}" if "forward_s" in r else f"n/a ({r.get('forward_error', '?')})"
        if "cuda_peak_mib" in r:
            mem = f"{r['cuda_peak_mib']:.0f}"
        elif "peak_rss_mib" in r:
            mem = f"{r['peak_rss_mib']:.0f} ({r['step_rss_mib']:.0f})"
        else:
            mem = "-"
        vox = f"{r['voxels']:,} ({r['complete_voxels']:,})" if "voxels" in r else "-"
        print(f"| {r['model']} | {r['voxel'] * 100:.0f} cm | {r['engine']} | {r.get('precision', 'fp32')} | "
              f"{r.get('params', 0):,} | {vox} | "
              f"{step} | {vps} | {fwd} | {mem} |")  # fmt: skip
    main_rows = [r for r in results if "loader_s_per_group" in r]
    for r in main_rows:
        floor = r["conv_gflop_step"] / r["gemm_peak_gflops"]
        print(f"\nMain job ({r['groups_per_step']} groups per step, median of {args.rounds} batches): loader "
              f"{r['loader_s_per_group']:.3f} s per group "
              f"({r['loader_s_per_group'] * r['groups_per_step'] / r['step_s']:.2f}"
              f" of a step); {r['voxels_per_s']:,.0f} voxels/s; sparse-conv arithmetic {r['conv_gflop_step']:.2f} GFLOP"
              f" per step (forward, dx, dW) = {floor:.3f} s at the measured {r['gemm_peak_gflops']:.0f} GFLOP/s"
              f" GEMM peak, {floor / r['step_s']:.0%} of the step.")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
