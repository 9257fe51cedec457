"""Training learns: one room is overfitted, a short run's loss falls, a fixed seed repeats a run."""

import csv
import json

import pytest
from trainkit import compose_train, tiny_overrides

from insconv.losses import balanced_class_weights
from insconv.tasks.train import build, train


def _cfg(tmp_path, cache, name, *extra):
    ov = tiny_overrides(cache, tmp_path / name)
    if any(e.startswith("debug=") for e in extra):  # debug overlays drop callbacks and loggers
        ov = [o for o in ov if not o.startswith(("callbacks.", "logger="))]
    return compose_train(ov + list(extra))


def _history(run) -> list[dict[str, float]]:
    with open(run / "metrics_history.csv") as f:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


def test_overfits_one_room(tiny_cache_dir, tmp_path):
    # the debug overlay's recipe (one batch, no augmentation) on the real config
    cfg = _cfg(tmp_path, tiny_cache_dir, "overfit", "debug=overfit", "trainer.max_epochs=150",
               "trainer.check_val_every_n_epoch=150", "model.m=8", "model.levels=3")  # fmt: skip
    train(cfg)
    summary = json.loads((tmp_path / "overfit" / "run" / "train.json").read_text())
    assert summary["global_step"] == 150
    assert summary["metrics"]["train/miou"] >= 0.9, summary["metrics"]["train/miou"]


def test_short_run_loss_decreases(tiny_cache_dir, tmp_path):
    train(_cfg(tmp_path, tiny_cache_dir, "short", "trainer.max_epochs=8", "model.m=8", "model.levels=3"))
    rows = _history(tmp_path / "short" / "run")
    assert len(rows) == 8
    first, last = rows[0], rows[-1]
    assert last["train/semantic_epoch"] < 0.8 * first["train/semantic_epoch"], (first, last)
    assert last["train/total_epoch"] < first["train/total_epoch"]


def test_fixed_seed_repeats_the_run(tiny_cache_dir, tmp_path):
    runs = []
    for name in ("a", "b"):
        train(_cfg(tmp_path, tiny_cache_dir, name, "trainer.max_epochs=3", "seed=7"))
        runs.append(_history(tmp_path / name / "run"))
    assert runs[0] == runs[1]
    other = tmp_path / "c"
    train(_cfg(tmp_path, tiny_cache_dir, "c", "trainer.max_epochs=3", "seed=8"))
    assert _history(other / "run") != runs[0]


def test_class_balance_weights_come_from_the_training_split(tiny_cache_dir, tmp_path):
    cfg = _cfg(tmp_path, tiny_cache_dir, "balance", "loss.class_balance=0.5", "trainer.max_epochs=1", "logger=none")
    dm, model, trainer = build(cfg)
    assert model.criterion.class_weights is None
    trainer.fit(model, datamodule=dm)
    counts = dm.class_counts()
    assert sum(counts) == sum(int((s.complete().semantic >= 0).sum()) for s in dm.train_set.sources)
    expect = balanced_class_weights(counts, 0.5)
    assert model.criterion.class_weights.tolist() == pytest.approx(expect)
    assert max(expect) > 1.0 > min(expect)  # the tiny rooms are unbalanced
