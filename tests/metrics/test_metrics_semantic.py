import math

import pytest
import torch
from torchmetrics.functional.classification import multiclass_jaccard_index

from insconv.metrics import SemanticMetrics, confusion_matrix, scores_from_confusion


def _case():
    # 4 classes; class 3 never appears (NaN), class 2 only predicted (IoU 0, Acc NaN)
    target = torch.tensor([0, 0, 0, 1, 1, -100, 0, 1])
    preds = torch.tensor([0, 0, 1, 1, 2, 3, 0, 1])
    return preds, target


def test_confusion_and_hand_scores():
    preds, target = _case()
    cm = confusion_matrix(preds, target, num_classes=4)
    assert cm.tolist() == [[3, 1, 0, 0], [0, 2, 1, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
    s = scores_from_confusion(cm)
    # IoU0 = 3 / (4 + 3 - 3) = 3/4 ; IoU1 = 2 / (3 + 3 - 2) = 1/2 ; IoU2 = 0 / 1 ; IoU3 = NaN
    assert s["iou"][:3].tolist() == pytest.approx([0.75, 0.5, 0.0])
    assert math.isnan(s["iou"][3])
    assert s["miou"].item() == pytest.approx((0.75 + 0.5 + 0.0) / 3)
    # Acc0 = 3/4, Acc1 = 2/3, Acc2 / Acc3 = NaN
    assert s["acc"][:2].tolist() == pytest.approx([0.75, 2 / 3])
    assert math.isnan(s["acc"][2]) and math.isnan(s["acc"][3])
    assert s["macc"].item() == pytest.approx((0.75 + 2 / 3) / 2)
    assert s["oacc"].item() == pytest.approx(5 / 7)


def test_metric_accumulates_and_takes_logits():
    preds, target = _case()
    m = SemanticMetrics(num_classes=4)
    logits = torch.nn.functional.one_hot(preds, 4).float() * 5
    m.update(logits[:3], target[:3])
    m.update(preds[3:], target[3:])
    s = m.compute()
    assert s["miou"].item() == pytest.approx((0.75 + 0.5) / 3)
    m.reset()
    with pytest.warns(UserWarning, match="compute"):
        assert m.compute()["miou"].isnan()  # nothing seen: every class undefined


def test_agrees_with_torchmetrics_on_present_classes():
    g = torch.Generator().manual_seed(0)
    target = torch.randint(0, 20, (5000,), generator=g)
    target[torch.rand(5000, generator=g) < 0.1] = -100
    preds = torch.where(torch.rand(5000, generator=g) < 0.6, target.clamp_min(0),
                        torch.randint(0, 20, (5000,), generator=g))
    ours = scores_from_confusion(confusion_matrix(preds, target, 20))["iou"]
    ref = multiclass_jaccard_index(preds, target, num_classes=20, average=None, ignore_index=-100)
    assert torch.allclose(ours.float(), ref, atol=1e-6)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="target"):
        confusion_matrix(torch.tensor([0, 1]), torch.tensor([0, 4]), num_classes=4)
    with pytest.raises(ValueError, match="preds"):
        confusion_matrix(torch.tensor([0, 7]), torch.tensor([0, 1]), num_classes=4)
    with pytest.raises(ValueError, match="preds"):
        confusion_matrix(torch.randn(2, 3), torch.tensor([0, 1]), num_classes=4)
    with pytest.raises(ValueError, match="target"):
        confusion_matrix(torch.tensor([0, 1, 1]), torch.tensor([0, 1]), num_classes=4)
