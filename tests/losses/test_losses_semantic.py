import math

import pytest
import torch

from insconv.losses import SemanticLoss, semantic_loss


def test_known_value_with_ignore():
    # row 0: p(class 1) = 3/4 ; row 1: uniform over 2 -> log 2 ; row 2 ignored
    logits = torch.tensor([[0.0, math.log(3.0)], [1.0, 1.0], [5.0, -5.0]])
    target = torch.tensor([1, 0, -100])
    expected = (-math.log(0.75) + math.log(2.0)) / 2
    assert semantic_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)


def test_class_weights_weighted_mean():
    logits = torch.tensor([[0.0, math.log(3.0)], [1.0, 1.0]])
    target = torch.tensor([1, 0])
    w = [2.0, 0.5]
    expected = (0.5 * -math.log(0.75) + 2.0 * math.log(2.0)) / (0.5 + 2.0)
    assert SemanticLoss(w)(logits, target).item() == pytest.approx(expected, rel=1e-6)
    assert semantic_loss(logits, target, torch.tensor(w)).item() == pytest.approx(expected, rel=1e-6)


def test_all_ignored_is_zero_with_zero_grad():
    logits = torch.randn(4, 20, requires_grad=True)
    loss = semantic_loss(logits, torch.full((4,), -100))
    loss.backward()
    assert loss.item() == 0.0
    assert torch.equal(logits.grad, torch.zeros_like(logits))


def test_empty_input():
    logits = torch.zeros(0, 20, requires_grad=True)
    loss = semantic_loss(logits, torch.zeros(0, dtype=torch.long))
    loss.backward()
    assert loss.item() == 0.0


def test_bad_labels_raise():
    with pytest.raises(ValueError, match="target"):
        semantic_loss(torch.randn(3, 20), torch.tensor([0, 20, 1]))
    with pytest.raises(ValueError, match="target"):
        semantic_loss(torch.randn(3, 20), torch.tensor([0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="weight"):
        semantic_loss(torch.randn(3, 20), torch.tensor([0, 1, 1]), torch.ones(19))


def test_gradcheck():
    logits = torch.randn(7, 5, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([0, 4, -100, 2, 2, 1, -100])
    w = torch.tensor([1.0, 2.0, 0.5, 1.0, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: semantic_loss(x, target, w), (logits,))


def test_balanced_class_weights():
    from insconv.losses import balanced_class_weights

    counts = [100, 400, 0, 25]  # shares 0.2, 0.8, -, 0.05; median share 0.2
    w = balanced_class_weights(counts, 1.0)
    assert w == pytest.approx([1.0, 0.25, 1.0, 4.0])
    assert balanced_class_weights(counts, 0.5) == pytest.approx([1.0, 0.5, 1.0, 2.0])
    assert balanced_class_weights(counts, 0.0) == [1.0] * 4
    assert balanced_class_weights([0, 0], 0.5) == [1.0, 1.0]
    with pytest.raises(ValueError, match="class_balance"):
        balanced_class_weights(counts, -1.0)
    with pytest.raises(ValueError, match="counts"):
        balanced_class_weights([1, -1], 0.5)


def test_class_balance_sets_the_cross_entropy_weights():
    from insconv.losses import InsConvLoss

    loss = InsConvLoss(class_balance=1.0)
    assert loss.class_weights is None
    assert loss.set_class_counts([100, 400, 0, 25]) == pytest.approx([1.0, 0.25, 1.0, 4.0])
    assert torch.allclose(loss.class_weights, torch.tensor([1.0, 0.25, 1.0, 4.0]))
    logits = torch.randn(6, 4)
    target = torch.tensor([0, 1, 1, 3, 3, 0])
    expect = semantic_loss(logits, target, torch.tensor([1.0, 0.25, 1.0, 4.0]))
    assert torch.allclose(semantic_loss(logits, target, loss.class_weights), expect)
    # explicit weights win; no balance: nothing set
    assert InsConvLoss(class_weights=[1.0] * 4, class_balance=1.0).set_class_counts([1, 2, 3, 4]) is None
    assert InsConvLoss().set_class_counts([1, 2, 3, 4]) is None
