"""Global instance fusion on hand-made instance sets: match, new, split, merge, labels."""

import math

import pytest
import torch

from insconv.online.instance_fusion import InstanceFusion
from insconv.sparse.coords import pack_keys


def frame(instances, extra_keys=(), label=5):
    """Build update arguments from ``[(keys, mean), ...]`` (instance j = position + 1).

    ``label`` is one label for every voxel or a dict key -> label; ``extra_keys`` get id 0.
    """
    keys, ids = [], []
    for j, (ks, _) in enumerate(instances, start=1):
        keys += list(ks)
        ids += [j] * len(ks)
    keys += list(extra_keys)
    ids += [0] * len(extra_keys)
    means = torch.tensor([list(m) for _, m in instances], dtype=torch.float32)
    if not instances:
        means = torch.zeros(0, 2)
    if isinstance(label, dict):
        labels = [label[k] for k in keys]
    else:
        labels = [label] * len(keys)
    return torch.tensor(keys), torch.tensor(ids), means, torch.tensor(labels)


def members(f, gid):
    keys, owner = f.voxels()
    return set(keys[owner == gid].tolist())


def state(f):
    inst = f.instances()
    return {int(i): (int(s), inst.means[n].tolist()) for n, (i, s) in enumerate(zip(inst.ids, inst.sizes))}


def test_first_frame_creates_instances():
    f = InstanceFusion()
    step = f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 15), (3.0, 0.0))]))
    assert step.assignment.tolist() == [1, 2] and step.created.tolist() == [True, True]
    assert len(f) == 2 and f.num_voxels == 15
    assert members(f, 1) == set(range(10)) and members(f, 2) == set(range(10, 15))
    assert state(f) == {1: (10, [0.0, 0.0]), 2: (5, [3.0, 0.0])}


def test_match_grows_instance_with_count_weighted_mean():
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0))]))
    # O = 5 of n = 10, d^2 = 0.04: S = 1.25 * exp(-0.04) = 1.20 > 0.65
    step = f.update(*frame([(range(5, 15), (0.2, 0.0))]))
    assert step.assignment.tolist() == [1] and step.created.tolist() == [False]
    assert members(f, 1) == set(range(15))
    size, mean = state(f)[1]
    # 5 old voxels not re-observed keep the old mean, 10 re-observed carry the new one
    assert size == 15
    assert mean == pytest.approx([10 * 0.2 / 15, 0.0])


def test_far_embedding_without_overlap_is_a_new_instance():
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0))]))
    step = f.update(*frame([(range(20, 30), (1.0, 0.0))]))  # S = exp(-1) = 0.37
    assert step.assignment.tolist() == [2] and step.created.tolist() == [True]
    assert state(f) == {1: (10, [0.0, 0.0]), 2: (10, [1.0, 0.0])}


def test_overlap_term_decides_the_match():
    d = math.sqrt(math.log(2.0))  # exp(-d^2) = 0.5
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0))]))
    # full overlap: S = 1.5 * 0.5 = 0.75 > 0.65 -> match
    assert f.update(*frame([(range(0, 10), (d, 0.0))])).assignment.tolist() == [1]
    g = InstanceFusion()
    g.update(*frame([(range(0, 10), (0.0, 0.0))]))
    # 2 of 10 voxels overlap: S = 1.1 * 0.5 = 0.55 < 0.65 -> new; it takes the 2 voxels
    step = g.update(*frame([(list(range(8, 10)) + list(range(20, 28)), (d, 0.0))]))
    assert step.assignment.tolist() == [2] and step.created.tolist() == [True]
    assert members(g, 1) == set(range(8)) and members(g, 2) == {8, 9, *range(20, 28)}
    # O / (2 N): 4 of 10 -> S = 1.2 * 0.5 = 0.60 (new); 8 of 10 -> S = 1.4 * 0.5 = 0.70 (match)
    for shared, expect in ((4, [2]), (8, [1])):
        h = InstanceFusion()
        h.update(*frame([(range(0, 10), (0.0, 0.0))]))
        cur = list(range(10 - shared, 10)) + list(range(50, 60 - shared))
        assert h.update(*frame([(cur, (d, 0.0))])).assignment.tolist() == expect


def test_alpha_and_overlap_norm_are_configurable():
    d = math.sqrt(math.log(2.0))
    # alpha 0.5: the 0.55 similarity above now matches
    f = InstanceFusion(alpha=0.5)
    f.update(*frame([(range(0, 10), (0.0, 0.0))]))
    assert f.update(*frame([(list(range(8, 10)) + list(range(20, 28)), (d, 0.0))])).assignment.tolist() == [1]
    # global normalisation: O = 10 of N_g = 40 -> S = 1.125 * 0.5 = 0.5625 < 0.65 (current norm: 0.75)
    for norm, expect in (("global", [2]), ("current", [1])):
        g = InstanceFusion(overlap_norm=norm)
        g.update(*frame([(range(0, 40), (0.0, 0.0))]))
        assert g.update(*frame([(range(0, 10), (d, 0.0))])).assignment.tolist() == expect


