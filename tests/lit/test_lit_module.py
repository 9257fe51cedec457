"""InsConvLitModule: losses, gradients, validation metrics, primitive hparams, checkpoints."""

import math
import subprocess
import sys

import lightning as L
import numpy as np
import pytest
import torch
from torchmetrics.classification import BinaryAUROC
from trainkit import TRAIN_SCENES, VAL_SCENES

from insconv.data.train.collate import collate_groups
from insconv.data.train.datamodule import InsConvDataModule
from insconv.data.train.dataset import GroupDataset
from insconv.data.train.groups import CachedSource, GroupBuilder
from insconv.lit.module import InsConvLitModule
from insconv.lit.schedules import WarmupCosine, cosine_with_warmup, one_cycle
from insconv.losses import uncertainty_targets
from insconv.metrics import SemanticMetrics
from insconv.models import recalibrate_batchnorm

NET = dict(in_channels=3, m=4, levels=2, reps=1, embed_dim=4)


def _batch(cache, names=TRAIN_SCENES[:2]):
    ds = GroupDataset([CachedSource(cache, n) for n in names], GroupBuilder(voxel_size=0.1, num_partial=2), seed=0)
    return collate_groups([ds[(i, 0)] for i in range(len(names))])


def _dm(cache, **kw):
    return InsConvDataModule(dataset="scannet", root=str(cache), cache_dir=str(cache), voxel_size=0.1,
                             num_workers=0, **kw)  # fmt: skip


def _primitive(x):
    if isinstance(x, dict):
        return all(isinstance(k, str) and _primitive(v) for k, v in x.items())
    if isinstance(x, list):
        return all(_primitive(v) for v in x)
    return x is None or isinstance(x, bool | int | float | str)


@pytest.mark.parametrize("weights", [{}, {"uncertainty_weight": 0.0, "consistency_weight": 0.0}])
def test_training_step_reaches_every_parameter(tiny_cache_dir, weights):
    mod = InsConvLitModule(**NET, loss=weights)
    batch = _batch(tiny_cache_dir)
    loss = mod.training_step(batch, 0)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in mod.named_parameters() if p.grad is None]
    assert not missing, missing
    if not weights:
        assert float(mod.net.heads.uncertainty.weight.grad.abs().sum()) > 0


def test_loss_spec_with_target_and_bad_specs():
    mod = InsConvLitModule(**NET, loss={"_target_": "insconv.losses.InsConvLoss", "consistency_weight": 0.5})
    assert mod.criterion.weights["consistency"] == 0.5
    with pytest.raises(ValueError, match="class_names"):
        InsConvLitModule(**NET, num_classes=3, class_names=["a", "b"])
    from omegaconf import OmegaConf

    with pytest.raises(ValueError, match="plain dict"):
        InsConvLitModule(**NET, loss=OmegaConf.create({"semantic_weight": 1.0}))


def test_optimizer_groups_and_schedule(tiny_cache_dir):
    mod = InsConvLitModule(**NET, optimizer={"_target_": "torch.optim.AdamW", "lr": 0.01, "weight_decay": 0.1},
                           scheduler={"_target_": "insconv.lit.schedules.cosine_with_warmup",
                                      "warmup_fraction": 0.25, "interval": "step"})  # fmt: skip
    trainer = L.Trainer(max_epochs=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0)  # fmt: skip
    trainer.fit(mod, datamodule=_dm(tiny_cache_dir))
    cfg = mod.configure_optimizers()
    decay, no_decay = cfg["optimizer"].param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert all(p.dim() > 1 for p in decay["params"]) and all(p.dim() <= 1 for p in no_decay["params"])
    assert cfg["lr_scheduler"]["interval"] == "step"
    assert cfg["lr_scheduler"]["scheduler"].lr_lambdas[0].total == 8  # 4 scenes x 2 epochs
    # the schedule ran: the final lr is the cosine floor, not the configured peak
    assert math.isclose(trainer.optimizers[0].param_groups[0]["lr"], 0.01 * WarmupCosine(8, 2, 0.01)(8))
    mod.hparams.scheduler = {"_target_": "insconv.lit.schedules.one_cycle", "interval": "hour"}
    with pytest.raises(ValueError, match="interval"):
        mod.configure_optimizers()


