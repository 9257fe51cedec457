"""Groups (complete + K partial scenes), collate and the partial -> complete correspondence."""

import numpy as np
import pytest
import torch
from trainkit import box_room, partial_scenes, write_cache

from insconv.data.train.collate import collate_groups
from insconv.data.train.dataset import GroupDataset, GroupSampler
from insconv.data.train.groups import (
    CachedSource,
    CompletenessSampler,
    GroupBuilder,
    MemorySource,
    feature_channels,
    grid_keys,
    nearest_levels,
    sweep_partial,
)
from insconv.data.train.transforms import AugmentConfig
from insconv.losses._common import check_corr
from insconv.sparse import SparseTensor


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    return write_cache(root, ["a", "b", "c"], seed=1, voxel_size=0.1)


def _sources(root):
    return [CachedSource(root, n) for n in ("a", "b", "c")]


def test_cached_source_reads_levels_and_complete(cache):
    src = CachedSource(cache, "a")
    assert src.levels() == [0.25, 0.5, 0.75]
    comp = src.complete()
    assert comp.grid is not None and len(comp) == len(box_room(1, 0.1))
    assert len(src.partial(0.25)) < len(src.partial(0.75)) < len(comp)


def test_group_without_augmentation_stays_on_the_cache_grid(cache):
    src = CachedSource(cache, "a")
    b = GroupBuilder(voxel_size=0.1, num_partial=2)
    g = b.build(src, np.random.default_rng(0), levels=[0.25, 0.75], augment=False)
    comp = src.complete()
    assert np.array_equal(np.sort(grid_keys(g.complete.grid)), np.sort(grid_keys(comp.grid)))
    assert [m.level for m in g.members] == [1.0, 0.25, 0.75]
    for m, lv in zip(g.partials, (0.25, 0.75)):
        part = src.partial(lv)
        assert len(m) == len(part)
        assert (m.corr >= 0).all()  # partial scenes are subsets of the complete one
        assert np.array_equal(g.complete.grid[m.corr], m.grid)
        assert np.array_equal(g.complete.semantic[m.corr], m.semantic)
        assert np.array_equal(g.complete.instance[m.corr], m.instance)
        assert np.allclose(g.complete.feats[m.corr], m.feats)


def test_augmented_group_keeps_correspondence(cache):
    cfg = AugmentConfig(elastic=((0.3, 0.05),), scale=(0.8, 1.2))
    b = GroupBuilder(voxel_size=0.1, num_partial=3, augment=cfg, features=("color", "normal"))
    g = b.build(CachedSource(cache, "b"), np.random.default_rng(4))
    assert len(g.members) == 4
    assert g.complete.feats.shape[1] == 6
    for m in g.partials:
        # same transform on a subset of the points: every partial voxel is a complete voxel
        assert (m.corr >= 0).all()
        assert np.array_equal(g.complete.grid[m.corr], m.grid)
    # the rotation did change the grid
    raw = CachedSource(cache, "b").complete().grid
    assert not np.array_equal(np.sort(grid_keys(g.complete.grid)), np.sort(grid_keys(raw)))


def test_unmatched_partial_voxels_get_minus_one():
    comp = box_room(2, 0.1)
    part = partial_scenes(comp, (0.5,), seed=2)[0.5]
    extra = part.with_(grid=part.grid + np.array([0, 0, 100], np.int32),
                       coords=part.coords + np.float32(10.0))  # fmt: skip
    src = MemorySource("x", comp, {0.5: extra})
    g = GroupBuilder(voxel_size=0.1).build(src, np.random.default_rng(0), levels=[0.5], augment=False)
    assert (g.partials[0].corr == -1).all()


