"""The bench/ scripts still run end to end on tiny settings (slow: ~1.5 min in all; not the
speed targets, which the scripts print and docs/BENCHMARKS.md records)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
TINY_ROOM = ["--voxels", "0.1", "--frames", "6", "--width", "80", "--height", "60", "--threads", "1"]


@pytest.mark.slow
@pytest.mark.parametrize("script, args, expect", [
    ("online.py", [*TINY_ROOM, "--methods", "ins_np+unc", "--full-every", "3"], "| 10 cm | ins_np+unc |"),
    ("online_levels.py", TINY_ROOM, "With the conv matmuls at their floor"),
    ("online_long.py", ["--frames", "8", "--voxel", "0.1", "--width", "80", "--height", "60", "--refresh-every", "4",
                        "--threads", "1"], "before_refresh"),
    ("gemm_shapes.py", ["--rows", "40", "3", "--cold-mb", "4", "--repeats", "1"], "| 1 | 64 | 3 |"),
    ("fusion_state.py", ["--voxels", "2000", "--new", "50", "--seen", "100", "--frames", "5"], "| 2000 |"),
    ("train_step.py", ["--quick", "--no-spconv", "--models", "small"], "| small | 5 cm | insconv |"),
    ("incremental.py", ["--quick", "--threads", "1"], "## Summary"),
])  # fmt: skip
def test_bench_script_runs(script, args, expect, tmp_path):
    res = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True,
                         timeout=600, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert expect in res.stdout, res.stdout[-3000:]


def test_hand_feature_baseline_runs(tiny_cache_dir, tmp_path):
    out = tmp_path / "baseline.json"
    res = subprocess.run([sys.executable, str(BENCH / "hand_features.py"), "--cache", str(tiny_cache_dir),
                          "--split-dir", str(tiny_cache_dir), "--samples", "3000", "--iters", "5", "--seeds", "0", "1",
                          "--score-train", "2", "--json", str(out)], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "hand-feature baseline: val mIoU" in res.stdout and "| 1 |" in res.stdout, res.stdout[-3000:]
    assert "4 train / 2 val rooms" in res.stdout and "(train figures on the first 2)" in res.stdout
    runs = json.loads(out.read_text())["runs"]
    assert [r["seed"] for r in runs] == [0, 1]
    assert all(0.3 < r["train"]["miou"] <= 1.0 and 0.0 <= r["val"]["miou"] <= 1.0 for r in runs)


def test_train_probe_runs(tiny_cache_dir, tmp_path):
    res = subprocess.run([sys.executable, str(BENCH / "train_probe.py"), "--cache", str(tiny_cache_dir),
                          "--split-dir", str(tiny_cache_dir), "--voxel-size", "0.1", "--steps", "4",
                          "--eval-every", "2", "--recal", "2", "--batch-size", "2", "--class-balance", "0.5"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    for row in ("| 2 |", "| 4 |", "| running |", "| recal |", "| batch |", "steps/s"):
        assert row in res.stdout, res.stdout[-3000:]


def test_train_step_main_job_runs(tiny_cache_dir, tmp_path):
    out = tmp_path / "steps.json"
    over = ["data=scannet", f"data.root={tmp_path}/data", f"data.cache_dir={tiny_cache_dir}",
            f"data.split_dir={tiny_cache_dir}", "data.raw_root=null", "data.voxel_size=0.1", "data.max_voxels=null"]
    res = subprocess.run([sys.executable, str(BENCH / "train_step.py"), "--models", "small", "--voxels", "0.05",
                          "--rounds", "2", "--warmup", "1", "--no-spconv", "--main-job", "--override", *over,
                          "--json", str(out)], capture_output=True, text=True, timeout=600, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| small (main job) | 10 cm | insconv |" in res.stdout, res.stdout[-3000:]
    main = [r for r in json.loads(out.read_text()) if r["model"] == "small (main job)"][0]
    assert main["groups_per_step"] == 2 and main["loader_s_per_group"] > 0 and main["step_s"] > 0
    assert main["conv_gflop_step"] > 0 and main["gemm_peak_gflops"] > 0
    assert "loader" in res.stdout and "GEMM peak" in res.stdout


def test_results_script_trains_exports_and_tabulates_over_seeds(tiny_cache_dir, tmp_path):
    """bench/results.sh end to end on tiny settings: two seeds x (main, no consistency) trained
    and exported, the ablation over both seeds written with spreads and the models' note."""
    import os

    from online.onlinekit import write_tiny_dataset
    from trainkit import tiny_overrides

    repo = BENCH.parent
    root = tmp_path / "online_ds"
    write_tiny_dataset(root, n=3)
    train = [o for o in tiny_overrides(tiny_cache_dir, tmp_path) if not o.startswith(("hydra.", "paths.output_dir"))]
    ablation = [f"data.root={root}", "online.reconstruction.voxel_size=0.1", "online.clustering.min_size=3",
                "online.eval.min_region_size=3", "online.pipeline.refresh_every=3"]  # fmt: skip
    results = tmp_path / "docs" / "RESULTS.md"
    env = dict(os.environ, PY=sys.executable, SEEDS="1 2", RUNS=str(tmp_path / "runs"), ART=str(tmp_path / "art"),
               OUT=str(tmp_path / "out"), RESULTS=str(results), SCENES="null", FRAME_STEP="1",
               TRAIN_OVERRIDES=" ".join([*train, "trainer.max_epochs=1", "validate_best=false"]),
               EXPORT_OVERRIDES="export=quick", ABLATION_OVERRIDES=" ".join(ablation),
               WANDB_MODE="offline")  # fmt: skip
    res = subprocess.run(["bash", str(BENCH / "results.sh")], cwd=repo, env=env, capture_output=True, text=True,
                         timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stderr[-4000:]
    for kind in ("main", "no_consistency"):
        for seed in (1, 2):
            assert (tmp_path / "runs" / f"{kind}_s{seed}" / "train.json").is_file()
            assert (tmp_path / "art" / f"{kind}_s{seed}" / "format.json").is_file()
    text = results.read_text()
    assert "model sets: 2 (training seeds 1, 2)" in text and "Written by bash bench/results.sh" in text
    assert "## Table 6" in text and "Not run" not in text and " +- " in text
    summary = json.loads((tmp_path / "out" / "ablation" / "ablation.json").read_text())
    assert [s["seed"] for s in summary["model_sets"]] == [1, 2]


def test_image2d_baseline_runs(tmp_path):
    """The 2D-only baseline on two tiny scans: features computed into the cache, one row per split and level."""
    import torch
    from data.roomkit import write_tiny_scan

    from insconv.data.train.datamodule import InsConvDataModule
    from insconv.image import ImageSegNet

    raw = tmp_path / "raw"
    for i, name in enumerate(["scene0000_00", "scene0001_00"]):
        write_tiny_scan(raw, name, seed=i, n=6)
    (raw / "scannetv2_train.txt").write_text("scene0000_00\n")
    (raw / "scannetv2_val.txt").write_text("scene0001_00\n")
    InsConvDataModule(dataset="scannet", root=str(raw), raw_root=str(raw), cache_dir=str(tmp_path / "cache"),
                      voxel_size=0.1).prepare_data()  # fmt: skip
    ckpt = tmp_path / "image2d.pt"
    torch.save(ImageSegNet(width=4, depth=2).state_dict(), ckpt)
    out = tmp_path / "baseline.json"
    res = subprocess.run([sys.executable, str(BENCH / "image2d_baseline.py"), "--checkpoint", str(ckpt), "--root",
                          str(raw), "--cache", str(tmp_path / "cache"), "--pixel-frame-step", "3", "--json", str(out)],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| train | 1 |" in res.stdout and "| val | 1 |" in res.stdout and "| 1.000 |" in res.stdout, res.stdout
    val = json.loads(out.read_text())["splits"]["val"]
    assert val["pixels"]["frames"] == 2 and 0.8 < val["levels"]["1.000"]["hit"] <= 1.0


def test_image2d_new_pixels_runs(tmp_path):
    """New-pixel 2D inference against the dense run on a tiny scan: exact, one table."""
    from data.roomkit import write_tiny_scan

    _, _, scan = write_tiny_scan(tmp_path, "scene0000_00", n=4)
    res = subprocess.run([sys.executable, str(BENCH / "image2d_new_pixels.py"), "--scan", str(scan), "--frames", "4",
                          "--voxel-size", "0.1"], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| median |" in res.stdout and "served / dense" in res.stdout, res.stdout
    cols = res.stdout.split("| median |")[1].split("|")
    assert float(cols[7]) < 1e-4  # the max abs deviation
    assert float(cols[2].rstrip(" %")) <= float(cols[1].rstrip(" %"))  # the floor below the boxes' work


def test_image2d_online_runs(tmp_path):
    """The pipeline with the whole frame against new pixels only, from an artifact with a 2D network."""
    from online.onlinekit import write_image2d_artifact, write_tiny_dataset

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=4)
    art = write_image2d_artifact(tmp_path / "artifact")
    sparse = _sparse_checkpoint(tmp_path / "sparse.pt")
    res = subprocess.run([sys.executable, str(BENCH / "image2d_online.py"), "--artifact", str(art), "--root",
                          str(root), "--frames", "4", "--sparse", str(sparse)], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| all | 100.0 / 100.0 % |" in res.stdout and "| new |" in res.stdout, res.stdout
    assert "| new, sparse form |" in res.stdout
    assert "2D stage against all: new " in res.stdout


def _sparse_checkpoint(path):
    import torch

    from insconv.image.sparse_network import SparsePixelNet

    torch.save(SparsePixelNet(width=4, depth=2).state_dict(), path)
    return path


def test_image2d_sparse_runs(tmp_path):
    """The sparse form against the dense network on a tiny scan's new pixels: one row each."""
    import torch
    from online.onlinekit import write_tiny_dataset

    from insconv.image import ImageSegNet

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=4)
    dense = tmp_path / "dense.pt"
    torch.save(ImageSegNet(width=4, depth=2).state_dict(), dense)
    res = subprocess.run([sys.executable, str(BENCH / "image2d_sparse.py"), "--dense", str(dense), "--sparse",
                          str(_sparse_checkpoint(tmp_path / "sparse.pt")), "--root", str(root), "--frame-step", "1",
                          "--voxel-size", "0.1"], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    for row in ("| dense, whole frame | all |", "| exact new-pixel form | new |", "| sparse form | new |"):
        assert row in res.stdout, res.stdout
