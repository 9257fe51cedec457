"""Instance clustering on constructed voxel sets with known answers."""

import pytest
import torch

from insconv.online.clustering import InstanceClusterer, cluster_instances


def box(lo, hi, batch=0):
    """Int32 coords [N, 4] of the voxel box lo <= (x, y, z) < hi."""
    axes = [torch.arange(a, b) for a, b in zip(lo, hi)]
    xyz = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    return torch.cat([torch.full((xyz.shape[0], 1), batch), xyz], dim=1).to(torch.int32)


def partition(ids):
    """Set of frozensets of row indices per instance (id-independent comparison)."""
    return {frozenset(torch.nonzero(ids == k).squeeze(1).tolist()) for k in ids.unique().tolist() if k}


def test_two_touching_boxes_with_different_embeddings():
    a, b = box((0, 0, 0), (5, 5, 5)), box((5, 0, 0), (10, 5, 5))  # share the face x = 4|5
    coords = torch.cat([a, b])
    emb = torch.zeros(250, 3)
    emb[125:] = torch.tensor([0.0, 2.0, 0.0])
    labels = torch.full((250,), 7)
    r = cluster_instances(coords, labels, emb, min_size=10)
    assert r.num_instances == 2
    assert r.instance_ids[:125].eq(1).all() and r.instance_ids[125:].eq(2).all()
    assert r.sizes.tolist() == [125, 125]
    assert r.labels.tolist() == [7, 7]
    torch.testing.assert_close(r.means, torch.tensor([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]]))
    assert r.scores.tolist() == [1.0, 1.0]
    # with the same embedding the two boxes are one object
    r1 = cluster_instances(coords, labels, torch.zeros(250, 3), min_size=10)
    assert r1.num_instances == 1 and r1.sizes.tolist() == [250]


def test_touching_boxes_with_different_labels_stay_apart():
    coords = torch.cat([box((0, 0, 0), (3, 3, 3)), box((3, 0, 0), (6, 3, 3))])
    labels = torch.tensor([4] * 27 + [9] * 27)
    r = cluster_instances(coords, labels, torch.zeros(54, 2), min_size=1)
    assert r.labels.tolist() == [4, 9]
    assert partition(r.instance_ids) == {frozenset(range(27)), frozenset(range(27, 54))}


def test_one_box_with_two_far_embedding_groups_checkerboard():
    coords = box((0, 0, 0), (6, 6, 6))
    parity = coords[:, 1:].sum(dim=1) % 2
    emb = torch.stack([parity.float() * 3.0, torch.zeros(216)], dim=1)
    labels = torch.full((216,), 3)
    even = frozenset(torch.nonzero(parity == 0).squeeze(1).tolist())
    odd = frozenset(torch.nonzero(parity == 1).squeeze(1).tolist())
    # 26-connectivity: same-parity voxels touch along edges -> two interleaved instances
    r = cluster_instances(coords, labels, emb, min_size=2, connectivity=26)
    assert partition(r.instance_ids) == {even, odd}
    assert r.sizes.tolist() == [108, 108]
    torch.testing.assert_close(r.means, torch.tensor([[0.0, 0.0], [3.0, 0.0]]))
    # 6-connectivity: every face neighbour has the other parity -> no edges, all singletons
    r6 = cluster_instances(coords, labels, emb, min_size=2, connectivity=6)
    assert r6.num_instances == 0 and r6.instance_ids.eq(0).all()


def test_embedding_threshold_is_a_distance_on_neighbours():
    coords = torch.cat([box((0, 0, 0), (4, 4, 4)), box((4, 0, 0), (8, 4, 4))])
    emb = torch.zeros(128, 1)
    emb[64:] = 0.4
    labels = torch.full((128,), 5)
    assert cluster_instances(coords, labels, emb, embed_threshold=0.5, min_size=1).num_instances == 1
    assert cluster_instances(coords, labels, emb, embed_threshold=0.3, min_size=1).num_instances == 2


def test_stuff_and_ignored_voxels_are_not_clustered():
    coords = box((0, 0, 0), (4, 4, 4))
    labels = torch.full((64,), 1)  # floor
    labels[coords[:, 1] == 0] = 0  # wall
    emb = torch.zeros(64, 2)
    assert cluster_instances(coords, labels, emb, min_size=1).num_instances == 0
    labels[coords[:, 1] >= 2] = 8  # half the box becomes a thing class
    labels[(coords[:, 1] == 3) & (coords[:, 2] == 0)] = -100
    r = cluster_instances(coords, labels, emb, min_size=1)
    thing = (labels == 8)
    assert r.num_instances == 1 and r.sizes.tolist() == [int(thing.sum())] == [28]
    assert torch.equal(r.instance_ids > 0, thing)
    # custom stuff classes: class 8 declared stuff, floor (1) now clustered
    r2 = cluster_instances(coords, labels, emb, min_size=1, stuff_classes=(0, 8))
    assert r2.labels.tolist() == [1] and r2.sizes.tolist() == [16]


def test_min_size_drops_small_segments():
    big, small = box((0, 0, 0), (3, 3, 3)), box((10, 10, 10), (12, 12, 12))
    coords = torch.cat([small, big])
    labels = torch.full((35,), 6)
    r = cluster_instances(coords, labels, torch.zeros(35, 2), min_size=10)
    assert r.num_instances == 1 and r.sizes.tolist() == [27]
    assert r.instance_ids[:8].eq(0).all() and r.instance_ids[8:].eq(1).all()
    r2 = cluster_instances(coords, labels, torch.zeros(35, 2), min_size=8)
    assert r2.sizes.tolist() == [8, 27]  # ordered by lowest voxel row
    assert cluster_instances(coords, labels, torch.zeros(35, 2), min_size=28).num_instances == 0


