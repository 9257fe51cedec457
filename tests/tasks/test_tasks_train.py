"""train(cfg) on the real config, shrunk: fast_dev_run, ddp_cpu, kill-and-resume, multirun, train -> eval."""

import json
import math
import os
import subprocess
import sys
from importlib.util import find_spec
from pathlib import Path

import pytest
import torch
from trainkit import CONF_DIR, Crash, compose_train, tiny_overrides

from insconv.tasks.train import train

REPO = Path(CONF_DIR).parent


def _run(tmp_path, cache, *extra, name="run"):
    ov = tiny_overrides(cache, tmp_path / name)
    if any(e.startswith("debug=") for e in extra):  # debug overlays drop callbacks and loggers
        ov = [o for o in ov if not o.startswith(("callbacks.", "logger="))]
    cfg = compose_train(ov + list(extra))
    return train(cfg), tmp_path / name / "run"


def test_fast_dev_run(tiny_cache_dir, tmp_path):
    value, out = _run(tmp_path, tiny_cache_dir, "debug=fdr")
    assert math.isfinite(value)
    summary = json.loads((out / "train.json").read_text())
    assert summary["optimized_metric"] == "val/miou" and summary["global_step"] == 1
    assert "train/semantic_step" in summary["metrics"] or "train/semantic" in str(summary["metrics"])


def test_train_then_eval(tiny_cache_dir, tmp_path):
    value, out = _run(tmp_path, tiny_cache_dir, "trainer.max_epochs=3", "clustering.min_size=3", "min_region_size=3")
    summary = json.loads((out / "train.json").read_text())
    assert summary["value"] == value and summary["epochs"] == 3
    best, last = Path(summary["best_checkpoint"]), Path(summary["last_checkpoint"])
    assert best.is_file() and last.is_file() and last.name == "last.ckpt"
    for term in ("semantic", "discriminative", "uncertainty", "consistency", "disc_pull", "disc_push"):
        assert f"val/{term}" in summary["metrics"] and f"train/{term}_epoch" in summary["metrics"]
    assert "val/unc_auroc" in summary["metrics"] and "train/miou" in summary["metrics"]
    history = (out / "metrics_history.csv").read_text().splitlines()
    assert history[0].startswith("epoch,step,train/miou") and len(history) == 1 + 3  # one row per validation
    assert (out / "learning_curves.png").stat().st_size > 1000
    csv = (out / "csv" / "version_0" / "metrics.csv").read_text().splitlines()[0]
    assert "train/consistency_step" in csv and "val_iou/wall" in csv and "lr-AdamW" in csv

    from insconv.tasks.evaluate import evaluate

    ev_out = tmp_path / "eval"
    cfg = compose_train(tiny_overrides(tiny_cache_dir, tmp_path / "eval_cfg")[:9] + [
        f"ckpt_path={best}", "levels=[0.5]", f"paths.output_dir={ev_out}", f"paths.root_dir={tmp_path}",
        f"hydra.run.dir={ev_out}", "threads=1", "clustering.min_size=3", "min_region_size=3",
    ], config_name="eval")  # fmt: skip
    metrics = evaluate(cfg)
    saved = json.loads((ev_out / "metrics.json").read_text())
    assert set(saved["levels"]) == {"1.000", "0.500"} and saved["scenes"] == 2
    full = metrics["levels"]["1.000"]
    # full-scene inference of the best checkpoint = what its validation measured on complete scenes
    assert math.isclose(full["miou"], summary["metrics"]["val/miou"], abs_tol=1e-5)
    assert math.isclose(full["macc"], summary["metrics"]["val/macc"], abs_tol=1e-5)
    assert metrics["levels"]["0.500"]["voxels"] < full["voxels"]
    for k in ("ap", "ap50", "ap25"):  # the best checkpoint's validation AP is eval.py's AP
        assert 0.0 <= full[k] <= 1.0 and math.isclose(full[k], summary["metrics"][f"val/{k}"], abs_tol=1e-6)
    assert set(full["iou"]) >= {"wall", "floor", "cabinet"}
    md = (ev_out / "metrics.md").read_text()
    assert "| 1.000 |" in md and "| 0.500 |" in md and "AP@50" in md
    unc = metrics["levels"]["0.500"]["uncertainty"]
    assert metrics["levels"]["1.000"]["uncertainty"] is None and unc["voxels"] > 0
    assert 0.0 <= unc["auroc"] <= 1.0 and 0.0 < unc["pos_rate"] < 1.0 and "0.4" in unc["theta"]
    assert "Uncertainty head" in md and (ev_out / "reliability.png").stat().st_size > 1000
    conf = metrics["levels"]["0.500"]["uncertainty_confidence_auroc"]  # the head's untrained reference
    assert 0.0 <= conf <= 1.0 and metrics["levels"]["1.000"]["uncertainty_confidence_auroc"] is None
    assert f"| {conf:.3f} |" in md