def test_split_two_current_instances_of_one_global_instance():
    f = InstanceFusion()
    f.update(*frame([(range(0, 20), (0.5, 0.0))]))  # two objects fused by mistake
    # both pieces match g1 with S = 1.5 * exp(-0.25); they are far from each other
    # (exp(-1) < 0.65), so the first keeps g1 and the second splits off as g2
    step = f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 20), (1.0, 0.0))]))
    assert step.assignment.tolist() == [1, 2] and step.created.tolist() == [False, True]
    assert members(f, 1) == set(range(10)) and members(f, 2) == set(range(10, 20))
    assert state(f) == {1: (10, [0.0, 0.0]), 2: (10, [1.0, 0.0])}


def test_split_piece_takes_its_next_best_global_instance():
    f = InstanceFusion()  # the paper's rule: g2 competes although far away
    f.update(*frame([(range(0, 20), (0.5, 0.0)), (range(40, 50), (1.3, 0.0))]))
    # piece 2 (mean 1.0) prefers g1 (S = 1.5 exp(-0.25) = 1.17) over g2 (exp(-0.09) = 0.91),
    # but g1 goes to piece 1 and piece 2 is incompatible with it -> piece 2 joins g2
    step = f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 20), (1.0, 0.0))]))
    assert step.assignment.tolist() == [1, 2] and not step.created.any()
    assert members(f, 2) == set(range(10, 20)) | set(range(40, 50))


def _grid_keys(points):
    """pack_keys of (0, x, y, z) voxels."""
    return pack_keys(torch.tensor([[0, *p] for p in points], dtype=torch.int32)).tolist()


def test_contact_gate_keeps_disjoint_objects_with_close_embeddings_apart():
    box_a = [(x, y, 0) for x in range(3) for y in range(3)]
    far = [(x + 10, y, 0) for x, y, _ in box_a]  # 8 voxels of empty space between them
    near = [(x + 3, y, 0) for x, y, _ in box_a]  # touches box_a (Chebyshev distance 1)
    gap2 = [(x + 4, y, 0) for x, y, _ in box_a]  # distance 2
    # same mean embedding: S = exp(0) = 1 > 0.65 everywhere without the gate
    for radius, piece, expect in ((None, far, 1), (1, far, 2), (1, near, 1), (1, gap2, 2), (2, gap2, 1),
                                  (0, near, 2)):
        f = InstanceFusion(contact_radius=radius)
        f.update(*frame([(_grid_keys(box_a), (0.0, 0.0))]))
        step = f.update(*frame([(_grid_keys(piece), (0.0, 0.0))]))
        assert step.assignment.tolist() == [expect], (radius, piece[0])
    # overlap still matches at radius 0; a frame's second piece joins only a global instance it touches
    f = InstanceFusion(contact_radius=0)
    f.update(*frame([(_grid_keys(box_a), (0.0, 0.0))]))
    assert f.update(*frame([(_grid_keys(box_a[:4]), (0.3, 0.0))])).assignment.tolist() == [1]
    g = InstanceFusion(contact_radius=1)
    g.update(*frame([(_grid_keys(box_a), (0.0, 0.0))]))
    step = g.update(*frame([(_grid_keys(near), (0.0, 0.0)), (_grid_keys(far), (0.05, 0.0))]))
    assert step.assignment.tolist() == [1, 2] and step.created.tolist() == [False, True]


def test_adjacency_merge_joins_pieces_of_one_object_under_the_contact_gate():
    left = [(x, y, 0) for x in range(3) for y in range(3)]
    right = [(x + 4, y, 0) for x, y, _ in left]  # one empty column between: apart at radius 1
    mid = [(3, y, 0) for y in range(3)]  # touches both
    # the later frame's piece overlaps `left` and touches `right`; it covers none of `right`,
    # so the ratio merge (rule 4) cannot join them
    later = _grid_keys(left[:3] + mid)

    def run(mean_right=(0.1, 0.0), label_right=5, **kw):
        f = InstanceFusion(contact_radius=1, **kw)
        f.update(*frame([(_grid_keys(left), (0.0, 0.0))]))
        f.update(*frame([(_grid_keys(right), mean_right)], label=label_right))
        assert len(f) == 2  # the gate kept the second piece apart
        return f, f.update(*frame([(later, (0.0, 0.0))]))

    f, step = run()
    assert step.assignment.tolist() == [1] and step.merged == {}
    assert len(f) == 2  # gate alone: two instances
    f, step = run(merge_adjacent=True)
    assert step.merged == {2: 1} and len(f) == 1
    assert members(f, 1) == set(_grid_keys(left + mid + right))
    size, mean = state(f)[1]
    assert size == 21 and mean[0] == pytest.approx(9 * 0.1 / 21)  # size-weighted means
    assert f.instances().hists[0, 5] == 21
    # a different majority label or a distant mean embedding keeps them apart
    for kw in (dict(label_right=7), dict(mean_right=(1.0, 0.0))):
        f, step = run(merge_adjacent=True, **kw)
        assert step.merged == {} and len(f) == 2, kw
    with pytest.raises(ValueError, match="merge_adjacent needs a contact_radius"):
        InstanceFusion(merge_adjacent=True)