def test_mask_restricts_nodes_and_breaks_bridges():
    coords = box((0, 0, 0), (9, 2, 2))
    labels = torch.full((36,), 10)
    emb = torch.zeros(36, 2)
    mask = coords[:, 1] != 4  # drop the middle slice
    r = cluster_instances(coords, labels, emb, mask=mask, min_size=1)
    assert r.sizes.tolist() == [16, 16]
    assert r.instance_ids[~mask].eq(0).all()
    rows = torch.nonzero(mask).squeeze(1)
    r_idx = cluster_instances(coords, labels, emb, mask=rows, min_size=1)
    assert torch.equal(r_idx.instance_ids, r.instance_ids)


def test_batches_never_connect():
    coords = torch.cat([box((0, 0, 0), (3, 3, 3), batch=0), box((0, 0, 0), (3, 3, 3), batch=1)])
    r = cluster_instances(coords, torch.full((54,), 4), torch.zeros(54, 2), min_size=1)
    assert r.num_instances == 2
    assert r.instance_ids[:27].eq(1).all() and r.instance_ids[27:].eq(2).all()


def test_probabilities_give_labels_and_scores():
    coords = box((0, 0, 0), (2, 2, 2))
    probs = torch.zeros(8, 20)
    probs[:, 3] = torch.tensor([0.6, 0.8, 0.6, 0.8, 0.6, 0.8, 0.6, 0.8])
    probs[:, 0] = 1.0 - probs[:, 3]
    r = cluster_instances(coords, probs, torch.zeros(8, 4), min_size=1)
    assert r.labels.tolist() == [3]
    torch.testing.assert_close(r.scores, torch.tensor([0.7]))


def test_deterministic_and_permutation_invariant_partition():
    g = torch.Generator().manual_seed(3)
    coords = box((0, 0, 0), (12, 12, 4))
    n = coords.shape[0]
    emb = (coords[:, 1:3] // 4).float() * 2.0 + 0.1 * torch.rand(n, 2, generator=g)
    labels = torch.randint(2, 6, (n,), generator=g)
    r = cluster_instances(coords, labels, emb, min_size=3)
    again = cluster_instances(coords, labels, emb, min_size=3)
    assert torch.equal(r.instance_ids, again.instance_ids)
    perm = torch.randperm(n, generator=g)
    rp = cluster_instances(coords[perm], labels[perm], emb[perm], min_size=3)
    back = torch.empty_like(rp.instance_ids)
    back[perm] = rp.instance_ids
    assert partition(back) == partition(r.instance_ids)
    # ids ascend with each instance's lowest row; every instance has a single label
    firsts = [int(torch.nonzero(r.instance_ids == k)[0]) for k in range(1, r.num_instances + 1)]
    assert firsts == sorted(firsts)
    for k in range(1, r.num_instances + 1):
        assert labels[r.instance_ids == k].unique().tolist() == [int(r.labels[k - 1])]
        assert int(r.sizes[k - 1]) == int((r.instance_ids == k).sum()) >= 3


def test_clusterer_object_matches_function():
    coords = torch.cat([box((0, 0, 0), (3, 3, 3)), box((3, 0, 0), (6, 3, 3))])
    emb = torch.zeros(54, 2)
    emb[27:, 0] = 5.0
    labels = torch.full((54,), 12)
    c = InstanceClusterer(embed_threshold=0.5, min_size=5, connectivity=6)
    assert torch.equal(c(coords, labels, emb).instance_ids,
                       cluster_instances(coords, labels, emb, min_size=5, connectivity=6).instance_ids)


def test_empty_input():
    r = cluster_instances(torch.zeros(0, 4, dtype=torch.int32), torch.zeros(0, dtype=torch.int64),
                          torch.zeros(0, 3))
    assert r.num_instances == 0 and r.means.shape == (0, 3) and r.instance_ids.shape == (0,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(embeddings=torch.zeros(7, 2)), "embeddings"),
        (dict(semantic=torch.zeros(7, dtype=torch.int64)), "semantic"),
        (dict(semantic=torch.zeros(8, 20, 1)), "semantic"),
        (dict(semantic=torch.full((8,), -3)), "semantic"),
        (dict(coords=torch.zeros(8, 4)), "coords"),
        (dict(coords=torch.zeros(8, 4, dtype=torch.int32)), "duplicate"),
        (dict(embeddings=torch.full((8, 2), float("nan"))), "non-finite"),
        (dict(mask=torch.ones(7, dtype=torch.bool)), "mask"),
        (dict(mask=torch.tensor([0, 8])), "mask"),
        (dict(connectivity=18), "connectivity"),
        (dict(min_size=0), "min_size"),
        (dict(embed_threshold=0.0), "embed_threshold"),
    ],
)
def test_bad_input_raises(kwargs, match):
    args = dict(coords=box((0, 0, 0), (2, 2, 2)), semantic=torch.full((8,), 4),
                embeddings=torch.zeros(8, 2))
    args.update(kwargs)
    extra = {k: args.pop(k) for k in ("mask", "connectivity", "min_size", "embed_threshold") if k in args}
    with pytest.raises(ValueError, match=match):
        cluster_instances(args["coords"], args["semantic"], args["embeddings"], **extra)
