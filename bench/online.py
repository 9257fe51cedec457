"""Online pipeline benchmark: ``ins_np`` + uncertainty selection vs a full forward per frame.

One synthetic furnished room (``generate_room(seed)``) scanned along a handheld trajectory
(``generate_trajectory``) and rendered with ``RoomRenderer``; for each voxel size (default
5 cm and 2 cm) one run of the online pipeline (``ins_np+unc``, m32, refresh every 100
frames). The methods run in lockstep and, every ``--full-every`` frames, the ``full`` baseline's
work on the current scene is timed in the same loop: a full network forward of every voxel and a full clustering of
all of them. Per-frame means (ms), FPS and the speed-ups network-only and joint semantic +
instance (network + clustering + fusion + semantic) are printed as markdown, with the 95th
percentile and the maximum of the incremental frame's joint time (refresh frames and the coarse
lag's catch-up steps are the slow ones) and the issue's targets (network >= 10x, joint >= 15x faster than full).

    .venv/bin/python bench/online.py                               # random m32 weights
    .venv/bin/python bench/online.py --artifact artifacts/m32      # a trained, exported model
    .venv/bin/python bench/online.py --methods ins_np ins_np+unc   # also without uncertainty
    .venv/bin/python bench/online.py --quick                       # smoke run

Random weights give arbitrary uncertainties (about half of all voxels look uncertain), so the
``+unc`` input is larger than with a trained model; pass ``--artifact`` for real numbers. With
an artifact the final-scene mIoU / AP50 of ``ins_np+unc`` and of the full forward are printed
as well.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch
from benchkit.online_room import add_bench_arguments, bench_sequence, build

from insconv.data.scene import InMemorySequence
from insconv.online.evaluation import evaluate_prediction
from insconv.online.pipeline import (
    JOINT_STAGES,
    STAGES,
    OnlinePipeline,
    ScenePrediction,
)


def full_prediction(pipe: OnlinePipeline, out, order, clusters) -> ScenePrediction:
    """The ``full`` baseline's prediction of the current scene (no temporal fusion)."""
    n = len(pipe.scene)
    sem = np.zeros(n, np.int64)
    inst = np.zeros(n, np.int64)
    rows = order.numpy()
    sem[rows] = out.logits.argmax(1).numpy()
    inst[rows] = clusters.instance_ids.numpy()
    k = clusters.num_instances
    return ScenePrediction(
        grid=pipe.scene.grid.copy(), semantic=sem, instance=inst,
        instance_ids=np.arange(1, k + 1), instance_labels=clusters.labels.numpy(),
        instance_scores=clusters.scores.double().numpy(),
        gt_semantic=pipe.scene.gt_semantic.copy(), gt_instance=pipe.scene.gt_instance.copy(),
    )  # fmt: skip


