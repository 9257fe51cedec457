"""Incremental-inference benchmark: a full forward vs ``ins`` / ``ins_np`` / ``exact`` per frame.

A synthetic furnished room (``insconv.data.synth.rooms``) is scanned along a handheld trajectory,
rendered and integrated by the TSDF reconstructor; every ``--frame-step`` integrated frames
close one change set (new surface voxels + voxels whose colour / tsdf changed). The first
``--start-frames`` change sets form the initial scene (``reset``); every later change set is
one step of each incremental network, and the current scene gets one full forward (sparse
tensor + kernel maps + network, as a non-incremental system would run per frame), all in one
run on one machine (the full forward is timed ``--full-repeats`` times, the fastest counts).
Per frame: scene and input voxels, milliseconds per mode, speed-up over
full, the error of ``ins`` / ``ins_np`` at the updated sites (feature MSE, KL of semantic
probabilities, argmax change rate) and the worst ``exact`` error over the whole state; then
a summary with cache memory per voxel. ``ins_sib`` is ``ins`` with the sibling rule of the
transposed convs (all children of the parents of the level's residual set).

    .venv/bin/python bench/incremental.py                          # 5 cm and 2 cm, random m32
    .venv/bin/python bench/incremental.py --artifact artifacts/m32 # an exported model
    .venv/bin/python bench/incremental.py --quick                  # smoke run

Random weights: BatchNorm statistics are taken from the initial scene (so features are unit
scale) and neighbour propagation is fitted on a second room (``--calib-frames`` frames).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from insconv.incremental import IncrementalNet, load
from insconv.incremental.sequences import Sequence, reconstructed_sequence
from insconv.incremental.validate import calibrate, compare, full_forward
from insconv.models import InsConvNet
from insconv.sparse import SparseTensor

MODES = {"ins": ("ins", "restrict"), "ins_np": ("ins_np", "restrict"), "ins_sib": ("ins", "siblings"),
         "exact": ("exact", "restrict")}


def random_model(seq: Sequence, args) -> InsConvNet:
    """Random weights; BatchNorm statistics from the complete reconstruction (what training
    on complete scenes would give), so features stay unit scale on every partial scene."""
    torch.manual_seed(0)
    model = InsConvNet(in_channels=3, m=args.m, levels=args.levels, reps=args.reps)
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.momentum = None
            mod.reset_running_stats()
    model.train()
    with torch.no_grad():
        model(SparseTensor(*merged_start(seq, len(seq.frames))))
    return model.eval()


def merged_start(seq: Sequence, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene after the first ``k`` change sets (later features win)."""
    latest: dict[tuple, int] = {}
    coords = torch.cat([f.coords for f in seq.frames[:k]])
    feats = torch.cat([f.feats for f in seq.frames[:k]])
    for i, c in enumerate(coords.tolist()):
        latest[tuple(c)] = i
    idx = torch.tensor(list(latest.values()))
    return coords[idx], feats[idx]


def run(args, voxel: float) -> dict:
    t0 = time.perf_counter()
    seq = reconstructed_sequence(voxel, args.frames + args.start_frames, room_seed=args.room_seed,
                                 room_type=args.room_type, width=args.width, height=args.height,
                                 frame_step=args.frame_step)
    prep = time.perf_counter() - t0
    if args.artifact:
        base = load(args.artifact)
        model, neighbour = base.model, base.neighbour_weights
    else:
        model = random_model(seq, args)
        cal = reconstructed_sequence(voxel, args.calib_frames, room_seed=args.room_seed + 1, room_type=args.room_type,
                                     width=args.width, height=args.height, frame_step=args.calib_step)
        neighbour, _ = calibrate(model, [cal], steps=100)
    nets = {name: IncrementalNet(model, mode=m, neighbour=neighbour, up_rule=r)
            for name, (m, r) in MODES.items() if name in args.modes}
    coords, feats = merged_start(seq, args.start_frames)
    for net in nets.values():
        net.reset(coords, feats)
    rows = []
    print(f"\n## {100 * voxel:.0f} cm: initial scene {coords.shape[0]} voxels (sequence prepared in {prep:.1f}s)\n")
    head = ["frame", "scene", "input", "new", "full ms"] + [f"{m} ms" for m in nets] + \
        [f"x {m}" for m in nets if m != "exact"] + ["ins mse", "ins kl", "ins argmax", "ins_np mse", "ins_np kl",
                                                   "ins_np argmax", "exact max abs"]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    for t, fr in enumerate(seq.frames[args.start_frames:], start=1):
        rec = {"frame": t, "input": fr.coords.shape[0], "new": fr.num_new, "ms": {}, "err": {}}
        outs = {}
        for name, net in nets.items():
            s = time.perf_counter()
            outs[name] = net.step(fr.coords, fr.feats)
            rec["ms"][name] = 1e3 * (time.perf_counter() - s)
        sc, sf = next(iter(nets.values())).scene()
        full_ms = []
        for _ in range(args.full_repeats):  # the best of a few runs: conservative on a busy machine
            s = time.perf_counter()
            ref = full_forward(model, sc, sf)
            full_ms.append(1e3 * (time.perf_counter() - s))
        rec["full"] = min(full_ms)
        rec["scene"] = sc.shape[0]
        for name, out in outs.items():
            if name == "exact":
                st = nets[name].outputs()
                rec["err"][name] = float((st.features - ref["features"]).abs().max())
            else:
                rec["err"][name] = compare(ref["features"][out.rows], ref["logits"][out.rows], out.features, out.logits)
        rows.append(rec)

        def e(m, k, rec=rec):
            return f"{rec['err'][m][k]:.3g}" if m in rec["err"] else "-"

        cells = [t, rec["scene"], rec["input"], rec["new"], f"{rec['full']:.0f}"] + \
            [f"{rec['ms'][m]:.0f}" for m in nets] + \
            [f"{rec['full'] / rec['ms'][m]:.1f}" for m in nets if m != "exact"] + \
            [e("ins", "mse"), e("ins", "kl"), e("ins", "changed_argmax"), e("ins_np", "mse"), e("ins_np", "kl"),
             e("ins_np", "changed_argmax"), f"{rec['err'].get('exact', float('nan')):.2g}"]
        print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)
    mem = {name: net.memory_report() for name, net in nets.items()}
    return {"voxel": voxel, "rows": rows, "mem": mem, "modes": list(nets), "final": rows[-1]["scene"] if rows else 0}