def test_two_close_current_instances_join_one_global_instance():
    f = InstanceFusion()
    f.update(*frame([(range(0, 20), (0.0, 0.0))]))
    step = f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 20), (0.1, 0.0))]))
    assert step.assignment.tolist() == [1, 1] and not step.created.any()
    assert len(f) == 1
    assert state(f)[1][0] == 20 and state(f)[1][1] == pytest.approx([0.05, 0.0])


def test_merge_global_instance_mostly_taken_by_another():
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 24), (0.2, 0.0))]))
    # one current instance spans g1 and 10 of g2's 14 voxels (> 0.5): equal S, g1 wins the tie
    step = f.update(*frame([(range(0, 20), (0.1, 0.0))]))
    assert step.assignment.tolist() == [1] and step.merged == {2: 1}
    assert len(f) == 1 and members(f, 1) == set(range(24))
    size, mean = state(f)[1]
    # target mean 0.1 over 20 voxels, then g2's 4 remaining voxels with mean 0.2
    assert size == 24 and mean == pytest.approx([(20 * 0.1 + 4 * 0.2) / 24, 0.0])
    assert f.instance_of(torch.tensor([23, 5, 99])).tolist() == [1, 1, 0]


def test_no_merge_when_only_a_small_part_is_taken():
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 24), (0.2, 0.0))]))
    step = f.update(*frame([(range(0, 13), (0.0, 0.0))]))  # takes 3 of 14
    assert step.merged == {} and len(f) == 2
    assert members(f, 1) == set(range(13)) and members(f, 2) == set(range(13, 24))
    assert state(f)[2] == (11, pytest.approx([0.2, 0.0]))


def test_merge_ratio_threshold():
    def run(ratio):
        f = InstanceFusion(merge_ratio=ratio)
        f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 20), (0.2, 0.0))]))
        return f.update(*frame([(range(0, 17), (0.1, 0.0))])).merged  # takes 7 of 10

    assert run(0.5) == {2: 1} and run(0.69) == {2: 1} and run(0.7) == {}


def test_majority_label_is_forced_within_instances():
    f = InstanceFusion()
    labels = {k: (3 if k < 7 else 5) for k in range(10)}
    f.update(*frame([(range(0, 10), (0.0, 0.0))], label=labels))
    inst = f.instances()
    assert inst.labels.tolist() == [3] and inst.hists[0, 3] == 7 and inst.hists[0, 5] == 3
    assert inst.scores.tolist() == [pytest.approx(0.7)]
    out = f.force_majority_labels(torch.tensor([0, 8, 9, 50]), torch.tensor([3, 5, 5, 1]))
    assert out.tolist() == [3, 3, 3, 1]  # voxel 50 is not owned: its label stays
    # re-observing 5 voxels as class 5 flips the majority (7 -> 2 of class 3 vs 8 of class 5)
    relabel = {k: 5 for k in range(0, 5)}
    f.update(*frame([(range(0, 5), (0.0, 0.0))], label=relabel))
    inst = f.instances()
    assert inst.hists[0, 3] == 2 and inst.hists[0, 5] == 8 and inst.labels.tolist() == [5]


def test_majority_tie_takes_lowest_class_and_ignore_is_not_counted():
    f = InstanceFusion()
    labels = {0: 9, 1: 9, 2: 4, 3: 4, 4: -100}
    f.update(*frame([(range(5), (0.0, 0.0))], label=labels))
    inst = f.instances()
    assert inst.labels.tolist() == [4] and inst.sizes.tolist() == [5] and int(inst.hists.sum()) == 4


def test_unassigned_voxels_are_released_or_kept():
    for release, size in ((True, 7), (False, 10)):
        f = InstanceFusion(release_unassigned=release)
        f.update(*frame([(range(0, 10), (0.0, 0.0))], label=4))
        f.update(*frame([], extra_keys=[0, 1, 2], label=0))  # now predicted as stuff
        inst = f.instances()
        assert inst.sizes.tolist() == [size]
        assert int(inst.hists[0, 4]) == 7 and int(inst.hists[0, 0]) == (0 if release else 3)


