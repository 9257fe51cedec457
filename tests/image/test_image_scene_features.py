"""Image features of cached scenes: per completeness prefix, equal to a direct aggregation of the
2D network's probabilities over the prefix's frames; read into groups as the image2d input."""

import numpy as np
import pytest
import torch
from data.roomkit import write_tiny_scan

from insconv.data.cache import SceneCache
from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.scene import IMAGE2D_CHANNELS
from insconv.data.train.datamodule import InsConvDataModule
from insconv.image import ImageSegNet, ViewAggregate, backproject_pixels
from insconv.image.scene_features import ImageFeatures
from insconv.lit.checkpoint import CheckpointError, image_features, read_image_network

VOXEL = 0.1


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene_features")
    raw = root / "raw"
    for i, name in enumerate(["scene0000_00", "scene0001_00"]):
        write_tiny_scan(raw, name, seed=i, n=8)
    (raw / "scannetv2_train.txt").write_text("scene0000_00\n")
    (raw / "scannetv2_val.txt").write_text("scene0001_00\n")
    torch.manual_seed(0)
    net = ImageSegNet(width=4, depth=2)
    with torch.no_grad():  # non-trivial BatchNorm statistics
        net.train()(torch.rand(4, 3, 60, 80))
    ckpt = root / "image2d.pt"
    torch.save(net.state_dict(), ckpt)
    return root, raw, ckpt


def _dm(root, raw, ckpt, **kw):
    return InsConvDataModule(dataset="scannet", root=str(root), raw_root=str(raw), cache_dir=str(root / "cache"),
                             voxel_size=VOXEL, features=("color", "image2d"), max_voxels=None,
                             image2d=image_features(str(ckpt), batch_size=3), **kw)  # fmt: skip


def test_features_per_level_equal_a_direct_aggregation_of_the_prefix(scans):
    root, raw, ckpt = scans
    dm = _dm(root, raw, ckpt)
    dm.prepare_data()
    tag = dm.image2d.tag
    cache = SceneCache(root / "cache", image2d=tag)
    net, _ = read_image_network(ckpt)
    for name in ("scene0000_00", "scene0001_00"):
        assert cache.has_image_features(name, tag)
        seq = ScanNetDataset(raw).frames(name)
        prefix = cache.meta(name)["stats"]["prefix"]
        for lv in cache.levels(name):
            scene = cache.partial(name, lv)
            assert scene.image2d.shape == (len(scene), IMAGE2D_CHANNELS)
            agg = ViewAggregate(net.num_classes)
            for i in range(prefix[f"{lv:.3f}"]):
                fr = seq.frame(i)
                with torch.no_grad():
                    p = torch.softmax(net(torch.from_numpy(fr.color).permute(2, 0, 1)[None].float() / 255), 1)[0]
                pix, grid = backproject_pixels(fr.depth, seq.intrinsic, seq.pose(i), VOXEL)
                agg.add(grid, p.reshape(p.shape[0], -1)[:, pix].T)
            want = agg.query(torch.from_numpy(scene.grid)).numpy()
            np.testing.assert_allclose(scene.image2d, want, atol=2e-3, rtol=2e-3)  # stored as float16
            hit = scene.image2d[:, -1] > 0
            assert hit.mean() > 0.8  # most reconstructed voxels are hit by some pixel
            np.testing.assert_allclose(scene.image2d[hit, :20].sum(1), 1.0, atol=1e-2)  # mean probabilities
    assert dm.image2d.ensure(root / "cache", ["scene0000_00"], ScanNetDataset(raw).scan_dir) == 0  # cached


def test_groups_carry_the_features_after_colour(scans):
    root, raw, ckpt = scans
    dm = _dm(root, raw, ckpt)
    dm.prepare_data()
    dm.setup("fit")
    assert dm.in_channels == 3 + IMAGE2D_CHANNELS
    group = dm.val_set[0]
    scene = SceneCache(root / "cache", image2d=dm.image2d.tag).complete("scene0001_00")
    order = np.lexsort(scene.grid.T[::-1])
    np.testing.assert_array_equal(group.complete.grid, scene.grid[order])
    np.testing.assert_array_equal(group.complete.feats[:, 3:], scene.image2d[order])


