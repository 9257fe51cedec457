"""The online pipeline with the image2d input, the 2D network on the whole frame (``all``) against
new pixels only (``new``: the pixels whose voxel the frame's TSDF change set adds or changes,
exact on their receptive field): per-frame time of the 2D stage and of the whole pipeline, FPS,
the fraction of the frame's pixels the 2D network computes, and the final scenes' mIoU / AP@50
(the aggregates differ: ``new`` leaves out the views of unchanged voxels). Both modes run one
after the other on the same frames in one process.

    .venv/bin/python bench/image2d_online.py --artifact artifacts/img3d_s42          # val rooms, 120 frames each
    .venv/bin/python bench/image2d_online.py --artifact <dir> --scenes scene0024_00 --frames 40
    .venv/bin/python bench/image2d_online.py --artifact <dir> --sparse <sparse 2D ckpt>   # + SCN's sparse form
"""

from __future__ import annotations

import argparse
import csv
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from insconv.incremental.artifact import read_inputs
from insconv.tasks.online import run

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
MODES = ("all", "new")


def _run_mode(a: argparse.Namespace, mode: str, out: Path, image2d: Path | None = None) -> tuple[dict, np.ndarray]:
    """(summary of the method, image2d_pixels per frame); ``image2d``: another 2D checkpoint than the artifact's."""
    overrides = [f"artifact={a.artifact}", f"data.root={a.root}", f"data.split={a.split}",
                 f"data.max_frames={a.frames}", f"online.methods=[{a.method}]", f"out_dir={out}",
                 f"online.pipeline.image2d_pixels={mode}", f"threads={a.threads}", "online.outputs.ply=false",
                 "online.outputs.progress=false"]
    if image2d is not None:  # the artifact's projection settings with the other network
        rec = read_inputs(a.artifact)[0]["image2d"]
        overrides.append(f"online.image2d={{_target_:insconv.lit.checkpoint.image_features,checkpoint:'{image2d}',"
                         f"fill_radius:{rec['fill_radius']},frame_step:{rec['frame_step']}}}")
    if a.scenes:
        overrides.append(f"data.scenes=[{','.join(a.scenes)}]")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="online", overrides=overrides)
    summary = run(cfg)["methods"][a.method]
    with open(out / "frames.csv") as f:
        pixels = np.array([int(r["image2d_pixels"]) for r in csv.DictReader(f)])
    return summary, pixels


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artifact", type=Path, required=True, help="exported artifact with the image2d input")
    p.add_argument("--root", type=Path, default=Path("data/synthetic"), help="(%(default)s)")
    p.add_argument("--split", default="val", help="(%(default)s)")
    p.add_argument("--scenes", nargs="*", default=None, help="(default: the whole split)")
    p.add_argument("--frames", type=int, default=120, help="first frames of each scene (%(default)s)")
    p.add_argument("--method", default="ins_np+unc", help="(%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="(%(default)s)")
    p.add_argument("--sparse", type=Path, default=None, help="also new pixels through this sparse 2D network "
                   "(experiment=image2d_sparse) in place of the artifact's")  # fmt: skip
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:
            rows[mode] = _run_mode(a, mode, Path(tmp) / mode)
        if a.sparse is not None:
            rows["new, sparse form"] = _run_mode(a, "new", Path(tmp) / "sparse", a.sparse)
    frame_pixels = rows["all"][1]  # the dense mode computes every pixel of every frame
    print(f"{a.artifact}, {a.split} {'/'.join(a.scenes) if a.scenes else 'split'}, first {a.frames} frames, "
          f"{a.method}, {a.threads} thread(s), {platform.processor() or platform.machine()}\n")  # fmt: skip
    print("| 2D pixels | pixels computed (mean / median) | 2D stage ms | pipeline ms | FPS | mIoU | AP@50 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for mode, (s, pixels) in rows.items():
        frac = pixels / np.maximum(frame_pixels, 1)
        t, m = s["timing"], s["metrics"]
        print(f"| {mode} | {100 * frac.mean():.1f} / {100 * np.median(frac):.1f} % | {t['stages_ms']['image2d']:.1f} | "
              f"{t['total_ms']:.1f} | {t['fps']:.2f} | {m['miou']:.1f} | {m['ap50']:.1f} |")  # fmt: skip
    base = rows["all"][0]["timing"]["stages_ms"]["image2d"]
    print("\n2D stage against all: " + ", ".join(f"{mode} {s['timing']['stages_ms']['image2d'] / base:.2f}"
                                                 for mode, (s, _) in rows.items() if mode != "all"))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
