"""Per-voxel semantic fusion: running average, log accumulation, latest, weight cap."""

import math

import pytest
import torch

from insconv.online.semantic_fusion import SemanticFusion

Q1 = [0.01, 0.99]
Q2 = [0.8, 0.2]


def t(*rows):
    return torch.tensor(rows, dtype=torch.float32)


def test_average_is_the_weighted_running_mean():
    f = SemanticFusion(num_classes=2, mode="average")
    f.update(torch.tensor([7]), t(Q1))
    f.update(torch.tensor([7]), t(Q2))
    f.update(torch.tensor([7]), t(Q2))
    torch.testing.assert_close(f.probs(torch.tensor([7])), t([1.61 / 3, 1.39 / 3]))
    assert f.labels(torch.tensor([7])).tolist() == [0]
    assert f.weights(torch.tensor([7])).tolist() == [3.0]
    g = SemanticFusion(num_classes=2)
    g.update(torch.tensor([1]), t(Q1), weights=torch.tensor([3.0]))
    g.update(torch.tensor([1]), t(Q2), weights=torch.tensor([1.0]))
    torch.testing.assert_close(g.probs(torch.tensor([1])), t([(0.03 + 0.8) / 4, (2.97 + 0.2) / 4]))


def test_log_accumulation_differs_from_average():
    # the same observations: the product prefers class 1, the mean class 0
    f = SemanticFusion(num_classes=2, mode="log")
    for q in (Q1, Q2, Q2):
        f.update(torch.tensor([7]), t(q))
    assert f.labels(torch.tensor([7])).tolist() == [1]
    p0, p1 = (0.01 * 0.8 * 0.8) ** (1 / 3), (0.99 * 0.2 * 0.2) ** (1 / 3)
    torch.testing.assert_close(f.probs(torch.tensor([7])), t([p0 / (p0 + p1), p1 / (p0 + p1)]))


def test_log_mode_floors_zero_probabilities():
    f = SemanticFusion(num_classes=2, mode="log", eps=1e-3)
    f.update(torch.tensor([3]), t([0.0, 1.0]))
    f.update(torch.tensor([3]), t([1.0, 0.0]))
    # log(1e-3) on each side: a tie, resolved to the lowest class
    assert f.labels(torch.tensor([3])).tolist() == [0]
    torch.testing.assert_close(f.probs(torch.tensor([3])), t([0.5, 0.5]))


def test_latest_keeps_the_last_observation():
    f = SemanticFusion(num_classes=3, mode="latest")
    f.update(torch.tensor([5, 6]), t([0.1, 0.2, 0.7], [0.5, 0.3, 0.2]))
    f.update(torch.tensor([6]), t([0.0, 0.9, 0.1]))
    assert f.labels(torch.tensor([5, 6])).tolist() == [2, 1]
    torch.testing.assert_close(f.probs(torch.tensor([6])), t([0.0, 0.9, 0.1]))