def test_small_instances_are_removed():
    f = InstanceFusion(min_instance_size=8)
    step = f.update(*frame([(range(0, 10), (0.0, 0.0)), (range(10, 13), (4.0, 0.0))]))
    assert step.assignment.tolist() == [1, 0] and step.removed == [2]
    assert len(f) == 1 and members(f, 1) == set(range(10))
    # a far instance takes 4 of g1's 10 voxels (no merge: 0.4 <= 0.5); 6 remain < 8 -> removed
    step = f.update(*frame([(list(range(0, 4)) + list(range(100, 110)), (4.0, 4.0))]))
    assert step.assignment.tolist() == [3] and step.created.tolist() == [True]
    assert step.removed == [1] and step.merged == {}
    assert members(f, 3) == {0, 1, 2, 3, *range(100, 110)}
    assert f.instance_of(torch.tensor([8])).tolist() == [0]


def test_remnant_merges_into_a_new_instance_that_took_most_of_it():
    f = InstanceFusion()
    f.update(*frame([(range(0, 10), (0.0, 0.0))]))
    step = f.update(*frame([(range(0, 7), (4.0, 4.0))]))  # far: new g2 takes 7 of 10
    assert step.assignment.tolist() == [2] and step.created.tolist() == [True]
    assert step.merged == {1: 2} and len(f) == 1 and members(f, 2) == set(range(10))
    assert state(f)[2] == (10, pytest.approx([(7 * 4.0 + 3 * 0.0) / 10, (7 * 4.0) / 10]))


def test_random_sequences_keep_consistent_bookkeeping():
    g = torch.Generator().manual_seed(0)
    f = InstanceFusion(release_unassigned=True)
    for _ in range(30):
        keys = torch.randperm(400, generator=g)[:150]
        k = int(torch.randint(1, 6, (1,), generator=g))
        ids = torch.randint(0, k + 1, (150,), generator=g)
        means = torch.randint(0, 3, (k, 3), generator=g).float() * 0.4
        labels = torch.randint(0, 20, (150,), generator=g)
        f.update(keys, ids, means, labels)
        inst = f.instances()
        table, owner = f.voxels()
        assert torch.all(table[1:] > table[:-1]) and torch.all(owner > 0)
        counts = torch.bincount(owner, minlength=int(inst.ids.max()) + 1 if len(f) else 1)
        assert torch.equal(counts[inst.ids], inst.sizes)
        assert torch.equal(inst.hists.sum(dim=1), inst.sizes)
        assert set(owner.tolist()) == set(inst.ids.tolist())


def test_empty_update_and_reset():
    f = InstanceFusion()
    step = f.update(torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64),
                    torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64))
    assert step.assignment.numel() == 0 and len(f) == 0
    f.update(*frame([(range(3), (1.0, 2.0))]))
    f.reset()
    assert len(f) == 0 and f.num_voxels == 0
    assert f.update(*frame([(range(3), (1.0, 2.0, 3.0))])).assignment.tolist() == [1]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda a: (torch.tensor([1, 1, 2]), *a[1:]), "duplicate"),
        (lambda a: (a[0], a[1][:2], *a[2:]), "instance_ids"),
        (lambda a: (a[0], torch.tensor([0, 1, 2]), *a[2:]), "instance_ids"),
        (lambda a: (*a[:2], torch.zeros(1, 3, dtype=torch.int64), a[3]), "means"),
        (lambda a: (*a[:2], torch.full((1, 2), float("inf")), a[3]), "non-finite"),
        (lambda a: (*a[:3], torch.tensor([0, 20, 1])), "voxel_labels"),
        (lambda a: (*a[:3], torch.tensor([0.0, 1.0, 1.0])), "voxel_labels"),
        (lambda a: (a[0].float(), *a[1:]), "keys"),
    ],
)
def test_bad_update_raises(mutate, match):
    args = (torch.tensor([1, 2, 3]), torch.tensor([1, 1, 0]), torch.zeros(1, 2), torch.tensor([4, 4, 4]))
    with pytest.raises(ValueError, match=match):
        InstanceFusion().update(*mutate(args))


def test_bad_state_inputs_raise():
    f = InstanceFusion()
    f.update(*frame([(range(3), (0.0, 0.0))]))
    with pytest.raises(ValueError, match="D=2"):
        f.update(*frame([(range(3), (0.0, 0.0, 0.0))]))
    with pytest.raises(ValueError, match="labels"):
        f.force_majority_labels(torch.tensor([0, 1]), torch.tensor([1]))
    for kwargs in (dict(merge_ratio=0.4), dict(overlap_norm="x"), dict(alpha=-1.0),
                   dict(num_classes=0), dict(min_instance_size=0), dict(contact_radius=-1)):
        with pytest.raises(ValueError):
            InstanceFusion(**kwargs)