def test_kill_and_resume_gives_the_same_next_epoch_state(tiny_cache_dir, tmp_path):
    _, ref = _run(tmp_path, tiny_cache_dir, "trainer.max_epochs=3", "validate_best=false", name="ref")
    crash = ["trainer.max_epochs=3", "validate_best=false",
             "+callbacks.crash._target_=trainkit.CrashAt", "+callbacks.crash.epoch=2",
             "+callbacks.crash.batch=1"]  # fmt: skip
    with pytest.raises(Crash):
        _run(tmp_path, tiny_cache_dir, *crash, name="resumed")
    out = tmp_path / "resumed" / "run"
    assert json.loads(json.dumps(torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["epoch"])) == 1
    _run(tmp_path, tiny_cache_dir, "trainer.max_epochs=3", "validate_best=false", "ckpt_path=last", name="resumed")
    a = torch.load(ref / "checkpoints" / "last.ckpt", weights_only=True)
    b = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2 and a["global_step"] == b["global_step"] == 6  # 2 batches of 2 groups
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    sa, sb = a["optimizer_states"][0]["state"], b["optimizer_states"][0]["state"]
    assert all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)


def test_ddp_two_cpu_processes(tiny_cache_dir, tmp_path):
    value, out = _run(tmp_path, tiny_cache_dir, "trainer=ddp_cpu", "trainer.max_epochs=1",
                      "trainer.check_val_every_n_epoch=1", "data.batch_size=2")  # fmt: skip
    assert math.isfinite(value)
    summary = json.loads((out / "train.json").read_text())
    assert summary["global_step"] == 2  # 4 train scenes, 2 groups per step: one in each process
    assert summary["value"] == summary["metrics"]["val/miou"]
    # the best checkpoint, validated again after the fit (in this process), scores what it scored in the fit
    history = (out / "metrics_history.csv").read_text().splitlines()
    col = history[0].split(",").index("val/miou")
    assert max(float(r.split(",")[col]) for r in history[1:] if r.split(",")[col]) == pytest.approx(value, abs=1e-6)
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2


