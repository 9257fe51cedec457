"""Every config group option composes; the cheap objects instantiate from their _target_."""

from importlib.util import find_spec
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from trainkit import CONF_DIR, compose_train

from insconv.lit.layer_sync import SparseBatchNormSync
from insconv.tasks._hydra import instantiate_group

CONF = Path(CONF_DIR)


def _options(group):
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _base(tmp_path):
    return [f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/out", f"hydra.run.dir={tmp_path}/out"]


def test_defaults_are_the_main_job(tmp_path):
    cfg = compose_train(_base(tmp_path))
    assert cfg.data.dataset == "synthetic" and cfg.data.voxel_size == 0.05
    assert cfg.model.m == 16 and cfg.trainer.accelerator == "cpu" and cfg.trainer.devices == 1
    # the main job's recipe (docs/TRAINING.md): 2 rooms per BatchNorm, balanced CE, light Eq. 6
    assert (cfg.data.batch_size, cfg.data.max_voxels, cfg.model.bn_recalibration) == (2, 5000, 32)
    assert (cfg.loss.class_balance, cfg.loss.discriminative_weight) == (0.5, 0.25)
    assert cfg.logger.wandb.offline is True  # works without an account
    assert cfg.callbacks.last_checkpoint.filename == "last" and cfg.callbacks.last_checkpoint.every_n_epochs == 1
    assert cfg.callbacks.model_checkpoint.monitor == cfg.optimized_metric == "val/miou"
    assert str(cfg.data.root).startswith(str(tmp_path))


@pytest.mark.parametrize("group", ["data", "model", "loss", "trainer", "callbacks", "logger", "experiment", "debug"])
def test_every_option_composes(tmp_path, group):
    for opt in _options(group):
        cfg = compose_train(_base(tmp_path) + [f"{group}={opt}"])
        OmegaConf.to_container(cfg.data, resolve=True)
        OmegaConf.to_container(cfg.model, resolve=True)


def test_model_loss_data_instantiate_with_primitive_hparams(tmp_path):
    for model in _options("model"):
        image = model.startswith("image2d")
        loss = ["loss=image"] if image else []  # the 2D network takes the per-pixel loss
        cfg = compose_train(_base(tmp_path) + [f"model={model}", "model/scheduler=onecycle", "model/optimizer=adam"]
                            + loss)  # fmt: skip
        mod = instantiate(cfg.model, in_channels=3, loss=OmegaConf.to_container(cfg.loss, resolve=True))
        size = "width" if image else "m"
        assert mod.hparams[size] == cfg.model[size] and isinstance(mod.hparams.optimizer, dict)
        assert mod.hparams.scheduler["_target_"].endswith("one_cycle")
    dm = instantiate(compose_train(_base(tmp_path) + ["data.features=[color,normal]"]).data)
    assert dm.in_channels == 6 and dm.builder.num_partial == 2


def test_callbacks_and_loggers_instantiate(tmp_path):
    cfg = compose_train(_base(tmp_path) + ["callbacks=early_stopping", "logger=many"])
    names = {type(c).__name__ for c in instantiate_group(cfg.callbacks, "callbacks")}
    assert names == {"ModelCheckpoint", "LearningRateMonitor", "TQDMProgressBar", "EarlyStopping", "LearningCurves"}
    loggers = {type(lg).__name__ for lg in instantiate_group(cfg.logger, "logger")}
    assert loggers == {"CSVLogger", "TensorBoardLogger", "WandbLogger"}
    with pytest.raises(ValueError, match="_target_"):
        instantiate_group(OmegaConf.create({"x": {"a": 1}}), "callbacks")


def test_trainer_kinds(tmp_path):
    cpu = compose_train(_base(tmp_path) + ["trainer=ddp_cpu"]).trainer
    assert cpu.strategy == "ddp_spawn" and cpu.devices == 2 and cpu.accelerator == "cpu"
    ddp = compose_train(_base(tmp_path) + ["trainer=ddp"]).trainer
    assert ddp.strategy == "ddp" and not ddp.get("sync_batchnorm")  # torch's SyncBatchNorm takes no SparseTensor
    for t in (cpu, ddp):
        assert [type(p) for p in instantiate(t.plugins)] == [SparseBatchNormSync]


@pytest.mark.skipif(find_spec("hydra_plugins.hydra_optuna_sweeper") is None,
                    reason="hydra-optuna-sweeper not installed")
def test_optuna_search_config(tmp_path):
    cfg = compose_train(_base(tmp_path) + ["hparams_search=optuna"])
    assert cfg.hydra.sweeper.direction == "maximize" and "model.optimizer.lr" in cfg.hydra.sweeper.params


@pytest.mark.skipif(find_spec("hydra_plugins.hydra_submitit_launcher") is None,
                    reason="hydra-submitit-launcher not installed")
def test_slurm_launcher_config(tmp_path):
    cfg = compose_train(_base(tmp_path) + ["hydra/launcher=slurm", "hydra.launcher.partition=gpu"])
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher") and cfg.hydra.launcher.partition == "gpu"
    assert cfg.hydra.launcher.gpus_per_node == 1


def test_eval_config_composes_and_dispatches_online(tmp_path):
    cfg = compose_train(_base(tmp_path) + ["ckpt_path=x.ckpt", "levels=[0.5]"], config_name="eval")
    assert cfg.mode == "offline" and cfg.split == "val" and list(cfg.levels) == [0.5]
    assert cfg.clustering._target_.endswith("InstanceClusterer") and cfg.data.seed == cfg.seed
    online = compose_train([], config_name="online")  # eval.py --config-name online -> tasks.online.run
    assert online.mode in ("online", "ablation")


def test_device_setting_is_checked_before_any_work():
    from insconv.tasks._hydra import torch_device

    assert torch_device(None) == torch_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="device=tpu9: not a torch device"):
        torch_device("tpu9")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device=cuda: CUDA is not available \(torch .*\); use device=cpu"):
            torch_device("cuda")


def test_synthetic_long_is_the_main_job_for_six_times_the_steps(tmp_path):
    main = compose_train(_base(tmp_path))
    long = compose_train(_base(tmp_path) + ["experiment=synthetic_long"])
    for key in ("data", "model", "loss"):
        assert OmegaConf.to_container(long[key], resolve=True) == OmegaConf.to_container(main[key], resolve=True), key
    assert long.trainer.max_epochs == 6 * main.trainer.max_epochs
    assert long.trainer.accelerator == main.trainer.accelerator == "cpu"


def test_synthetic_more_is_synthetic_long_over_five_times_the_rooms(tmp_path):
    from insconv.data.synth.build import DEFAULT_CONFIG, SyntheticConfig

    long = compose_train(_base(tmp_path) + ["experiment=synthetic_long"])
    more = compose_train(_base(tmp_path) + ["experiment=synthetic_more"])
    rooms = SyntheticConfig(**more.data.synthetic)
    train_rooms = rooms.num_train + rooms.extra_train
    assert train_rooms == 5 * DEFAULT_CONFIG.num_train and rooms.num_val == DEFAULT_CONFIG.num_val
    steps = more.trainer.max_epochs * train_rooms // more.data.batch_size
    assert steps == long.trainer.max_epochs * DEFAULT_CONFIG.num_train // long.data.batch_size
    assert more.data.root != long.data.root  # the default set stays as it is
    for key in ("model", "loss"):
        assert OmegaConf.to_container(more[key], resolve=True) == OmegaConf.to_container(long[key], resolve=True), key