def test_a_mismatched_network_or_config_is_refused(scans, tmp_path):
    root, raw, ckpt = scans
    with pytest.raises(ValueError, match=r"5 classes, but the 3D input needs 20"):
        ImageFeatures(ImageSegNet(num_classes=5, width=4, depth=2), "x")
    with pytest.raises(ValueError, match=r"takes 4 input channels, the frames give 3"):
        ImageFeatures(ImageSegNet(in_channels=4, width=4, depth=2), "x")
    bad = tmp_path / "bad.pt"
    torch.save({"w": torch.zeros(2)}, bad)
    with pytest.raises(CheckpointError, match="not a 2D network state dict"):
        read_image_network(bad)
    with pytest.raises(CheckpointError, match=r"data.image2d.checkpoint: not set; train the 2D network first"):
        image_features(None)
    with pytest.raises(ValueError, match="lists 'image2d' but data.image2d"):
        InsConvDataModule(dataset="scannet", root=str(root), features=("color", "image2d"))
    with pytest.raises(ValueError, match="does not list 'image2d'"):
        InsConvDataModule(dataset="scannet", root=str(root), image2d=image_features(str(ckpt)))
    assert ImageFeatures(ImageSegNet(width=4, depth=2), "abc", frame_step=3).tag == "abc_step3"  # its own files
    uncomputed = SceneCache(root / "cache", image2d="0123456789ab")
    with pytest.raises(ValueError, match=r"image2d_0123456789ab.npy: missing file"):
        uncomputed.complete("scene0000_00")


def test_a_3d_network_trained_on_image_features_records_its_2d_network(scans):
    """experiment=synthetic_image2d: the LightningModule's hyper-parameters name the 2D checkpoint,
    its tag and projection settings (what export and the online pipeline read)."""
    import hashlib

    from trainkit import compose_train

    from insconv.tasks.train import build_data_and_model

    root, raw, ckpt = scans
    cfg = compose_train(["experiment=synthetic_image2d", "data.dataset=scannet", f"data.root={raw}",
                         f"data.cache_dir={root / 'cache'}", f"data.image2d.checkpoint={ckpt}"])  # fmt: skip
    _, model = build_data_and_model(cfg)
    record = model.hparams["image2d"]
    assert record["checkpoint"] == str(ckpt.resolve()) and record["fill_radius"] == 1
    assert record["checkpoint_tag"] == hashlib.sha1(ckpt.read_bytes()).hexdigest()[:12]
    assert record["network"] == {"in_channels": 3, "num_classes": 20, "width": 4, "depth": 2}


def test_train_export_and_run_online_with_image_features(scans, tmp_path):
    """The 2D-3D chain on tiny scans: the main job with image features trains, its export carries the
    2D network it recorded, and the online pipeline runs from that artifact alone."""
    import json

    from hydra import compose, initialize_config_dir
    from trainkit import CONF_DIR, compose_train

    from insconv.tasks.export import export
    from insconv.tasks.online import run
    from insconv.tasks.train import train

    root, raw, ckpt = scans
    out = tmp_path / "train"
    train(compose_train([
        "experiment=synthetic_image2d", "data.dataset=scannet", f"data.root={raw}", f"data.raw_root={raw}",
        f"data.cache_dir={root / 'cache'}", f"data.image2d.checkpoint={ckpt}", f"data.voxel_size={VOXEL}",
        "data.max_voxels=null", "data.num_workers=0", "data.persistent_workers=false", "model.m=4",
        "model.levels=2", "model.embed_dim=4", "logger=csv", "callbacks.progress_bar.refresh_rate=0",
        "trainer.enable_model_summary=false", "trainer.max_epochs=1", "trainer.check_val_every_n_epoch=1",
        "threads=1", f"paths.root_dir={out}", f"paths.output_dir={out}/run", f"hydra.run.dir={out}/run"]))  # fmt: skip
    best = json.loads((out / "run" / "train.json").read_text())["best_checkpoint"]
    art = tmp_path / "art"
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        export(compose("export", overrides=["export=quick", "threads=1", f"ckpt={best}", f"out_dir={art}"]))
        cfg = compose("online", overrides=[f"artifact={art}", f"data.root={raw}", "online.methods=[ins_np]",
                                           f"out_dir={tmp_path / 'online'}", "online.outputs.progress=false",
                                           f"online.reconstruction.voxel_size={VOXEL}", "threads=1"])  # fmt: skip
    summary = run(cfg)
    assert summary["methods"]["ins_np"]["timing"]["stages_ms"]["image2d"] > 0
    assert summary["methods"]["ins_np"]["metrics"]["miou"] is not None
