"""TorchThreads: per-process CPU threads."""

import os
from types import SimpleNamespace

import pytest
import torch

from insconv.lit.callbacks import TorchThreads


def _trainer(devices, device="cpu"):
    return SimpleNamespace(num_devices=devices, strategy=SimpleNamespace(root_device=torch.device(device)))


def test_resolution_and_setup():
    assert TorchThreads(3).resolved(_trainer(1)) == 3
    assert TorchThreads().resolved(_trainer(1)) is None  # a single process keeps torch's default
    assert TorchThreads().resolved(_trainer(2)) == max(1, (os.cpu_count() or 1) // 2)
    assert TorchThreads().resolved(_trainer(64)) == 1
    TorchThreads(1).setup(_trainer(1), None, "fit")
    assert torch.get_num_threads() == 1
    with pytest.raises(ValueError, match="threads"):
        TorchThreads(0)


def test_learning_curves_history_plot_and_log_line(tmp_path, caplog):
    from insconv.lit.callbacks import LearningCurves

    cb = LearningCurves(str(tmp_path / "run"))
    metrics = {"train/miou": torch.tensor(0.2), "val/miou": torch.tensor(0.15), "val/ap50": torch.tensor(0.05),
               "val/semantic": torch.tensor(1.3)}
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, state=SimpleNamespace(fn="fit"),
                              callback_metrics=metrics, current_epoch=0, global_step=10)
    with caplog.at_level("INFO", logger="insconv.lit.callbacks"):
        cb.on_validation_end(trainer, None)
        assert not (tmp_path / "run").exists()  # the epoch's training metrics come after validation
        cb.on_train_epoch_start(trainer, None)
    assert "epoch 1: train/miou 20.0 %  val/miou 15.0 %  val/ap50 5.0 %  val/semantic 1.300" in caplog.text
    trainer.current_epoch, trainer.global_step = 4, 50
    metrics["val/miou"] = torch.tensor(0.3)
    cb.on_validation_end(trainer, None)
    cb.on_train_end(trainer, None)
    cb.on_train_end(trainer, None)  # nothing pending: no second row
    rows = (tmp_path / "run" / "metrics_history.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[2].startswith("5.0,50.0,0.2") and ",0.3" in rows[2]
    assert (tmp_path / "run" / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    # a resumed run keeps the history it had and replaces rows of epochs it repeats
    again = LearningCurves(str(tmp_path / "run"))
    again.load_state_dict(cb.state_dict())
    trainer.current_epoch = 0
    again.on_validation_end(trainer, None)
    again.on_train_epoch_start(trainer, None)
    assert [r["epoch"] for r in again.rows] == [1.0]
