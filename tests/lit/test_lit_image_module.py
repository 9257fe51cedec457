"""The 2D network's training through the real config (experiment=image2d) on scans in ScanNet's layout."""

import csv
import json
from pathlib import Path

import pytest
import torch
from data.roomkit import write_tiny_scan
from trainkit import compose_train

from insconv.lit.image_module import ImageSegLitModule
from insconv.tasks.train import train


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("image2d")
    for i, name in enumerate(["scene0000_00", "scene0001_00"]):
        write_tiny_scan(root, name, seed=i, n=8)
    (root / "scannetv2_train.txt").write_text("scene0000_00\n")
    (root / "scannetv2_val.txt").write_text("scene0001_00\n")
    return root


def _overrides(root: Path, out: Path, experiment: str = "image2d") -> list[str]:
    return [f"experiment={experiment}", "data.dataset=scannet", f"data.root={root}", "data.num_workers=0",
            "data.persistent_workers=false", "data.augment.crop=null", "data.batch_size=4", "data.val_frame_step=2",
            "model.width=8", "model.depth=2", "model.optimizer.lr=0.02", "logger=csv",
            "callbacks.progress_bar.refresh_rate=0", "trainer.enable_model_summary=false",
            "trainer.log_every_n_steps=1", "threads=1", f"paths.root_dir={out}", f"paths.output_dir={out}/run",
            f"hydra.run.dir={out}/run"]  # fmt: skip


def test_training_learns_the_frames_and_writes_a_loadable_checkpoint(scans, tmp_path):
    cfg = compose_train(_overrides(scans, tmp_path) + ["trainer.max_epochs=60", "trainer.check_val_every_n_epoch=60"])
    value = train(cfg)
    out = tmp_path / "run"
    summary = json.loads((out / "train.json").read_text())
    assert summary["optimized_metric"] == "val/miou" and summary["value"] == value and 0 < value <= 1
    assert "val_iou/floor" in summary["metrics"] and summary["epochs"] == 60
    rows = list(csv.DictReader(open(out / "csv" / "version_0" / "metrics.csv")))
    losses = [float(r["train/semantic_epoch"]) for r in rows if r.get("train/semantic_epoch")]
    assert len(losses) == 60 and losses[-1] < 0.2 * losses[0]
    assert summary["metrics"]["train/miou"] > 0.8  # one room's 8 frames fitted in 120 steps
    module = ImageSegLitModule.load_from_checkpoint(summary["best_checkpoint"], weights_only=True)
    assert module.hparams.width == 8 and module.net.depth == 2
    logits = module.net.eval()(torch.rand(1, 3, 60, 80))
    assert logits.shape == (1, 20, 60, 80)


def test_a_3d_loss_config_is_refused(scans, tmp_path):
    cfg = compose_train(_overrides(scans, tmp_path) + ["loss=default"])
    with pytest.raises(Exception, match=r"loss: the 2D network takes \['class_balance', 'class_weights'\]"):
        train(cfg)


def test_the_sparse_form_trains_on_the_new_pixels_and_serves_image_features(scans, tmp_path):
    """experiment=image2d_sparse: masks computed into the cache, the loss on the masked pixels; the
    checkpoint reads back as the sparse network, whose image features the 3D side takes as they come."""
    from insconv.image.scene_features import ImageFeatures
    from insconv.image.sparse_network import SparsePixelNet
    from insconv.lit.checkpoint import read_image_network

    cfg = compose_train(_overrides(scans, tmp_path, "image2d_sparse") + [
        "trainer.max_epochs=4", "trainer.check_val_every_n_epoch=4", f"data.pixel_masks.cache_dir={tmp_path / 'cache'}",
        "data.pixel_masks.voxel_size=0.1"])  # fmt: skip
    value = train(cfg)
    assert 0 < value <= 1 and sorted(p.name for p in (tmp_path / "cache" / "pixel_masks").iterdir()) == [
        "scene0000_00_100mm.npz", "scene0001_00_100mm.npz"]
    summary = json.loads((tmp_path / "run" / "train.json").read_text())
    net, record = read_image_network(summary["best_checkpoint"])
    assert isinstance(net, SparsePixelNet) and record["network"] == "sparse" and net.width == 8
    features = ImageFeatures(net, "sparse")
    frame = torch.randint(0, 255, (60, 80, 3), dtype=torch.uint8).numpy()
    probs = features.probabilities([frame])
    part = features.probabilities_at(frame, torch.arange(0, 60 * 80, 7))
    assert probs.shape == (1, 20, 60, 80) and part.shape == (686, 20)
    assert torch.allclose(probs.sum(1), torch.ones(1, 60, 80)) and features.record()["kind"] == "sparse"
