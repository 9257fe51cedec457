"""Export task and entry point: checkpoint kinds, validation gate, atomic output, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from incremental.inckit import tiny_model
from safetensors.torch import save_file

from insconv.incremental import load
from insconv.lit.checkpoint import infer_model_config
from insconv.tasks.export import ExportError, export

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("export", overrides=["export=quick", "threads=1", *overrides])


@pytest.fixture
def model():
    return tiny_model(torch.float32, m=4, levels=3, reps=1, seed=11)


def _lightning_ckpt(model, path: Path) -> Path:
    """A checkpoint laid out as InsConvLitModule's (state_dict "net.*", plain hyper_parameters)."""
    sd = {f"net.{k}": v for k, v in model.state_dict().items()}
    sd["criterion.dummy"] = torch.zeros(1)
    hp = {**model.config, "loss": None, "optimizer": {"_target_": "torch.optim.AdamW", "lr": 1e-3},
          "scheduler": None, "class_names": [str(i) for i in range(5)], "ignore_index": -100}
    torch.save({"state_dict": sd, "hyper_parameters": hp, "epoch": 3}, path)
    return path


def _no_temp_left(parent: Path) -> None:
    assert not [p for p in parent.iterdir() if p.name.startswith(".")], list(parent.iterdir())


def test_export_lightning_checkpoint(tmp_path, model):
    ck = _lightning_ckpt(model, tmp_path / "last.ckpt")
    out = tmp_path / "art"
    res = export(_cfg(f"ckpt={ck}", f"out_dir={out}"))
    assert res["passed"] and Path(res["out_dir"]) == out
    for name in ("format.json", "config.json", "weights.safetensors", "neighbour_propagation.safetensors",
                 "validation.json", "validation.md", "validation_error.png"):
        assert (out / name).is_file(), name
    assert (out / "validation_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "validation.json").read_text())
    assert report["passed"] and set(report["summary"]) == {"exact", "ins", "ins_np"}
    assert report["summary"]["exact"]["max_abs_all"] <= 1e-4
    assert report["sequences"][0]["frames"][0]["modes"]["ins"]["updated"]["sites"] > 0
    assert "| ins_np |" in (out / "validation.md").read_text()
    net = load(out)
    assert net.mode == "ins_np" and net.neighbour_weights
    for k, v in model.state_dict().items():
        assert torch.equal(net.model.state_dict()[k], v)
    _no_temp_left(tmp_path)


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_export_plain_state_dict_infers_the_config(tmp_path, model, suffix):
    p = tmp_path / f"weights{suffix}"
    if suffix == ".pt":
        torch.save(model.state_dict(), p)
    else:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(p))
    assert infer_model_config(model.state_dict()) == model.config
    res = export(_cfg(f"ckpt={p}", f"out_dir={tmp_path / 'a'}"))
    assert res["passed"]
    assert json.loads((tmp_path / "a" / "config.json").read_text())["model"] == model.config
    # an explicit model config that does not fit the weights
    with pytest.raises(ExportError, match="another model"):
        export(_cfg(f"ckpt={p}", f"out_dir={tmp_path / 'b'}", "model=m32"))
    assert not (tmp_path / "b").exists()


def test_export_rejects_other_models_and_bad_files(tmp_path):
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"model.encoder.weight": torch.zeros(2)}, "hyper_parameters": {}}, other)
    with pytest.raises(ExportError, match="another model"):
        export(_cfg(f"ckpt={other}", f"out_dir={tmp_path / 'x'}"))
    torch.save({"state_dict": {"net.encoder.weight": torch.zeros(2)}, "hyper_parameters": {}}, other)
    with pytest.raises(ExportError, match="not an InsConvNet"):
        export(_cfg(f"ckpt={other}", f"out_dir={tmp_path / 'x'}"))
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ExportError, match="cannot load"):
        export(_cfg(f"ckpt={tmp_path / 'junk.ckpt'}", f"out_dir={tmp_path / 'x'}"))
    with pytest.raises(ExportError, match="not found"):
        export(_cfg(f"ckpt={tmp_path / 'missing.ckpt'}", f"out_dir={tmp_path / 'x'}"))
    assert not (tmp_path / "x").exists()


def test_existing_out_dir_needs_overwrite(tmp_path, model):
    ck = _lightning_ckpt(model, tmp_path / "m.ckpt")
    out = tmp_path / "art"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(ExportError, match="exists"):
        export(_cfg(f"ckpt={ck}", f"out_dir={out}"))
    export(_cfg(f"ckpt={ck}", f"out_dir={out}", "overwrite=true"))
    assert not (out / "old.txt").exists() and (out / "format.json").is_file()
    _no_temp_left(tmp_path)


def test_export_fails_when_exact_is_off_tolerance(tmp_path, model):
    ck = _lightning_ckpt(model, tmp_path / "m.ckpt")
    out = tmp_path / "art"
    with pytest.raises(ExportError, match="exact mode max abs feature error .* > tolerance"):
        export(_cfg(f"ckpt={ck}", f"out_dir={out}", "export.exact_atol=1e-15"))
    assert not out.exists()
    _no_temp_left(tmp_path)