def test_ddp_is_deterministic_for_a_seed(tiny_cache_dir, tmp_path):
    args = ("trainer=ddp_cpu", "trainer.max_epochs=1", "validate_best=false", "data.batch_size=2")
    states = []
    for name in ("a", "b"):
        _, out = _run(tmp_path, tiny_cache_dir, *args, name=name)
        states.append(torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"])
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def _multirun(tmp_path, cache, *args, timeout=600):
    ov = [o for o in tiny_overrides(cache, tmp_path) if not o.startswith(("hydra.run.dir", "paths.output_dir"))]
    env = dict(os.environ, WANDB_MODE="offline", HYDRA_FULL_ERROR="1", PYTHONPATH=str(REPO / "tests"))
    res = subprocess.run([sys.executable, str(REPO / "train.py"), "-m", *ov, *args], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=timeout)  # fmt: skip
    assert res.returncode == 0, res.stderr[-4000:]
    return res


def test_multirun_two_jobs_return_their_metric(tiny_cache_dir, tmp_path):
    before = {p.name for p in REPO.iterdir()}
    _multirun(tmp_path, tiny_cache_dir, "model.m=2,4", "trainer.max_epochs=1", "validate_best=false")
    runs = sorted((tmp_path / "multirun").glob("*/train.json"))
    assert len(runs) == 2
    ms = []
    for r in runs:
        assert math.isfinite(json.loads(r.read_text())["value"])
        hp = (r.parent / "csv" / "version_0" / "hparams.yaml").read_text().splitlines()
        ms += [ln for ln in hp if ln.startswith("m:")]
    assert sorted(ms) == ["m: 2", "m: 4"]
    assert {p.name for p in REPO.iterdir()} <= before  # nothing written into the repo


@pytest.mark.slow
@pytest.mark.skipif(find_spec("hydra_plugins.hydra_optuna_sweeper") is None,
                    reason="hydra-optuna-sweeper not installed")
def test_optuna_sweep(tiny_cache_dir, tmp_path):
    _multirun(tmp_path, tiny_cache_dir, "hparams_search=optuna", "hydra.sweeper.n_trials=2",
         "hydra.sweeper.sampler.n_startup_trials=2", "trainer.max_epochs=1", "validate_best=false")  # fmt: skip
    results = list((tmp_path / "multirun").glob("optimization_results.yaml"))
    assert len(results) == 1
    text = results[0].read_text()
    assert "best_value" in text and "best_params" in text
    assert len(list((tmp_path / "multirun").glob("*/train.json"))) == 2


@pytest.mark.slow
@pytest.mark.skipif(find_spec("hydra_plugins.hydra_submitit_launcher") is None,
                    reason="hydra-submitit-launcher not installed")
def test_submitit_local_launcher(tiny_cache_dir, tmp_path):
    """The SLURM launcher's local twin runs the same jobs (as submitit subprocesses)."""
    _multirun(tmp_path, tiny_cache_dir, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10",
              "model.m=2", "trainer.max_epochs=1", "validate_best=false")  # fmt: skip
    runs = list((tmp_path / "multirun").glob("*/train.json"))
    assert len(runs) == 1 and math.isfinite(json.loads(runs[0].read_text())["value"])


@pytest.mark.slow
def test_default_wandb_logger_runs_offline(tiny_cache_dir, tmp_path, monkeypatch):
    """The default logger needs no account: offline runs land in the run directory."""
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    ov = [o for o in tiny_overrides(tiny_cache_dir, tmp_path / "wb") if not o.startswith("logger=")]
    value = train(compose_train(ov + ["trainer.max_epochs=1", "validate_best=false"]))
    assert math.isfinite(value)
    assert list((tmp_path / "wb" / "run" / "wandb").glob("offline-run-*"))


def test_synthetic_path_builds_the_set_and_trains(tmp_path):
    """The default data path: prepare_data builds a (tiny) synthetic set, training reads its cache."""
    tiny = ("{num_train:2,num_val:1,frames:16,width:80,height:60,use_catalog:false,"
            "room_size:[3.0,2.6],max_objects:6,levels:[0.5,1.0]}")  # insconv.data.synth.build.tiny_config
    ov = [o for o in tiny_overrides(tmp_path, tmp_path / "syn") if not o.startswith(("data.", "data="))]
    ov += [f"data.root={tmp_path}/synthetic", f"data.synthetic={tiny}", "data.build_workers=1",
           "data.num_workers=0", "data.persistent_workers=false", "trainer.max_epochs=1", "validate_best=false"]
    value = train(compose_train(ov))
    assert math.isfinite(value)
    root = tmp_path / "synthetic"
    assert (root / "dataset.json").is_file() and len(list((root / "cache").iterdir())) == 3
    summary = json.loads((tmp_path / "syn" / "run" / "train.json").read_text())
    assert summary["global_step"] == 1 and "val/miou_partial" in summary["metrics"]  # 2 rooms, 1 batch of 2


def test_last_checkpoint_follows_every_epoch_not_only_the_best(tiny_cache_dir, tmp_path):
    # monitoring min(epoch) makes epoch 0 the best for good
    _, out = _run(tmp_path, tiny_cache_dir, "trainer.max_epochs=3", "validate_best=false",
                  "callbacks.model_checkpoint.monitor=epoch", "callbacks.model_checkpoint.mode=min")  # fmt: skip
    last = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    assert last["epoch"] == 2 and last["global_step"] == 6  # 2 batches of 2 groups per epoch
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch_000.ckpt", "last.ckpt"]