def test_collate_rows_sorted_and_corr_is_the_loss_contract(cache):
    ds = GroupDataset(_sources(cache), GroupBuilder(voxel_size=0.1, num_partial=2), train=True, seed=3)
    groups = [ds[(0, 0)], ds[(2, 0)]]
    batch = collate_groups(groups)
    n = batch.coords.shape[0]
    assert n == sum(len(m) for g in groups for m in g.members)
    assert batch.num_members == 6 and batch.num_groups == 2
    assert batch.member_group.tolist() == [0, 0, 0, 1, 1, 1]
    assert batch.member_complete.tolist() == [True, False, False, True, False, False]
    # rows strictly sorted like a SparseTensor: constructing a checked one permutes nothing
    st = SparseTensor(batch.coords, batch.feats)
    assert st.input_order is None
    assert torch.equal(batch.offsets,
                       torch.tensor([0] + np.cumsum([len(m) for g in groups for m in g.members]).tolist()))
    check_corr(batch.corr, batch.batch)  # the losses' validator
    rows = torch.nonzero(batch.corr >= 0).squeeze(1)
    assert rows.numel() == (~batch.row_complete).sum()  # subsets: every partial voxel matched
    tgt = batch.corr[rows]
    assert torch.equal(batch.coords[rows, 1:], batch.coords[tgt, 1:])
    # each partial row points into its own group's complete member
    src_group = batch.member_group[batch.batch[rows]]
    tgt_member = batch.batch[tgt]
    assert torch.equal(batch.member_group[tgt_member], src_group)
    assert batch.member_complete[tgt_member].all()
    assert (batch.corr[batch.row_complete] == -1).all()


def test_collate_empty_partial_member():
    comp = box_room(3, 0.1)
    empty = comp.subset(np.zeros(len(comp), bool))
    src = MemorySource("e", comp, {0.1: empty})
    g = GroupBuilder(voxel_size=0.1).build(src, np.random.default_rng(0), levels=[0.1], augment=False)
    batch = collate_groups([g])
    assert batch.num_members == 2 and int(batch.offsets[-1]) == len(comp)
    assert batch.offsets[1] == batch.offsets[2]
    assert (batch.corr == -1).all()


def test_crop_uses_one_box_for_all_members(cache):
    b = GroupBuilder(voxel_size=0.1, num_partial=2, max_voxels=800)
    g = b.build(CachedSource(cache, "c"), np.random.default_rng(1))
    full = CachedSource(cache, "c").complete()
    assert len(g.complete) < len(full) and len(g.complete) >= 800
    for m in g.partials:
        assert (m.corr >= 0).all()
    lo, hi = g.complete.grid[:, :2].min(0), g.complete.grid[:, :2].max(0)
    for m in g.partials:
        if len(m):
            assert (m.grid[:, :2] >= lo).all() and (m.grid[:, :2] <= hi).all()


def test_sweep_fallback_when_no_partials_are_stored():
    comp = box_room(4, 0.1)
    src = MemorySource("m", comp)
    b = GroupBuilder(voxel_size=0.1, num_partial=2, partial_source="auto")
    g = b.build(src, np.random.default_rng(0), levels=[0.3, 0.6], augment=False)
    for m, lv in zip(g.partials, (0.3, 0.6)):
        assert abs(len(m) / len(comp) - lv) < 0.01
        assert (m.corr >= 0).all()
    with pytest.raises(ValueError, match="partial_source 'cache'"):
        GroupBuilder(voxel_size=0.1, partial_source="cache").build(src, np.random.default_rng(0), levels=[0.5])


def test_sweep_partial_is_a_prefix_subset():
    s = box_room(5, 0.1)
    p = sweep_partial(s, 0.4, np.random.default_rng(0))
    assert abs(len(p) - 0.4 * len(s)) <= 1
    keys = set(grid_keys(s.grid).tolist())
    assert set(grid_keys(p.grid).tolist()) <= keys
    with pytest.raises(ValueError, match="level"):
        sweep_partial(s, 0.0, np.random.default_rng(0))


