"""Sparse convolution engine benchmark on a synthetic reference room.

Room: 4.0 x 3.5 x 2.5 m, floor + 4 walls + 5 boxes, rotated 15 degrees about z, surfaces
sampled on a 5 mm grid and voxelized at 2 cm. In one process, in interleaved rounds (every
case once per round, median over rounds after warm-up): kernel-map build, submanifold 3^3
conv forward and forward+backward at C = 32 and 64 (fp32; bf16 forward), the stride-2 conv
and its transpose; beside them spconv (CPU build, 1 thread: its 2-thread CPU path is wrong)
and the dense fp32 / bf16 GEMM throughput measured in the same rounds. Prints markdown
tables and the targets of issue 2. ``--device cuda`` runs the same cases on the GPU (one stream,
synchronised around each timing; no thread counts, no spconv; the determinism check is then
run-to-run) with the dense fp32 rate measured with TF32 off; ``--json`` writes the headline
figures (``bench/gpu_check.py`` reads them).

    .venv/bin/python bench/sparse_conv.py            # full run (a few minutes)
    .venv/bin/python bench/sparse_conv.py --quick    # smoke run (3 rounds, C = 32)
    .venv/bin/python bench/sparse_conv.py --threads 1 --clock cpu   # 1 thread, CPU time:
        # robust against other processes sharing the cores (wall-clock 2-thread timings are not)
    python bench/sparse_conv.py --device cuda --no-spconv --json engine.json   # on a GPU
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from benchkit.room import VOXEL, room_tensor

from insconv.sparse import sparse_conv
from insconv.sparse.conv import conv_plan
from insconv.sparse.coords import CoordIndex
from insconv.sparse.kernel_map import downsample, submanifold_map


class Rounds:
    """Interleaved timing: every case runs once per round; medians over the kept rounds."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter, sync: Callable[[], None] = lambda: None) -> None:
        self.cases: list[tuple[str, Callable[[], object], int]] = []
        self.times: dict[str, list[float]] = {}
        self.clock = clock
        self.sync = sync  # waits for the device's queued work (CUDA)

    def add(self, name: str, fn: Callable[[], object], threads: int) -> None:
        self.cases.append((name, fn, threads))
        self.times[name] = []

    def run(self, rounds: int, warmup: int) -> None:
        for r in range(warmup + rounds):
            for name, fn, threads in self.cases:
                torch.set_num_threads(threads)
                self.sync()
                t0 = self.clock()
                fn()
                self.sync()
                dt = self.clock() - t0
                if r >= warmup:
                    self.times[name].append(dt)

    def median_ms(self, name: str) -> float:
        return statistics.median(self.times[name]) * 1e3