def summary(results: list[dict]) -> None:
    print("\n## Summary (means over frames)\n")
    head = ["voxel", "frames", "final voxels", "input / frame", "full ms"]
    modes = results[0]["modes"]
    head += [f"{m} ms" for m in modes] + [f"speed-up {m} (median)" for m in modes if m != "exact"]
    head += ["ins mse", "ins_np mse", "ins kl", "ins_np kl", "ins argmax", "ins_np argmax", "ins_sib mse",
             "exact max abs", "cache B/voxel", "state B/voxel"]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    for r in results:
        rs = r["rows"]
        n = len(rs)

        def mean(f, rs=rs, n=n):
            return sum(f(x) for x in rs) / n

        full = mean(lambda x: x["full"])
        cells = [f"{100 * r['voxel']:.0f} cm", n, r["final"], f"{mean(lambda x: x['input']):.0f}", f"{full:.0f}"]
        cells += [f"{mean(lambda x, m=m: x['ms'][m]):.0f}" for m in modes]
        for m in modes:
            if m != "exact":
                ratios = sorted(x["full"] / x["ms"][m] for x in rs)
                med = ratios[n // 2] if n % 2 else 0.5 * (ratios[n // 2 - 1] + ratios[n // 2])
                cells.append(f"{full / mean(lambda x, m=m: x['ms'][m]):.1f}x ({med:.1f}x)")
        for key in ("mse", "kl", "changed_argmax"):
            for m in ("ins", "ins_np"):
                cells.append(f"{mean(lambda x, m=m, key=key: x['err'][m][key]):.3g}" if m in modes else "-")
        cells.append(f"{mean(lambda x: x['err']['ins_sib']['mse']):.3g}" if "ins_sib" in modes else "-")
        cells.append(f"{max(x['err']['exact'] for x in rs):.2g}" if "exact" in modes else "-")
        m0 = r["mem"].get("ins") or next(iter(r["mem"].values()))
        cells += [f"{m0['cache_bytes_per_voxel']:.0f}", f"{m0['bytes_per_voxel']:.0f}"]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    print("\nSpeed-up: mean full ms / mean mode ms (median of the per-frame ratios).")
    print("Target: ins >= 10x faster per frame than a full forward (paper: 6.5x).")
    for r in results:
        if "ins" not in r["modes"]:
            continue
        full = sum(x["full"] for x in r["rows"]) / len(r["rows"])
        ins = sum(x["ms"]["ins"] for x in r["rows"]) / len(r["rows"])
        print(f"- {100 * r['voxel']:.0f} cm: ins {full / ins:.1f}x -> {'met' if full / ins >= 10 else 'NOT met'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.05, 0.02])
    ap.add_argument("--frames", type=int, default=20, help="timed change sets")
    ap.add_argument("--start-frames", type=int, default=150, help="change sets in the initial scene")
    ap.add_argument("--frame-step", type=int, default=1, help="integrated RGB-D frames per change set")
    ap.add_argument("--calib-frames", type=int, default=8, help="change sets of the calibration room")
    ap.add_argument("--calib-step", type=int, default=8, help="integrated frames per calibration change set")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--room-seed", type=int, default=0)
    ap.add_argument("--room-type", default="living_room")
    ap.add_argument("--m", type=int, default=32)
    ap.add_argument("--levels", type=int, default=7)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--full-repeats", type=int, default=2, help="full forwards per frame (the fastest counts)")
    ap.add_argument("--artifact", default=None, help="exported model (insconv.incremental.load)")
    ap.add_argument("--quick", action="store_true", help="5 cm, 6 frames, small network")
    args = ap.parse_args()
    if args.quick:
        args.voxels, args.frames, args.start_frames, args.calib_frames = [0.05], 6, 40, 3
        args.m, args.levels, args.reps = 16, 5, 1
    torch.set_num_threads(args.threads)
    net_desc = (f"artifact {args.artifact}" if args.artifact
                else f"random m{args.m} levels {args.levels} reps {args.reps}")
    print(f"# bench/incremental.py: room seed {args.room_seed} ({args.room_type}), {args.width}x{args.height}, "
          f"{args.frame_step} frames per change set, {args.start_frames} in the initial scene, {net_desc}")
    print(f"# {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}, load average {os.getloadavg()[0]:.1f}")
    summary([run(args, v) for v in args.voxels])


if __name__ == "__main__":
    main()