def test_completeness_sampler_and_nearest_levels():
    rng = np.random.default_rng(0)
    u = CompletenessSampler("uniform", 0.2, 0.4).sample(rng, 1000)
    assert u.min() >= 0.2 and u.max() <= 0.4
    b = CompletenessSampler("beta", 0.1, 0.9, a=5, b=1).sample(rng, 2000)
    assert b.min() >= 0.1 and b.max() <= 0.9 and b.mean() > 0.7  # Beta(5, 1) leans high
    c = CompletenessSampler("choice", levels=(0.25, 0.5), weights=(1.0, 0.0)).sample(rng, 50)
    assert set(c.tolist()) == {0.25}
    assert nearest_levels([0.3, 0.3], [0.25, 0.5, 0.75]) == [0.25, 0.5]  # distinct while possible
    assert nearest_levels([0.3, 0.3, 0.3, 0.3], [0.25, 0.5]) == [0.25, 0.5, 0.25, 0.25]
    for bad in (dict(distribution="gauss"), dict(low=0.5, high=0.2), dict(distribution="choice"),
                dict(distribution="choice", levels=(1.0,))):  # fmt: skip
        with pytest.raises(ValueError, match="completeness"):
            CompletenessSampler(**bad)


def test_features_and_builder_validation():
    assert feature_channels(["color", "normal", "tsdf"]) == 7
    with pytest.raises(ValueError, match="unknown"):
        feature_channels(["rgb"])
    with pytest.raises(ValueError, match="voxel_size"):
        GroupBuilder(voxel_size=0)
    s = box_room(0, 0.1)
    src = MemorySource("n", s.with_(normals=None))
    with pytest.raises(ValueError, match="normal"):
        GroupBuilder(voxel_size=0.1, features=("normal",)).build(src, np.random.default_rng(0), levels=[])


def test_dataset_randomness_is_keyed_by_seed_epoch_index(cache):
    ds = GroupDataset(_sources(cache), GroupBuilder(voxel_size=0.1), train=True, seed=5)
    a, b, c = ds[(1, 2)], ds[(1, 2)], ds[(1, 3)]
    assert np.array_equal(a.complete.grid, b.complete.grid) and np.array_equal(a.complete.feats, b.complete.feats)
    same = len(a.complete) == len(c.complete) and np.array_equal(a.complete.grid, c.complete.grid)
    assert not same  # another epoch, another augmentation
    assert [m.level for m in a.members] == [m.level for m in b.members]
    val = GroupDataset(_sources(cache), GroupBuilder(voxel_size=0.1, num_partial=2), train=False)
    assert [m.level for m in val[0].members] == [1.0, 0.25, 0.75]  # nearest to 1/3, 2/3
    with pytest.raises(IndexError):
        ds[(7, 0)]


def test_sampler_partitions_and_is_deterministic():
    s0, s1 = GroupSampler(5, True, 1, 2, 0), GroupSampler(5, True, 1, 2, 1)
    for s in (s0, s1):
        s.set_epoch(4)
    i0, i1 = [k[0] for k in s0], [k[0] for k in s1]
    assert len(i0) == len(i1) == len(s0) == 3  # padded to equal length
    assert set(i0) | set(i1) == set(range(5))
    assert all(k[1] == 4 for k in s0)
    again = GroupSampler(5, True, 1, 2, 0)
    again.set_epoch(4)
    assert [k[0] for k in again] == i0
    again.set_epoch(5)
    assert [k[0] for k in again] != i0  # another epoch, another order (for these seeds)
    v0, v1 = GroupSampler(5, False, 0, 2, 0, pad=False), GroupSampler(5, False, 0, 2, 1, pad=False)
    assert sorted([k[0] for k in v0] + [k[0] for k in v1]) == list(range(5))
    assert len(v0) == 3 and len(v1) == 2
    with pytest.raises(ValueError, match="rank"):
        GroupSampler(3, rank=2, num_replicas=2)
