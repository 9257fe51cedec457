"""Long online run: memory against voxel count and drift around every refresh.

One synthetic room scanned for ``--frames`` frames (default 2000, the trajectory loop walked
``--loops`` times) at 5 cm through the online runner (``run_sequence``), with a full refresh
every 100 frames; network, selection, clustering and instance-fusion settings as in
``bench/online.py`` (the shipped online defaults). Prints, as markdown: state bytes per voxel,
the TSDF blocks and process RSS at checkpoints (state = voxel scene + stored outputs + the
incremental network's caches + the fusion states; it must grow with the voxel count only),
and the error of the stored outputs against a full forward just before each refresh and on
the frame after it.

    .venv/bin/python bench/online_long.py                          # random m32 weights, ins_np
    .venv/bin/python bench/online_long.py --artifact artifacts/m32 --method ins_np+unc
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from benchkit.online_room import add_bench_arguments, build

from insconv.data.recon.tsdf import MeshLabeler
from insconv.data.scene import InMemorySequence
from insconv.data.synth.render import RoomRenderer
from insconv.data.synth.rooms import generate_room
from insconv.data.synth.trajectory import generate_trajectory
from insconv.online.runner import RunSettings, SequenceInput, run_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_bench_arguments(ap)  # network, selection and fusion options as in bench/online.py
    ap.set_defaults(frames=2000)
    ap.add_argument("--loops", type=float, default=3.0)
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--method", default="ins_np")
    ap.add_argument("--use-refresh-outputs", action="store_true", help="refresh outputs replace the labels")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    room = generate_room(args.room_seed, args.room_type)
    traj = generate_trajectory(room, args.frames, args.room_seed, args.width, args.height, loops=args.loops)
    renderer = RoomRenderer(room, traj.intrinsic, traj.width, traj.height)
    seq = InMemorySequence(traj.intrinsic, traj.poses, lambda i: renderer.render(traj.poses[i], index=i),
                           traj.width, traj.height, name=room.name)
    labeler = MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=0.1)
    pipe = build(args, args.voxel, args.method, use_refresh_outputs=args.use_refresh_outputs,
                 drift_around_refresh=True)
    t0 = time.perf_counter()
    res = run_sequence(pipe, SequenceInput(room.name, seq, labeler), RunSettings(progress=True))
    wall = time.perf_counter() - t0

    t = res.timing()
    print(f"# bench/online_long.py: {room.name}, {args.frames} frames ({args.loops} loops), "
          f"{100 * args.voxel:.0f} cm, {args.method}, "
          f"{'artifact ' + args.artifact if args.artifact else 'm32, random weights'}, "
          f"refresh every {args.refresh_every} (outputs {'used' if args.use_refresh_outputs else 'discarded'}); "
          f"{torch.get_num_threads()} threads; wall {wall:.0f} s\n")
    print(f"processed {len(res.records)} frames, skipped {len(res.skipped)}, final voxels {res.memory[-1][1]}, "
          f"mean segmentation {t['segmentation_ms']:.1f} ms / frame, network {t['network_ms']:.1f} ms, "
          f"points / frame {t['points']:.0f}\n")
    print("| frame | voxels | state MiB | state bytes / voxel | TSDF blocks MiB | RSS MiB |")
    print("| --- | --- | --- | --- | --- | --- |")
    mem = res.memory
    for j in np.unique(np.linspace(0, len(mem) - 1, 11).astype(int)):
        f, v, b, t, r = mem[j]
        print(f"| {f} | {v} | {b / 2**20:.1f} | {b / max(v, 1):.0f} | {t / 2**20:.1f} | {r / 2**20:.0f} |")
    print("\nError against a full forward of the current scene: `network` = the incremental network's own"
          " estimate at every site (what a refresh resets), `stored` = the pipeline's latest outputs per voxel"
          " (a voxel keeps the output of its last update), `updated` = the frame's updated voxels.\n")
    print("| frame | when | MSE network (1e-3) | argmax changed network (%) | MSE stored (1e-3) "
          "| argmax changed stored (%) | MSE updated (1e-3) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for d in res.drift():
        net = d.get("network", {})
        print(f"| {d['frame']} | {d['kind']} | {1e3 * net.get('mse', float('nan')):.3f} | "
              f"{100 * net.get('changed_argmax', float('nan')):.2f} | {1e3 * d['all']['mse']:.3f} | "
              f"{100 * d['all']['changed_argmax']:.2f} | {1e3 * d['updated']['mse']:.3f} |")


if __name__ == "__main__":
    main()