def test_max_weight_caps_the_average():
    f = SemanticFusion(num_classes=2, mode="average", max_weight=2.0)
    obs = [[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [1.0, 0.0]]
    p, w = torch.zeros(2), 0.0
    for q in obs:
        f.update(torch.tensor([0]), t(q))
        p = (w * p + torch.tensor(q)) / (w + 1.0)
        w = min(w + 1.0, 2.0)
    # hand values: 1, then [.5, .5], [1/3, 2/3], [5/9, 4/9]
    torch.testing.assert_close(p, torch.tensor([5 / 9, 4 / 9]))
    torch.testing.assert_close(f.probs(torch.tensor([0]))[0], p)
    assert f.weights(torch.tensor([0])).tolist() == [2.0]


def test_max_weight_rescales_the_log_sum():
    f = SemanticFusion(num_classes=2, mode="log", max_weight=2.0)
    for q in (Q1, Q2, Q2):
        f.update(torch.tensor([0]), t(q))
    # L1 = log q1; L2 = L1 + log q2 (W = 2); L3 = (L2 + log q2) * 2/3
    l3 = [(math.log(0.01) + 2 * math.log(0.8)) * 2 / 3, (math.log(0.99) + 2 * math.log(0.2)) * 2 / 3]
    expect = torch.softmax(torch.tensor(l3) / 2.0, dim=0)
    torch.testing.assert_close(f.probs(torch.tensor([0]))[0], expect)


def test_keys_are_inserted_sorted_and_unknown_keys_are_ignore():
    f = SemanticFusion(num_classes=4)
    f.update(torch.tensor([30, 10]), torch.eye(4)[[1, 2]])
    f.update(torch.tensor([20, 10, 40]), torch.eye(4)[[3, 2, 0]])
    assert f.keys().tolist() == [10, 20, 30, 40] and len(f) == 4
    assert f.labels(torch.tensor([40, 10, 20, 30, 99])).tolist() == [0, 2, 3, 1, -100]
    assert f.probs(torch.tensor([99])).tolist() == [[0.0, 0.0, 0.0, 0.0]]
    assert f.weights(torch.tensor([10, 99])).tolist() == [2.0, 0.0]
    f.reset()
    assert len(f) == 0 and f.labels(torch.tensor([10])).tolist() == [-100]


def test_matches_a_dict_reference_on_random_updates():
    g = torch.Generator().manual_seed(1)
    f = SemanticFusion(num_classes=5, mode="average")
    ref: dict[int, tuple[torch.Tensor, float]] = {}
    for _ in range(20):
        keys = torch.randperm(60, generator=g)[:25]
        probs = torch.softmax(torch.randn(25, 5, generator=g), dim=1)
        f.update(keys, probs)
        for k, q in zip(keys.tolist(), probs):
            p, w = ref.get(k, (torch.zeros(5), 0.0))
            ref[k] = ((w * p + q) / (w + 1), w + 1)
    ks = torch.tensor(sorted(ref))
    torch.testing.assert_close(f.probs(ks), torch.stack([ref[k][0] for k in ks.tolist()]))
    assert f.labels(ks).tolist() == [int(ref[k][0].argmax()) for k in ks.tolist()]


@pytest.mark.parametrize(
    "keys, probs, weights, match",
    [
        (torch.tensor([1, 1]), torch.ones(2, 3) / 3, None, "duplicate"),
        (torch.tensor([1, 2]), torch.ones(3, 3) / 3, None, "probs"),
        (torch.tensor([1, 2]), torch.ones(2, 4) / 4, None, "probs"),
        (torch.tensor([1, 2]), -torch.ones(2, 3), None, "non-negative"),
        (torch.tensor([1, 2]), torch.ones(2, 3, dtype=torch.int64), None, "probs"),
        (torch.tensor([1.0, 2.0]), torch.ones(2, 3) / 3, None, "keys"),
        (torch.tensor([1, 2]), torch.ones(2, 3) / 3, torch.tensor([1.0, 0.0]), "weights"),
        (torch.tensor([1, 2]), torch.ones(2, 3) / 3, torch.tensor([1.0]), "weights"),
    ],
)
def test_bad_update_raises(keys, probs, weights, match):
    with pytest.raises(ValueError, match=match):
        SemanticFusion(num_classes=3).update(keys, probs, weights)


def test_bad_constructor_raises():
    for kwargs in (dict(mode="max"), dict(num_classes=0), dict(max_weight=0.0), dict(eps=1.0)):
        with pytest.raises(ValueError):
            SemanticFusion(**kwargs)


def test_key_rows_match_a_dictionary_across_merges():
    from insconv.incremental.growth import KeyRows

    rows = KeyRows()
    rows.MIN_RECENT = 16  # merge often
    truth: dict[int, int] = {}
    g = torch.Generator().manual_seed(3)
    pool = torch.randperm(100_000, generator=g)[:3000].to(torch.int64) * 7 - 50_000  # negative keys too
    start = 0
    for size in (1, 5, 40, 0, 300, 17, 900, 2, 1000, 735):
        new = pool[start:start + size]
        start += size
        got = rows.add(new)
        assert got.tolist() == list(range(len(truth), len(truth) + size))
        truth.update(zip(new.tolist(), got.tolist()))
        query = torch.cat([pool[: start + 50], torch.tensor([123456789])])
        assert rows.find(query).tolist() == [truth.get(k, -1) for k in query.tolist()]
    assert len(rows) == len(truth) == 3000
    keys, r = rows.sorted()
    assert keys.tolist() == sorted(truth) and r.tolist() == [truth[k] for k in sorted(truth)]


def test_semantic_fusion_state_survives_many_inserts():
    # values are indexed by insertion row: fusing again after many inserts (and table merges)
    # must still average each voxel's own observations
    sf = SemanticFusion(num_classes=3)
    g = torch.Generator().manual_seed(0)
    keys = torch.randperm(50_000, generator=g)[:6000].to(torch.int64)
    onehot = torch.eye(3)
    for i in range(6):
        part = keys[i * 1000:(i + 1) * 1000]
        sf.update(part, onehot[(part % 3)])
    sf.update(keys, onehot[(keys + 1) % 3])  # a second, different observation for every voxel
    p = sf.probs(keys)
    assert torch.allclose(p[torch.arange(6000), keys % 3], torch.full((6000,), 0.5))
    assert torch.allclose(p[torch.arange(6000), (keys + 1) % 3], torch.full((6000,), 0.5))
    assert sf.keys().tolist() == sorted(keys.tolist()) and len(sf) == 6000
