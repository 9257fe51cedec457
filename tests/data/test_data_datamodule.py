"""InsConvDataModule: per-scene splits, cache reading, loaders, ranks, bad input."""

import numpy as np
import pytest
from trainkit import write_cache

from insconv.data.train.collate import GroupBatch
from insconv.data.train.datamodule import InsConvDataModule, hash_split, read_split


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("dm_cache")
    return write_cache(root, ["s0", "s1", "s2", "s3"], seed=2, voxel_size=0.1,
                       splits={"train": ["s0", "s1", "s2"], "val": ["s3"]})  # fmt: skip


def _dm(cache, **kw):
    kw.setdefault("voxel_size", 0.1)
    return InsConvDataModule(dataset="scannet", root=str(cache), cache_dir=str(cache), **kw)


def test_split_files_and_loaders(cache):
    dm = _dm(cache, features=["color", "normal", "tsdf"], num_partial=1)
    assert dm.in_channels == 7
    dm.prepare_data()  # cache present: nothing to do
    assert dm.split_names() == (["s0", "s1", "s2"], ["s3"])
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert len(batches) == 3 and all(isinstance(b, GroupBatch) for b in batches)
    assert sorted(b.names[0] for b in batches) == ["s0", "s1", "s2"]
    assert all(b.num_members == 2 and b.feats.shape[1] == 7 for b in batches)
    (val,) = list(dm.val_dataloader())
    assert val.names == ["s3"] and val.member_level.tolist() == [1.0, 0.5]


def test_epoch_changes_order_and_augmentation_deterministically(cache):
    dm = _dm(cache, batch_size=3)
    dm.setup()
    loader = dm.train_dataloader()
    loader.sampler.set_epoch(0)
    a = next(iter(loader))
    loader.sampler.set_epoch(0)
    b = next(iter(loader))
    loader.sampler.set_epoch(1)
    c = next(iter(loader))
    assert a.names == b.names and np.array_equal(a.coords.numpy(), b.coords.numpy())
    assert a.num_groups == 3
    assert a.names != c.names or not np.array_equal(a.feats.numpy()[:50], c.feats.numpy()[:50])


def test_hash_split_without_split_files(tmp_path):
    root = write_cache(tmp_path, [f"r{i}" for i in range(10)], voxel_size=0.1)
    dm = _dm(root, val_fraction=0.3)
    train, val = dm.split_names()
    assert sorted(train + val) == [f"r{i}" for i in range(10)] and val and not set(train) & set(val)
    t2, v2 = hash_split([f"r{i}" for i in range(10)] + ["zzz"], 0.3)
    assert set(val) <= set(v2) | {"zzz"} and set(v2) - {"zzz"} == set(val)  # stable under additions
    with pytest.raises(ValueError, match="val_fraction"):
        hash_split(["a"], 1.0)


def test_split_with_missing_scenes_warns(cache, tmp_path):
    (tmp_path / "scannetv2_train.txt").write_text("s0\n# comment\n\nmissing\n")
    (tmp_path / "scannetv2_val.txt").write_text("s3\n")
    assert read_split(tmp_path / "scannetv2_train.txt") == ["s0", "missing"]
    dm = _dm(cache, split_dir=str(tmp_path))
    with pytest.warns(UserWarning, match="not in the cache"):
        assert dm.split_names() == (["s0"], ["s3"])


def test_ranks_split_the_training_scenes(cache):
    class FakeTrainer:
        world_size = 2

        def __init__(self, rank):
            self.global_rank = rank

    seen = []
    for rank in (0, 1):
        dm = _dm(cache, batch_size=2)  # groups per step over both ranks: one each
        dm.trainer = FakeTrainer(rank)
        dm.setup()
        assert dm.per_process_batch_size() == 1
        seen.append([b.names[0] for b in dm.train_dataloader()])
    assert len(seen[0]) == len(seen[1]) == 2  # 3 scenes padded to 4 over 2 ranks
    assert set(seen[0]) | set(seen[1]) == {"s0", "s1", "s2"}
    dm = _dm(cache, batch_size=3)
    dm.trainer = FakeTrainer(0)
    with pytest.raises(ValueError, match=r"data.batch_size=3 groups per step cannot be split over 2 processes"):
        dm.train_dataloader()


def test_bad_input(tmp_path, cache):
    with pytest.raises(ValueError, match="dataset"):
        InsConvDataModule(dataset="nyu")
    with pytest.raises(ValueError, match="batch_size"):
        _dm(cache, batch_size=0)
    empty = tmp_path / "empty"
    empty.mkdir()
    dm = InsConvDataModule(dataset="scannet", root=str(empty), cache_dir=str(empty))
    with pytest.raises(ValueError, match="raw_root"):
        dm.prepare_data()
    with pytest.raises(ValueError, match="no cached scenes"):
        dm.split_names()
    with pytest.raises(ValueError, match="completeness"):
        _dm(cache, completeness={"distribution": "normal"})
    with pytest.raises(ValueError, match="augment"):
        _dm(cache, augment={"scale": [2.0, 1.0]})


def test_scannet_config_builds_its_cache_from_a_raw_root(tmp_path):
    """The real ``data=scannet`` config on a raw ScanNet v2 root: prepare_data caches the scans
    (mesh points and reconstructions), the split files choose the scenes, a batch comes out."""
    from data.roomkit import write_tiny_scan
    from hydra.utils import instantiate
    from trainkit import compose_train

    raw = tmp_path / "raw"
    for i, name in enumerate(["scene0000_00", "scene0001_00", "scene0002_00"]):
        write_tiny_scan(raw, name, seed=i, n=4)
    (raw / "scannetv2_train.txt").write_text("scene0000_00\nscene0001_00\n")
    (raw / "scannetv2_val.txt").write_text("scene0002_00\n")
    cache = tmp_path / "cache"
    cfg = compose_train([f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/out", "data=scannet",
                         f"data.raw_root={raw}", f"data.cache_dir={cache}", "data.voxel_size=0.1",
                         "data.num_workers=0", "data.max_voxels=null"])  # fmt: skip
    dm = instantiate(cfg.data)
    with pytest.raises(ValueError, match=r"cache: no cached scenes \(run prepare_data"):
        dm.split_names()  # nothing cached yet
    dm.prepare_data()
    assert sorted(p.name for p in cache.iterdir() if p.is_dir()) == ["scene0000_00", "scene0001_00", "scene0002_00"]
    assert dm.split_names() == (["scene0000_00", "scene0001_00"], ["scene0002_00"])
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch.names[0] in ("scene0000_00", "scene0001_00") and batch.feats.shape[1] == dm.in_channels

    empty = instantiate(compose_train([f"paths.root_dir={tmp_path}", "data=scannet", "data.raw_root=null",
                                       f"data.cache_dir={tmp_path}/none"]).data)  # fmt: skip
    with pytest.raises(ValueError, match="no cached scannet scenes; set data.raw_root"):
        empty.prepare_data()