def _spconv():
    try:
        import spconv.pytorch as spconv  # noqa: F401
        from spconv.core import ConvAlgo  # noqa: F401
        from spconv.pytorch import ops  # noqa: F401
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        return None, f"{type(e).__name__}: {e}"
    return spconv, None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="threads for insconv (default 2)")
    ap.add_argument("--rounds", type=int, default=7, help="timed rounds (median; default 7)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed warm-up rounds (default 2)")
    ap.add_argument("--channels", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--no-spconv", action="store_true", help="skip the spconv columns")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 rounds, 1 warm-up, C = 32")
    ap.add_argument("--profile", action="store_true", help="also print a per-op profile at C = 64")
    ap.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    ap.add_argument("--voxel", type=float, default=VOXEL, help=f"voxel size of the room, m ({VOXEL}; the figures "
                                                               "in docs/BENCHMARKS.md are at this size)")
    ap.add_argument("--json", type=Path, default=None, help="also write the headline figures here")
    ap.add_argument("--bf16", choices=["auto", "on", "off"], default="auto",
                    help="time the bf16 cases: auto (default) = on CUDA and on CPUs with native bf16 "
                         "(avx512_bf16 / amx_bf16); elsewhere bf16 runs emulated, 100x+ slower")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="wall time (default) or process CPU time; CPU time is meaningful at 1 "
                         "thread only and resists other processes on the machine (use with --threads 1)")
    args = ap.parse_args()
    if args.quick:
        args.rounds, args.warmup, args.channels = 3, 1, [32]
    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    if cuda:  # no thread counts on the GPU; its dense rate without TF32, as the convs run fp32
        args.threads, args.no_spconv = 1, True
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    bf16_native = cuda or bool(cpu_bf16_flags())
    use_bf16 = args.bf16 == "on" or (args.bf16 == "auto" and bf16_native)
    nt = args.threads
    tcounts = [nt] if nt == 1 else [nt, 1]  # ours at `nt` threads, and at 1 beside spconv
    torch.set_num_threads(nt)
    load0 = os.getloadavg()

    st, n_points = room_tensor(voxel=args.voxel)
    coords = st.coords.to(dev)
    index = CoordIndex(coords, pad=2)
    kmap = submanifold_map(index, coords, 3)
    parents, dmap = downsample(coords)
    n, pairs, p_down = len(st), kmap.num_pairs, dmap.num_pairs
    dmap_t = dmap.transpose()
    for m in (kmap, kmap.transpose(), dmap, dmap_t):
        conv_plan(m)
    chans = sorted(set(args.channels))
    sp, sp_err = (None, "skipped (--no-spconv" + (", cuda)" if cuda else ")")) if args.no_spconv else _spconv()
    sp_notes: set[str] = set()
    if args.clock == "cpu" and nt != 1:
        ap.error("--clock cpu needs --threads 1 (CPU time sums all threads, spin waits included)")
    if args.clock == "cpu" and cuda:
        ap.error("--clock cpu measures the host, not the GPU: use the wall clock with --device cuda")
    rounds = Rounds(time.process_time if args.clock == "cpu" else time.perf_counter,
                    torch.cuda.synchronize if cuda else lambda: None)
    gen = torch.Generator().manual_seed(1)

    def randn(*shape: int) -> torch.Tensor:  # reproducible on every device
        return torch.randn(*shape, generator=gen).to(dev)

    # dense GEMM throughput: the denominators of "share of peak"
    ga, gb = randn(4096, 2048), randn(2048, 2048)
    gab, gbb = ga.bfloat16(), gb.bfloat16()
    gemm_flop = 2 * 4096 * 2048 * 2048
    for t in tcounts:
        rounds.add(f"gemm fp32 @{t}", lambda: torch.mm(ga, gb), t)
        if use_bf16:
            rounds.add(f"gemm bf16 @{t}", lambda: torch.mm(gab, gbb), t)

    # kernel-map build, fresh each time: coordinate index + pairs + execution plan
    def build_ours():
        m = submanifold_map(CoordIndex(coords, pad=2), coords, 3)
        conv_plan(m)
        return m

    def build_pairs_plan():
        return conv_plan(submanifold_map(index, coords, 3))

    for t in tcounts:
        rounds.add(f"map @{t}", build_ours, t)
    rounds.add(f"map index @{nt}", lambda: CoordIndex(coords, pad=2), nt)
    rounds.add(f"map pairs @{nt}", lambda: submanifold_map(index, coords, 3), nt)
    rounds.add(f"map pairs+plan @{nt}", build_pairs_plan, nt)

    if sp is not None:
        from spconv.core import ConvAlgo
        from spconv.pytorch import ops

        lo = coords[:, 1:].min(dim=0).values
        lo = lo - (lo % 2)  # keep parity so spconv's stride-2 parents are ours
        sc = coords.clone()
        sc[:, 1:] -= lo
        shape = (sc[:, 1:].max(dim=0).values + 2).tolist()

        def build_sp():
            return ops.get_indice_pairs(sc, 1, shape, ConvAlgo.Native, [3, 3, 3], [1, 1, 1],
                                        [1, 1, 1], [1, 1, 1], [0, 0, 0], subm=True)

        rounds.add("map spconv", build_sp, 1)

    data: dict[int, dict] = {}
    for c in chans:
        x = randn(n, c)
        w = randn(27, c, c) / math.sqrt(27 * c)
        d = data[c] = {"x": x, "w": w, "xb": x.bfloat16(), "wb": w.bfloat16(), "gy": randn(n, c)}
        xr, wr = x.clone().requires_grad_(), w.clone().requires_grad_()

        def fwd(d=d):
            with torch.no_grad():
                return sparse_conv(d["x"], d["w"], kmap)

        def fwd_bf16(d=d):
            with torch.no_grad():
                return sparse_conv(d["xb"], d["wb"], kmap)

        def fwdbwd(d=d, xr=xr, wr=wr):
            xr.grad = wr.grad = None
            sparse_conv(xr, wr, kmap).backward(d["gy"])

        for t in tcounts:
            rounds.add(f"fwd C={c} @{t}", fwd, t)
            if use_bf16:
                rounds.add(f"fwd bf16 C={c} @{t}", fwd_bf16, t)
            rounds.add(f"fwdbwd C={c} @{t}", fwdbwd, t)
        if sp is not None:
            conv = sp.SubMConv3d(c, c, 3, bias=False, indice_key="subm")
            with torch.no_grad():
                conv.weight.copy_(w.view(3, 3, 3, c, c).permute(4, 0, 1, 2, 3))
                ys = conv(sp.SparseConvTensor(x, sc, shape, 1))  # builds + caches the indices
            xsr = x.clone().requires_grad_()
            d["sp"] = (conv, ys)

            def sp_fwd(conv=conv, ys=ys, x=x):
                with torch.no_grad():
                    return conv(ys.replace_feature(x))

            def sp_fwdbwd(conv=conv, ys=ys, xsr=xsr, d=d):
                xsr.grad = conv.weight.grad = None
                conv(ys.replace_feature(xsr)).features.backward(d["gy"])

            rounds.add(f"spconv fwd C={c}", sp_fwd, 1)
            try:
                torch.set_num_threads(1)
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    sp_fwdbwd()
                rounds.add(f"spconv fwdbwd C={c}", sp_fwdbwd, 1)
            except Exception as e:  # noqa: BLE001 - reported in the output, not hidden
                msg = str(e).strip().splitlines()[0][:70] if str(e).strip() else ""
                sp_notes.add(f"spconv's CPU backward fails ({type(e).__name__}: {msg})")
            finally:
                torch.set_num_threads(nt)

    # stride-2 conv and its transpose at C = 64
    c = 64
    xf = randn(n, c)
    xc = randn(len(parents), c)
    wd = randn(8, c, c) / math.sqrt(8 * c)

    def down():
        with torch.no_grad():
            return sparse_conv(xf, wd, dmap)

    def up():
        with torch.no_grad():
            return sparse_conv(xc, wd, dmap_t)

    for t in tcounts:
        rounds.add(f"down @{t}", down, t)
        rounds.add(f"up @{t}", up, t)
    if sp is not None:
        dconv = sp.SparseConv3d(c, c, 2, stride=2, bias=False, indice_key="down")
        uconv = sp.SparseInverseConv3d(c, c, 2, indice_key="down", bias=False)
        with torch.no_grad():
            for conv in (dconv, uconv):
                conv.weight.copy_(wd.view(2, 2, 2, c, c).permute(4, 0, 1, 2, 3))
            xs = sp.SparseConvTensor(xf, sc, shape, 1)
            ds = dconv(xs)
        perm_sp = _match_rows(ds.indices, parents, lo)
        xcs = xc[perm_sp]  # our coarse features in spconv's output order

        def sp_down():
            with torch.no_grad():
                return dconv(xs)

        def sp_up():
            with torch.no_grad():
                return uconv(ds.replace_feature(xcs))

        rounds.add("spconv down", sp_down, 1)
        rounds.add("spconv up", sp_up, 1)

    # what is compared is the same operation (1 thread: spconv's 2-thread CPU path is wrong)
    torch.set_num_threads(1)
    checks = []
    if sp is not None:
        for c in chans:
            conv, ys = data[c]["sp"]
            with torch.no_grad():
                ref = conv(ys.replace_feature(data[c]["x"])).features
                ours = sparse_conv(data[c]["x"], data[c]["w"], kmap)
            checks.append(f"SSC C={c}: max |insconv - spconv| = {float((ours - ref).abs().max()):.1e}")
        with torch.no_grad():
            dd = float((sparse_conv(xf, wd, dmap)[perm_sp] - dconv(xs).features).abs().max())
            du = float((sparse_conv(xc, wd, dmap_t) - uconv(ds.replace_feature(xcs)).features).abs().max())
        checks.append(f"stride-2: max diff {dd:.1e}; transposed: max diff {du:.1e}")

    # bitwise determinism across thread counts (CPU) / from run to run (CUDA)
    c = chans[-1]
    det = []
    for t in (1, 1) if cuda else (1, 2):
        torch.set_num_threads(t)
        xr = data[c]["x"].clone().requires_grad_()
        wr = data[c]["w"].clone().requires_grad_()
        y = sparse_conv(xr, wr, kmap)
        y.backward(data[c]["gy"])
        with torch.no_grad():
            yb = sparse_conv(data[c]["xb"], data[c]["wb"], kmap) if use_bf16 else None
            yd, yu = sparse_conv(xf, wd, dmap), sparse_conv(xc, wd, dmap_t)
        det.append((y.detach(), xr.grad, wr.grad, yb, yd, yu))
    same = all(a is None or torch.equal(a, b) for a, b in zip(*det))
    torch.set_num_threads(nt)

    rounds.run(args.rounds, args.warmup)
    load1 = os.getloadavg()
    med = rounds.median_ms
    peak = {t: gemm_flop / (med(f"gemm fp32 @{t}") * 1e-3) for t in tcounts}
    peak16 = {t: gemm_flop / (med(f"gemm bf16 @{t}") * 1e-3) if use_bf16 else math.nan for t in tcounts}

    def spv(name: str) -> float | None:
        return med(name) if sp is not None and name in rounds.times else None

    def cell(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.1f}"

    def share(flop: float, ms: float, pk: float) -> str:
        return f"{100 * flop / pk / (ms * 1e-3):.0f}%"

    print("# Sparse convolution benchmark: reference room")
    print()
    machine = f"{torch.cuda.get_device_name(dev)} (CUDA {torch.version.cuda}), host " if cuda else ""
    print(f"- machine: {machine}{_cpu_name()}, {os.cpu_count()} logical CPUs, torch {torch.__version__}"
          f"{', spconv ' + _version('spconv') if sp is not None else ''}")
    print(f"- room: {n_points} surface samples -> {n} voxels at {args.voxel * 100:.0f} cm; SSC 3^3 pairs "
          f"{pairs} ({pairs / n:.2f} per voxel incl. itself); stride-2: {len(parents)} parents")
    print(f"- {args.clock} clock; {args.rounds} interleaved rounds after {args.warmup} warm-up rounds, medians; load "
          f"average {load0[0]:.2f} at start, {load1[0]:.2f} at end")
    print("- dense GEMM (4096x2048 @ 2048x2048) in the same rounds: "
          + ", ".join(f"{t} thr fp32 {peak[t] / 1e9:.0f} / bf16 "
                     f"{'n/a' if math.isnan(peak16[t]) else f'{peak16[t] / 1e9:.0f}'} GFLOP/s" for t in tcounts))
    flags = "CUDA" if cuda else (", ".join(cpu_bf16_flags()) or "none of avx512_bf16 / amx_bf16")
    print(f"- native bf16: {'yes' if bf16_native else 'no'} ({flags}); bf16 cases "
          f"{'timed' if use_bf16 else 'skipped (--bf16 on times them emulated)'}")
    print(f"- bitwise equal {'from run to run' if cuda else 'at 1 and 2 threads'} (SSC out, dfeats, dW; bf16 out; "
          f"stride-2; transposed): {'yes' if same else 'NO'}")
    if sp is None:
        print(f"- spconv: not available ({sp_err})")
    for line in checks + sorted(sp_notes):
        print(f"- {line}")
    print()
    hdr = [f"insconv {t} thr ms" for t in tcounts]
    print(f"| case | {' | '.join(hdr)} | spconv 1 thr ms | speed-up @{nt} thr | GFLOP | share of peak @{nt} thr |")
    print("|---|" + "---:|" * (len(hdr) + 4))

    def row(label, name, spname, flop, bf16=False):
        ours = [med(f"{name} @{t}") for t in tcounts]
        ref = spv(spname) if spname else None
        ratio = "" if ref is None else f"{ref / ours[0]:.2f}x"
        pk = (peak16 if bf16 else peak)[nt]
        sh = "" if not flop else share(flop, ours[0], pk) + (" (bf16)" if bf16 else "")
        gf = "" if not flop else f"{flop / 1e9:.1f}"
        print(f"| {label} | {' | '.join(f'{v:.1f}' for v in ours)} | {cell(ref)} | {ratio} | {gf} | {sh} |")
        return ours[0], ref

    ms_map, sp_map = row("SSC 3^3 map build (index + pairs + plan)", "map", "map spconv", 0)
    for part, name in (("index", "map index"), ("pairs", "map pairs"), ("pairs + plan", "map pairs+plan")):
        print(f"| &nbsp;&nbsp;{part} | {med(f'{name} @{nt}'):.1f} |" + " |" * (len(hdr) + 3))
    targets = {}
    for c in chans:
        flop = 2.0 * pairs * c * c
        f32, spf = row(f"SSC 3^3 fwd fp32 C={c}", f"fwd C={c}", f"spconv fwd C={c}", flop)
        fb = math.nan
        if use_bf16:
            fb, _ = row(f"SSC 3^3 fwd bf16 C={c} (spconv: fp32)", f"fwd bf16 C={c}", f"spconv fwd C={c}", flop, True)
        fwb, _ = row(f"SSC 3^3 fwd+bwd fp32 C={c}", f"fwdbwd C={c}", f"spconv fwdbwd C={c}", 3 * flop)
        targets[c] = (f32, fb, fwb, spf)
    flop_d = 2.0 * p_down * 64 * 64
    row("stride-2 conv 2^3 fwd C=64", "down", "spconv down", flop_d)
    row("transposed conv 2^3 fwd C=64", "up", "spconv up", flop_d)

    if 64 in targets:
        f32, fb, fwb, spf = targets[64]
        frac = 2.0 * pairs * 64 * 64 / peak[nt] / (f32 * 1e-3)
        print()
        print(f"Targets (C = 64, forward, insconv at {nt} threads):")
        if spf is not None:
            print(f"- fp32 >= 3x spconv 1 thread: {spf / f32:.2f}x -> {'met' if spf >= 3 * f32 else 'MISSED'}")
            if use_bf16:
                print(f"- bf16 >= 6x spconv 1 thread: {spf / fb:.2f}x -> {'met' if spf >= 6 * fb else 'MISSED'}")
            print(f"- map build <= spconv: {ms_map:.1f} vs {sp_map:.1f} ms -> "
                  f"{'met' if ms_map <= sp_map else 'MISSED'}")
        goal = 0.3 if cuda else 0.4  # issue 22 (GPU, TF32 off) / issue 2 (CPU)
        print(f"- fp32 >= {100 * goal:.0f}% of fp32 GEMM peak: {100 * frac:.0f}% -> "
              f"{'met' if frac >= goal else 'MISSED'}")
        print(f"- fwd+bwd <= 3x fwd: {fwb / f32:.2f}x -> {'met' if fwb <= 3 * f32 else 'MISSED'}")

    if args.json is not None:
        fig = {"device": str(dev), "machine": machine + _cpu_name(), "voxel": args.voxel, "voxels": n,
               "ssc_pairs": pairs, "threads": nt, "bitwise_equal": same,
               "bf16_native": bf16_native, "gemm_fp32_gflops": peak[nt] / 1e9, "map_ms": ms_map}  # fmt: skip
        if use_bf16:
            fig["gemm_bf16_gflops"] = peak16[nt] / 1e9
        for c, (f32, fb, fwb, _) in targets.items():
            rate = 2.0 * pairs * c * c / (f32 * 1e-3)
            fig.update({f"ssc_fwd_c{c}_ms": f32, f"ssc_fwd_c{c}_gflops": rate / 1e9,
                        f"ssc_fwd_c{c}_share_of_gemm": rate / peak[nt], f"ssc_fwdbwd_c{c}_ms": fwb})  # fmt: skip
            if use_bf16:
                fig[f"ssc_fwd_bf16_c{c}_ms"] = fb
        args.json.write_text(json.dumps(fig, indent=1))

    if args.profile and 64 in data:
        for t in tcounts:
            _profile(data[64], kmap, t, use_bf16)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_bf16_flags() -> list[str]:
    """The CPU's native bf16 instruction sets (``avx512_bf16``, ``amx_bf16``) from /proc/cpuinfo;
    [] where it has none (bf16 GEMMs then run emulated) or the file is missing."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return [fl for fl in ("avx512_bf16", "amx_bf16") if fl in line.split()]
    except OSError:
        pass
    return []


def _version(pkg: str) -> str:
    try:
        from importlib.metadata import version

        return version(pkg)
    except Exception:  # noqa: BLE001
        return "?"


def _ratio(ref: float | None, ours: float) -> str:
    return "" if ref is None else f"{ref / ours:.2f}x"


def _match_rows(sp_indices: torch.Tensor, parents: torch.Tensor, lo: torch.Tensor) -> torch.Tensor:
    """Row of ``parents`` for each spconv output row (spconv orders its outputs differently)."""
    q = sp_indices.to(torch.int64).clone()
    q[:, 1:] += (lo // 2).to(torch.int64)
    rows = CoordIndex(parents).lookup(q)
    if bool((rows < 0).any()):
        raise RuntimeError("spconv stride-2 outputs differ from ours")
    return rows


def _profile(d: dict, kmap, nt: int, bf16: bool) -> None:
    """Self CPU time per op category (torch.profiler) for the C = 64 convs."""
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(nt)
    cats = {
        "aten::index_select": "gather (im2col rows; final row permutation)",
        "aten::mm": "GEMM", "aten::addmm_": "GEMM", "aten::addmm": "GEMM",
        "aten::index_add_": "scatter-add (rows of rare patterns)",
    }
    xr, wr = d["x"].clone().requires_grad_(), d["w"].clone().requires_grad_()

    def fwd():
        with torch.no_grad():
            sparse_conv(d["x"], d["w"], kmap)

    def fwd_bf16():
        with torch.no_grad():
            sparse_conv(d["xb"], d["wb"], kmap)

    def fwdbwd():
        xr.grad = wr.grad = None
        sparse_conv(xr, wr, kmap).backward(d["gy"])

    cases = [("fwd fp32", fwd), ("fwd bf16", fwd_bf16), ("fwd+bwd fp32", fwdbwd)]
    for label, fn in cases if bf16 else cases[::2]:
        fn()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            fn()
        tot: dict[str, float] = {}
        for ev in prof.key_averages():
            cat = cats.get(ev.key, "other (allocation, copies, Python)")
            tot[cat] = tot.get(cat, 0.0) + ev.self_cpu_time_total / 1e3
        all_ms = sum(tot.values())
        print()
        print(f"Profile: SSC 3^3 {label}, C = 64, {nt} threads (torch.profiler self CPU time, "
              f"total {all_ms:.1f} ms incl. profiler overhead):")
        print()
        print("| part | ms | share |")
        print("|---|---:|---:|")
        for cat, ms in sorted(tot.items(), key=lambda kv: -kv[1]):
            print(f"| {cat} | {ms:.1f} | {100 * ms / all_ms:.0f}% |")


if __name__ == "__main__":
    main()