def run(args, voxel: float, seq: InMemorySequence, labeler) -> list[dict]:
    """All ``args.methods`` over ``seq`` in lockstep (each processes frame i before any
    processes frame i + 1), the full baseline timed on the first method's scene every
    ``args.full_every`` frames in the same loop: every number of a row shares the machine load."""
    pipes = {label: build(args, voxel, label) for label in args.methods}
    for p in pipes.values():  # warm-up (first-call allocations, kernel-map code paths), then reset
        for i in range(min(3, len(seq))):
            fr = seq.frame(i)
            p.process(fr.depth, fr.color, seq.intrinsic, seq.pose(i), i)
        p.reference.forward(p.scene.coords(), p.scene.features())
        p.labeler = labeler
        p.reset()
    records = {label: [] for label in pipes}
    full_net, full_joint = [], []
    ref = next(iter(pipes.values()))
    for i in range(len(seq)):
        fr, pose = seq.frame(i), seq.pose(i)
        for label, pipe in pipes.items():
            records[label].append(pipe.process(fr.depth, fr.color, seq.intrinsic, pose, i))
        if (i + 1) % args.full_every == 0 or i == len(seq) - 1:
            t0 = time.perf_counter()
            out, order = ref.reference.forward(ref.scene.coords(), ref.scene.features())
            t1 = time.perf_counter()
            clusters = ref.clusterer(out.coords, torch.softmax(out.logits, 1), out.embedding)
            t2 = time.perf_counter()
            full_net.append(t1 - t0)
            full_joint.append(t2 - t0)
    full_metrics = None  # the final scene's offline result, shared by every row
    if args.artifact:
        full_metrics = evaluate_prediction(full_prediction(ref, out, order, clusters), args.min_region_size)
    rows = []
    for label, pipe in pipes.items():
        recs = records[label]
        pipe.finish(recs[-1])  # the coarse lag's last window counts on the last frame
        stage = {s: 1e3 * float(np.mean([r.timings.get(s, 0.0) for r in recs])) for s in STAGES}
        net = stage["network"] + stage["refresh"]
        joint = [1e3 * sum(r.timings.get(s, 0.0) for s in JOINT_STAGES) for r in recs]
        r = {
            "label": label, "voxel": voxel, "frames": len(seq), "voxels": len(pipe.scene),
            "points": float(np.mean([r.num_input for r in recs])), "ins_net": net,
            "ins_joint": float(np.mean(joint)), "ins_joint_p95": float(np.percentile(joint, 95)),
            "ins_joint_max": float(np.max(joint)),
            "full_net": 1e3 * float(np.mean(full_net)), "full_joint": 1e3 * float(np.mean(full_joint)),
            "full_samples": len(full_net), "stages": stage,
        }  # fmt: skip
        if args.artifact:
            r["ins_metrics"] = evaluate_prediction(pipe.predictions(), args.min_region_size)
            r["full_metrics"] = full_metrics
        rows.append(r)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.05, 0.02])
    ap.add_argument("--full-every", type=int, default=10, help="time the full baseline every k frames")
    add_bench_arguments(ap)
    ap.add_argument("--min-region-size", type=int, default=10)
    ap.add_argument("--methods", nargs="+", default=["ins_np+unc"], help="incremental methods to time")
    ap.add_argument("--quick", action="store_true", help="30 frames at 5 cm")
    args = ap.parse_args()
    if args.quick:
        args.voxels, args.frames, args.full_every = [0.05], 30, 10
    torch.set_num_threads(args.threads)

    room, seq, labeler = bench_sequence(args)

    lag = (f"coarse levels >= {args.coarse_from} every {args.coarse_every} steps (ins / ins_np), "
           if args.coarse_from is not None and args.coarse_every > 1 else "no coarse lag, ")
    print(f"# bench/online.py: room {room.name} ({args.room_type}, seed {args.room_seed}), {args.frames} frames "
          f"{args.width}x{args.height}, {'artifact ' + args.artifact if args.artifact else 'm32, random weights'}, "
          f"theta {args.theta}, context radius {args.context_radius}, refresh every {args.refresh_every}, "
          f"{lag}full timed every {args.full_every} frames, "
          f"instance fusion: {args.fusion} settings")
    print(f"# {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}, load average {os.getloadavg()[0]:.1f}\n")
    rows = [r for v in args.voxels for r in run(args, v, seq, labeler)]
    print("| voxel | method | frames | final voxels | pts / frame | network ms | full network ms | speed-up "
          "| joint ms | joint p95 / max ms | full joint ms | speed-up | FPS joint | FPS joint full |")
    print("|" + " --- |" * 14)
    for r in rows:
        print(f"| {100 * r['voxel']:.0f} cm | {r['label']} | {r['frames']} | {r['voxels']} | {r['points']:.0f} | "
              f"{r['ins_net']:.1f} | {r['full_net']:.1f} | {r['full_net'] / r['ins_net']:.1f}x | "
              f"{r['ins_joint']:.1f} | {r['ins_joint_p95']:.0f} / {r['ins_joint_max']:.0f} | {r['full_joint']:.1f} | "
              f"{r['full_joint'] / r['ins_joint']:.1f}x | {1e3 / r['ins_joint']:.1f} | {1e3 / r['full_joint']:.2f} |")
    print("\nPer-frame stage means (ms; the incremental rows' joint time is selection + network + refresh "
          "+ clustering + fusion + semantic):\n")
    print("| voxel | method | " + " | ".join(STAGES) + " |")
    print("|" + " --- |" * (2 + len(STAGES)))
    for r in rows:
        print(f"| {100 * r['voxel']:.0f} cm | {r['label']} | " +
              " | ".join(f"{r['stages'][s]:.1f}" for s in STAGES) + " |")
    print("\nTargets (ins_np+unc): network >= 10x, joint >= 15x faster than full (paper: 6.5x and 11x), "
          "final-scene mIoU within 1 point and AP@50 within 2 points of full (with --artifact).")
    for r in rows:
        ok_n, ok_j = r["full_net"] / r["ins_net"] >= 10, r["full_joint"] / r["ins_joint"] >= 15
        line = f"- {100 * r['voxel']:.0f} cm {r['label']}: network {_met(ok_n)}, joint {_met(ok_j)}"
        if "ins_metrics" in r:
            a, b = r["ins_metrics"], r["full_metrics"]
            line += (f"; mIoU {_met(a['miou'] >= b['miou'] - 1)} ({a['miou']:.1f} vs full {b['miou']:.1f}), "
                     f"AP50 {_met(a['ap50'] >= b['ap50'] - 2)} ({a['ap50']:.1f} vs full {b['ap50']:.1f}; "
                     f"any class {a['ap50_any']:.1f} vs {b['ap50_any']:.1f})")
        print(line)


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


if __name__ == "__main__":
    main()
