"""The online step without the TSDF: record a run's change sets here, replay them on a GPU.

``record`` (needs open3d): bench/online.py's room and trajectory, integrated once; every
frame's change set and camera go to one ``.npz`` (:mod:`insconv.online.replay`), with the
shipped instance-fusion settings. ``replay`` (torch only: no open3d, hydra or wandb): the
stages after the TSDF for each incremental method on ``--device``, and, every
``--full-every`` frames, the full baseline on the same scene in the same loop (a full forward
of every voxel + a full clustering, as bench/online.py times it). Random m32 weights unless
``--artifact``. Prints per-frame means (ms), FPS and the speed-ups network-only and joint
(network + clustering + fusion + semantic), with issue 22's GPU targets.

    .venv/bin/python bench/online_replay.py record --out .gpu/online_2cm.npz      # here
    python bench/online_replay.py replay --recording .gpu/online_2cm.npz --device cuda   # there
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from insconv.data.recon.tsdf import ReconstructionConfig
from insconv.models import InsConvNet
from insconv.online.clustering import InstanceClusterer
from insconv.online.instance_fusion import InstanceFusion
from insconv.online.pipeline import JOINT_STAGES, STAGES, OnlinePipeline, PipelineConfig
from insconv.online.replay import Recording, load_recording, replay, save_recording
from insconv.online.runner import parse_method
from insconv.online.sources import (
    IncrementalNetwork,
    PlainNetwork,
    incremental_from_model,
    load_artifact,
)


def record(args) -> Path:
    """Integrate bench/online.py's room at ``args.voxel`` and save the change sets."""
    from benchkit.online_room import (  # open3d / omegaconf: recording only
        bench_sequence,
        fusion_settings,
    )

    from insconv.data.recon.tsdf import TSDFReconstructor
    from insconv.online.replay import record_frames

    _, seq, labeler = bench_sequence(args)
    recon = TSDFReconstructor(ReconstructionConfig(voxel_size=args.voxel), labeler)

    def frames():
        for i in range(len(seq)):
            fr = seq.frame(i)
            yield fr.depth, fr.color, seq.intrinsic, seq.pose(i)

    t0 = time.perf_counter()
    rec = record_frames(recon, frames())
    settings = {"room_seed": args.room_seed, "room_type": args.room_type, "frames": args.frames,
                "width": args.width, "height": args.height, "fusion": args.fusion,
                "instance_fusion": fusion_settings(args.fusion)}  # fmt: skip
    path = save_recording(args.out, Recording(rec, args.voxel, settings))
    voxels = sum(int(f.changes.is_new.sum()) for f in rec)
    print(f"recorded {len(rec)} frames ({voxels:,} voxels at {args.voxel * 100:.0f} cm) in "
          f"{time.perf_counter() - t0:.1f} s -> {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return path


def build(rec: Recording, label: str, args) -> OnlinePipeline:
    """The pipeline of incremental method ``label`` (e.g. ``ins_np+unc``) on ``args.device``."""
    method, unc = parse_method(label)
    if args.artifact:
        net, plain = load_artifact(args.artifact, method, args.device)
    else:
        torch.manual_seed(0)
        model = InsConvNet(in_channels=3, m=32, levels=7, reps=2)
        net, plain = incremental_from_model(model, method, args.device), PlainNetwork(model, args.device)
    cfg = PipelineConfig(method=method, uncertainty=unc, theta=args.theta, refresh_every=args.refresh_every,
                         drift_around_refresh=False)  # fmt: skip
    min_size = max(3, int(round(50 * (0.05 / rec.voxel_size) ** 2)))
    fusion = InstanceFusion(**rec.meta.get("instance_fusion", {}))
    return OnlinePipeline(cfg, IncrementalNetwork(net, args.device, reference=plain),
                          ReconstructionConfig(voxel_size=rec.voxel_size),
                          clusterer=InstanceClusterer(min_size=min_size), instance_fusion=fusion)  # fmt: skip


def run_replay(args) -> list[dict]:
    rec = load_recording(args.recording)
    frames = rec.frames[: args.frames] if args.frames else rec.frames
    pipes = {label: build(rec, label, args) for label in args.methods}
    for p in pipes.values():  # warm-up (first-call allocations, kernel-map code paths), then reset
        replay(p, frames[:3])
        p.reference.forward(p.scene.coords(), p.scene.features())
        p.reset()
    records = {label: [] for label in pipes}
    full_net, full_joint = [], []
    ref = next(iter(pipes.values()))
    for i, fr in enumerate(frames):
        for label, pipe in pipes.items():
            records[label] += replay(pipe, [fr])
        if (i + 1) % args.full_every == 0 or i == len(frames) - 1:
            t0 = time.perf_counter()
            out, _ = ref.reference.forward(ref.scene.coords(), ref.scene.features())
            t1 = time.perf_counter()
            ref.clusterer(out.coords, torch.softmax(out.logits, 1), out.embedding)
            t2 = time.perf_counter()
            full_net.append(t1 - t0)
            full_joint.append(t2 - t0)
    rows = []
    for label, pipe in pipes.items():
        recs = records[label]
        pipe.finish(recs[-1])
        stage = {s: 1e3 * float(np.mean([r.timings.get(s, 0.0) for r in recs])) for s in STAGES}
        joint = [1e3 * sum(r.timings.get(s, 0.0) for s in JOINT_STAGES) for r in recs]
        rows.append({"label": label, "device": args.device, "voxel": rec.voxel_size, "frames": len(recs),
                     "voxels": len(pipe.scene), "points": float(np.mean([r.num_input for r in recs])),
                     "ins_net": stage["network"] + stage["refresh"], "ins_joint": float(np.mean(joint)),
                     "ins_joint_p95": float(np.percentile(joint, 95)), "full_net": 1e3 * float(np.mean(full_net)),
                     "full_joint": 1e3 * float(np.mean(full_joint)), "full_samples": len(full_net),
                     "stages": stage})  # fmt: skip
    return rows


def print_table(rows: list[dict]) -> None:
    print("| method | device | voxel | frames | final voxels | input / frame | network ms | joint ms (p95) | FPS joint "
          "| full network ms | full joint ms | network speed-up | joint speed-up |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} | {r['device']} | {r['voxel'] * 100:.0f} cm | {r['frames']} | {r['voxels']:,} | "
              f"{r['points']:,.0f} | {r['ins_net']:.1f} | {r['ins_joint']:.1f} ({r['ins_joint_p95']:.1f}) | "
              f"{1e3 / r['ins_joint']:.1f} | {r['full_net']:.1f} | {r['full_joint']:.1f} | "
              f"{r['full_net'] / r['ins_net']:.1f}x | {r['full_joint'] / r['ins_joint']:.1f}x |")  # fmt: skip
    print("\nTargets (issue 22, one H100-class GPU, 2 cm): ins_np+unc >= 30 FPS joint and >= 10x faster than full.")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="integrate the bench room, save its change sets (needs open3d)")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--voxel", type=float, default=0.02)
    r.add_argument("--frames", type=int, default=150)
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=240)
    r.add_argument("--room-seed", type=int, default=0)
    r.add_argument("--room-type", default="living_room")
    r.add_argument("--fusion", choices=("online", "paper"), default="online")
    p = sub.add_parser("replay", help="the stages after the TSDF on --device")
    p.add_argument("--recording", type=Path, required=True)
    p.add_argument("--device", default="cpu")
    p.add_argument("--methods", nargs="+", default=["ins_np+unc"])
    p.add_argument("--frames", type=int, default=None, help="replay only the first k frames")
    p.add_argument("--full-every", type=int, default=10, help="time the full baseline every k frames")
    p.add_argument("--refresh-every", type=int, default=100)
    p.add_argument("--theta", type=float, default=0.4)
    p.add_argument("--artifact", default=None, help="exported model (insconv.incremental.load)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.cmd == "record":
        record(args)
        return
    torch.set_num_threads(args.threads)
    rows = run_replay(args)
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