def test_schedules(tmp_path):
    f = WarmupCosine(total=100, warmup=10, min_ratio=0.1)
    assert math.isclose(f(0), 0.1) and math.isclose(f(9), 1.0)
    assert math.isclose(f(10), 1.0) and math.isclose(f(55), 0.55, rel_tol=1e-6) and math.isclose(f(100), 0.1)
    assert math.isclose(f(500), 0.1)
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.SGD([p], lr=0.5)
    s = one_cycle(opt, total_steps=10, pct_start=0.5)
    lrs = []
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        s.step()
    assert math.isclose(max(lrs), 0.5, rel_tol=1e-6) and lrs[0] < 0.05
    for sched in (s, cosine_with_warmup(torch.optim.SGD([p], lr=1.0), total_steps=20)):
        torch.save(sched.state_dict(), tmp_path / "s.pt")
        torch.load(tmp_path / "s.pt", weights_only=True)  # numbers only
    with pytest.raises(ValueError, match="total_steps"):
        cosine_with_warmup(opt, 0)


def test_validation_metrics_match_a_manual_computation(tiny_cache_dir):
    L.seed_everything(0)
    mod = InsConvLitModule(**NET)
    dm = _dm(tiny_cache_dir)
    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)  # fmt: skip
    trainer.fit(mod, datamodule=dm)
    got = {k: float(v) for k, v in trainer.validate(mod, datamodule=dm, verbose=False)[0].items()}
    mod.eval()
    sem, auroc = SemanticMetrics(20), BinaryAUROC()
    n_groups, labels = 0, []
    with torch.no_grad():
        for batch in dm.val_dataloader():
            n_groups += batch.num_groups
            out = mod(batch)
            comp = batch.row_complete
            sem.update(out.logits[comp].argmax(1), batch.semantic[comp])
            rows = torch.nonzero(batch.corr >= 0).squeeze(1)
            t = uncertainty_targets(out.logits[rows], out.embedding[rows], out.logits, out.embedding, batch.corr[rows])
            auroc.update(torch.sigmoid(out.uncertainty[rows]), t.target.long())
            labels.append(t.target)
    s = sem.compute()
    assert n_groups == len(VAL_SCENES)
    assert math.isclose(got["val/miou"], float(s["miou"]), abs_tol=1e-6)
    assert math.isclose(got["val/macc"], float(s["macc"]), abs_tol=1e-6)
    for c, name in enumerate(mod.class_names):
        key = f"val_iou/{name.replace(' ', '_')}"
        if math.isnan(float(s["iou"][c])):
            assert key not in got
        else:
            assert math.isclose(got[key], float(s["iou"][c]), abs_tol=1e-6)
    labels = torch.cat(labels)
    assert math.isclose(got["val/unc_pos_rate"], float(labels.mean()), abs_tol=1e-6)
    if 0 < labels.sum() < labels.numel():
        assert abs(got["val/unc_auroc"] - float(auroc.compute())) < 0.02  # 200-bin approximation
    else:  # undefined with one class: not logged
        assert "val/unc_auroc" not in got
    for k in ("val/semantic", "val/discriminative", "val/uncertainty", "val/consistency", "val/total"):
        assert k in got and np.isfinite(got[k])


