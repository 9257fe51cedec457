"""Look at a data set: coloured PLYs, a frame contact sheet, a top view, a statistics table.

    python data/inspect_scene.py --root data/synthetic --scene scene0000_00 --out outputs/inspect
    python data/inspect_scene.py --root data/synthetic --stats            # markdown table only

For the scene: <out>/<scene>_{rgb,semantic,instance}.ply (reconstructed voxels at --level, or
mesh vertices with --source mesh), <out>/<scene>_frames.png (RGB / depth / semantic / instance
of --frames evenly spaced frames) and <out>/<scene>_top.png (top view, RGB and semantic);
--overview PATH writes only the frames + top view picture (docs/DATA.md uses it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def contact_sheet(scan_dir: Path, out: Path, n: int = 4, dpi: int = 80) -> Path:
    """PNG grid: one row per frame, columns RGB, depth, semantic, instance; a frame whose pose
    the readers would reject (and skip) is marked in red with the reason."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from insconv.data.datasets.scannet import scan_frames
    from insconv.data.labels import colorize, instance_colors

    seq = scan_frames(scan_dir)
    if seq is None or len(seq) == 0:
        raise ValueError(f"{scan_dir}: no frames to show")
    ids = np.unique(np.linspace(0, len(seq) - 1, n).round().astype(int))
    cols = 4 if seq.has_labels else 2
    fig, axes = plt.subplots(len(ids), cols, figsize=(2.4 * cols, 1.9 * len(ids)), squeeze=False)
    for r, i in enumerate(ids):
        f = seq.frame(int(i))
        panels = [("RGB", f.color), ("depth (m)", f.depth)]
        if seq.has_labels:
            panels += [("semantic", colorize(f.semantic)),
                       ("instance", instance_colors(f.instance.reshape(-1)).reshape(f.color.shape))]
        for c, (title, img) in enumerate(panels):
            ax = axes[r, c]
            if img.ndim == 2:
                im = ax.imshow(np.where(img > 0, img, np.nan), cmap="viridis")
                fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02)
            else:
                ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=9)
        label = f"frame {seq.frame_id(int(i))}"
        try:
            seq.pose(int(i))
        except ValueError as e:  # the pipelines skip this frame: say so on the sheet
            label += "\nINVALID POSE (skipped)"
            axes[r, 0].set_title(str(e).rsplit(": ", 1)[-1][:48], fontsize=6, color="red", loc="left")
            for ax in axes[r]:
                for side in ax.spines.values():
                    side.set_edgecolor("red")
                    side.set_linewidth(2)
        axes[r, 0].set_ylabel(label, fontsize=8, color="red" if "INVALID" in label else "black")
    fig.suptitle(scan_dir.name, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return _shrink_png(out)


def top_view(scene, out: Path, dpi: int = 80) -> Path:
    """PNG: the voxels seen from above (ceiling removed), coloured by RGB and by semantic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from insconv.data.labels import colorize

    xyz = scene.coords
    keep = xyz[:, 2] < xyz[:, 2].max() - 0.15
    xyz, rgb, sem = xyz[keep], scene.colors[keep], scene.semantic[keep]
    order = np.argsort(xyz[:, 2])
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    size = max(0.5, 4.0 * (scene.voxel_size or 0.05) / 0.05)
    for ax, col, title in ((axes[0], rgb, "RGB"), (axes[1], colorize(sem), "semantic (ScanNet-20)")):
        ax.scatter(xyz[order, 0], xyz[order, 1], c=col[order] / 255.0, s=size, marker="s", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{scene.name}: {len(scene)} voxels", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return _shrink_png(out)


def overview(scan_dir: Path, scene, out: Path, n: int = 3) -> Path:
    """One PNG: the frame contact sheet above the top view (for docs/DATA.md)."""
    import tempfile

    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        a = Image.open(contact_sheet(scan_dir, Path(tmp) / "a.png", n)).convert("RGB")
        b = Image.open(top_view(scene, Path(tmp) / "b.png")).convert("RGB")
        w = max(a.width, b.width)
        canvas = Image.new("RGB", (w, a.height + b.height), "white")
        canvas.paste(a, ((w - a.width) // 2, 0))
        canvas.paste(b, ((w - b.width) // 2, a.height))
        canvas.save(out)
    return _shrink_png(out)


def _shrink_png(path: Path) -> Path:
    from PIL import Image

    with Image.open(path) as im:
        q = im.convert("RGB").quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    q.save(path, optimize=True)
    return path


def main(argv: list[str] | None = None) -> int:
    from insconv.data.cache import SceneCache, dataset_statistics, statistics_table
    from insconv.data.datasets.ply import write_scene_ply

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="data set root (scans/ and cache/)")
    p.add_argument("--cache", default=None, help="cache root (default: <root>/cache)")
    p.add_argument("--scene", default=None, help="scene to show (default: the first cached one)")
    p.add_argument("--out", default="outputs/inspect", help="output folder (%(default)s)")
    p.add_argument("--source", choices=("recon", "mesh"), default="recon")
    p.add_argument("--level", type=float, default=1.0, help="completeness level for --source recon")
    p.add_argument("--frames", type=int, default=4, help="frames in the contact sheet (%(default)s)")
    p.add_argument("--stats", action="store_true", help="print the statistics table only")
    p.add_argument("--overview", default=None, help="only write the frames + top view picture to this PNG")
    a = p.parse_args(argv)
    root = Path(a.root)
    cache_root = Path(a.cache) if a.cache else root / "cache"
    cache = SceneCache(cache_root)
    names = cache.names()
    if not names:
        print(f"no cached scenes under {cache_root}", file=sys.stderr)
        return 1
    if a.stats:
        print(statistics_table(dataset_statistics(cache_root)))
        return 0
    name = a.scene or names[0]
    if name not in names:
        print(f"scene {name!r} is not cached under {cache_root}", file=sys.stderr)
        return 1
    scene = cache.scene(name) if a.source == "mesh" else cache.partial(name, a.level)
    scan = root / "scans" / name
    if a.overview:
        print(overview(scan, scene, Path(a.overview), a.frames))
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for mode in ("rgb", "semantic", "instance"):
        print(write_scene_ply(out / f"{name}_{mode}.ply", scene, mode))
    if (scan / "pose").is_dir():
        print(contact_sheet(scan, out / f"{name}_frames.png", a.frames))
    if scene.voxel_size is not None:
        print(top_view(scene, out / f"{name}_top.png"))
    print(statistics_table(dataset_statistics(cache_root, [name])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