def test_cli_entry_points(tmp_path, model):
    ck = _lightning_ckpt(model, tmp_path / "m.ckpt")
    common = ["export=quick", "threads=1", f"hydra.run.dir={tmp_path / 'hydra'}"]
    ok = subprocess.run([sys.executable, "-m", "export", f"ckpt={ck}", f"out_dir={tmp_path / 'a'}", *common],
                        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "a" / "format.json").is_file()
    bad = subprocess.run([sys.executable, "export/export.py", f"ckpt={tmp_path / 'missing.ckpt'}",
                          f"out_dir={tmp_path / 'b'}", *common], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1
    assert "export failed: ckpt:" in bad.stderr and "not found" in bad.stderr
    assert not (tmp_path / "b").exists()


def test_export_checkpoint_of_the_lightning_module(tmp_path):
    """A checkpoint with the real InsConvLitModule's state dict and hyper-parameters."""
    from insconv.lit.module import InsConvLitModule

    torch.manual_seed(0)
    lit = InsConvLitModule(in_channels=3, m=4, levels=3, reps=1, num_classes=5, embed_dim=3)
    ck = tmp_path / "lit.ckpt"
    torch.save({"state_dict": lit.state_dict(), "hyper_parameters": dict(lit.hparams),
                "pytorch-lightning_version": "2.4.0", "epoch": 0, "global_step": 1}, ck)
    res = export(_cfg(f"ckpt={ck}", f"out_dir={tmp_path / 'art'}"))
    assert res["passed"]
    net = load(tmp_path / "art")
    assert net.model.config == {"in_channels": 3, "m": 4, "levels": 3, "reps": 1, "num_classes": 5, "embed_dim": 3}
    for k, v in lit.net.state_dict().items():
        assert torch.equal(net.model.state_dict()[k], v)


def _image2d_checkpoint(path: Path, seed: int = 0) -> Path:
    from insconv.image import ImageSegNet

    torch.manual_seed(seed)
    net = ImageSegNet(width=4, depth=2)
    with torch.no_grad():  # non-trivial BatchNorm statistics
        net.train()(torch.rand(2, 3, 32, 40))
    torch.save(net.eval().state_dict(), path)
    return path


def _image2d_3d_checkpoint(tmp_path: Path, image_ckpt: Path, fill_radius: int = 1) -> Path:
    """A 3D checkpoint trained with the image2d input: 44 channels, the 2D network's record in its hparams."""
    from insconv.lit.checkpoint import image_features

    model = tiny_model(torch.float32, m=4, levels=3, reps=1, seed=12, in_channels=44)
    ck = _lightning_ckpt(model, tmp_path / "img3d.ckpt")
    obj = torch.load(ck, weights_only=True)
    obj["hyper_parameters"]["image2d"] = image_features(str(image_ckpt), fill_radius=fill_radius).record()
    torch.save(obj, ck)
    return ck


def test_export_takes_the_recorded_2d_network_along(tmp_path):
    """A network with the image2d input: the artifact carries the 2D network its checkpoint records
    (weights and projection settings), read back without Lightning or Hydra."""
    from insconv.image.scene_features import load_image_features
    from insconv.incremental.artifact import read_inputs

    image_ckpt = _image2d_checkpoint(tmp_path / "image2d.pt")
    out = tmp_path / "art"
    res = export(_cfg(f"ckpt={_image2d_3d_checkpoint(tmp_path, image_ckpt)}", f"out_dir={out}"))
    assert res["passed"] and (out / "image2d_network.safetensors").is_file()
    inputs, _ = read_inputs(out)
    assert inputs["features"] == ["color", "image2d"]
    features = load_image_features(out)
    assert features.fill_radius == 1 and features.checkpoint == str(image_ckpt.resolve())
    saved = torch.load(image_ckpt, weights_only=True)
    assert all(torch.equal(v, saved[k]) for k, v in features.net.state_dict().items())
    assert load(out).model.config["in_channels"] == 44


def test_export_refuses_a_2d_network_that_is_not_the_recorded_one(tmp_path):
    ck = _image2d_3d_checkpoint(tmp_path, _image2d_checkpoint(tmp_path / "a.pt", seed=0))
    other = _image2d_checkpoint(tmp_path / "b.pt", seed=1)
    with pytest.raises(ExportError, match="is not the 2D network the 3D network was trained with"):
        export(_cfg(f"ckpt={ck}", f"image2d.checkpoint={other}", f"out_dir={tmp_path / 'art'}"))
    model = tiny_model(torch.float32, m=4, levels=3, reps=1, seed=12, in_channels=44)
    with pytest.raises(ExportError, match=r"44 input channels.*none fits without a 2D network"):
        export(_cfg(f"ckpt={_lightning_ckpt(model, tmp_path / 'bare.ckpt')}", f"out_dir={tmp_path / 'art'}"))
    assert not (tmp_path / "art").exists()
