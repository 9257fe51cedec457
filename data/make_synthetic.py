"""Build the synthetic ScanNet-layout data set (rooms -> frames -> reconstruction -> cache).

    python data/make_synthetic.py --out data/synthetic                 # the default 24/6 set
    python data/make_synthetic.py --out data/synthetic_more --extra-train 96  # 120 / 6, same val rooms
    python data/make_synthetic.py --out data/syn2cm --voxel-size 0.02 --frames 400 --workers 2

Resumable: finished scenes are skipped; failing scenes are reported and the exit code is 1.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from insconv.data.synth.build import DEFAULT_CONFIG, ROOM_TYPES, build_dataset


def main(argv: list[str] | None = None) -> int:
    d = DEFAULT_CONFIG
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="data/synthetic", help="data set root (default: %(default)s)")
    p.add_argument("--train", type=int, default=d.num_train, help="training rooms (%(default)s)")
    p.add_argument("--val", type=int, default=d.num_val, help="validation rooms (%(default)s)")
    p.add_argument("--extra-train", type=int, default=d.extra_train,
                   help="training rooms numbered after the validation rooms: a superset of the set "
                        "without them, same validation rooms (%(default)s)")
    p.add_argument("--frames", type=int, default=d.frames, help="frames per room (%(default)s)")
    p.add_argument("--width", type=int, default=d.width, help="image width (%(default)s)")
    p.add_argument("--height", type=int, default=d.height, help="image height (%(default)s)")
    p.add_argument("--voxel-size", type=float, default=d.voxel_size, help="voxel size, m (%(default)s)")
    p.add_argument("--levels", type=float, nargs="+", default=list(d.levels),
                   help="completeness levels to cache, fractions of the trajectory (%(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="base seed (%(default)s)")
    p.add_argument("--room-types", nargs="+", default=list(d.room_types), choices=ROOM_TYPES)
    p.add_argument("--no-noise", action="store_true", help="render without sensor noise")
    p.add_argument("--no-catalog", action="store_true", help="procedural rooms only (no furniture)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (%(default)s)")
    p.add_argument("--force", action="store_true", help="rebuild finished scenes too")
    a = p.parse_args(argv)
    cfg = replace(d, num_train=a.train, num_val=a.val, extra_train=a.extra_train, frames=a.frames, width=a.width,
                  height=a.height, voxel_size=a.voxel_size, levels=tuple(a.levels), seed=a.seed,
                  room_types=tuple(a.room_types),
                  noise=not a.no_noise, use_catalog=not a.no_catalog)
    rep = build_dataset(a.out, cfg, workers=a.workers, progress=True, force=a.force)
    print(rep.summary())
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