def test_checkpoint_weights_only_and_without_hydra(tiny_cache_dir, tmp_path):
    mod = InsConvLitModule(**NET, loss={"consistency_weight": 0.5})
    assert _primitive(dict(mod.hparams))
    dm = _dm(tiny_cache_dir)
    trainer = L.Trainer(max_epochs=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=1, default_root_dir=tmp_path,
                        callbacks=[L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path, save_last=True)])  # fmt: skip
    trainer.fit(mod, datamodule=dm)
    path = tmp_path / "last.ckpt"
    raw = torch.load(path, weights_only=True)
    assert _primitive(raw["hyper_parameters"])
    loaded = InsConvLitModule.load_from_checkpoint(path, weights_only=True, map_location="cpu")
    assert loaded.criterion.weights["consistency"] == 0.5
    batch = _batch(tiny_cache_dir, VAL_SCENES[:1])
    mod.eval()
    loaded.eval()
    with torch.no_grad():
        a, b = mod(batch), loaded(batch)
    assert torch.equal(a.logits, b.logits) and torch.equal(a.embedding, b.embedding)
    # a fresh interpreter loads the network with neither Lightning nor Hydra imported
    code = (
        "import sys, torch\n"
        "from insconv.lit import load_model\n"
        f"net = load_model({str(path)!r})\n"
        "assert 'lightning' not in sys.modules and 'hydra' not in sys.modules, 'heavy import'\n"
        "print(sum(p.numel() for p in net.parameters()), net.training)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    n, training = res.stdout.split()
    assert int(n) == sum(p.numel() for p in mod.net.parameters()) and training == "False"


def test_read_network_errors_name_the_file(tmp_path):
    from insconv.lit.checkpoint import CheckpointError, read_network

    with pytest.raises(CheckpointError, match="none.ckpt: checkpoint file not found"):
        read_network(tmp_path / "none.ckpt")
    torch.save({"foo": 1}, tmp_path / "bad.ckpt")
    with pytest.raises(ValueError, match="bad.ckpt: neither a Lightning checkpoint nor a state dict"):
        read_network(tmp_path / "bad.ckpt")
    mod = InsConvLitModule(**NET)
    torch.save({"state_dict": {f"net.{k}": v for k, v in mod.net.state_dict().items()},
                "hyper_parameters": {**NET, "m": NET["m"] * 2}}, tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match="other.ckpt: tensor .* the model config .* needs"):
        read_network(tmp_path / "other.ckpt")


def test_read_network_takes_checkpoints_and_state_dicts_alike(tmp_path):
    from safetensors.torch import save_file

    from insconv.lit.checkpoint import read_network

    mod = InsConvLitModule(**NET)
    state = mod.net.state_dict()
    torch.save({"state_dict": {f"net.{k}": v for k, v in state.items()}, "hyper_parameters": dict(NET)},
               tmp_path / "m.ckpt")
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "m.safetensors"))
    torch.save(state, tmp_path / "m.pt")
    for name, kind in (("m.ckpt", "lightning checkpoint"), ("m.safetensors", "safetensors state dict"),
                       ("m.pt", "state dict")):
        net, record = read_network(tmp_path / name)
        assert record["kind"] == kind and record["config"] == mod.net.config and not net.training
        assert all(torch.equal(net.state_dict()[k], v) for k, v in state.items())
    assert read_network(tmp_path / "m.ckpt")[1]["hyper_parameters"]["m"] == NET["m"]


def test_batchnorm_recalibration_is_the_average_over_the_inputs(tiny_cache_dir):
    mod = InsConvLitModule(**NET)
    batches = [_batch(tiny_cache_dir, [n]) for n in TRAIN_SCENES[:2]]
    bn = mod.net.backbone.body.pre_blocks[0].bn1  # sees the stem's output
    stem_out = [mod.net.backbone.stem(b.sparse()).feats.detach() for b in batches]
    mod.eval()
    assert recalibrate_batchnorm(mod.net, [b.sparse() for b in batches]) == 2
    assert not mod.net.training and bn.momentum == 0.1  # mode and momentum restored
    mean = torch.stack([f.mean(0) for f in stem_out]).mean(0)
    var = torch.stack([f.var(0, unbiased=True) for f in stem_out]).mean(0)
    assert torch.allclose(bn.running_mean, mean, atol=1e-6) and torch.allclose(bn.running_var, var, atol=1e-5)
    assert int(bn.num_batches_tracked) == 2
    before = [p.clone() for p in mod.parameters()]
    # statistics only: no parameter moves, the same result again
    recalibrate_batchnorm(mod.net, [b.sparse() for b in batches])
    assert all(torch.equal(a, b) for a, b in zip(before, mod.parameters()))
    assert torch.allclose(bn.running_mean, mean, atol=1e-6)
