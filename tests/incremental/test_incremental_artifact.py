"""Artifact round trip, Lightning/Hydra-free loading, and every kind of bad artifact."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from incremental.inckit import scene_sequence, tiny_model
from safetensors.torch import load_file, save_file

from insconv.incremental import ArtifactError, IncrementalNet, NeighbourWeights, load
from insconv.incremental.artifact import FILES, _sha256, write_artifact

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _neighbour(net: IncrementalNet) -> dict[str, NeighbourWeights]:
    g = torch.Generator().manual_seed(0)
    return {n: NeighbourWeights(torch.randn(op.in_channels, generator=g), torch.tensor(0.1),
                                torch.tensor(0.5)) for n, op in net.ssc_layers.items()}


@pytest.fixture
def artifact(tmp_path):
    model = tiny_model(torch.float32, m=4, levels=3, reps=1, seed=3)
    npw = _neighbour(IncrementalNet(model))
    d = tmp_path / "art"
    d.mkdir()
    write_artifact(d, model, npw, {"mode": "ins_np", "up_rule": "siblings"}, None, {"checkpoint": "test"})
    return d, model, npw


def _rewrite_checksum(d: Path, name: str) -> None:
    fmt = json.loads((d / FILES["format"]).read_text())
    fmt["files"][name] = _sha256(d / name)
    (d / FILES["format"]).write_text(json.dumps(fmt))


def test_round_trip_reproduces_the_network(artifact):
    d, model, npw = artifact
    net = load(d)
    assert net.mode == "ins_np" and net.up_rule == "siblings"
    assert set(net.neighbour_weights) == set(npw)
    ref = IncrementalNet(model, mode="ins_np", neighbour=npw, up_rule="siblings")
    seq = scene_sequence(frames=4, seed=3, dtype=torch.float32)
    for i, fr in enumerate(seq.frames):
        a = net.reset(fr.coords, fr.feats) if i == 0 else net.step(fr.coords, fr.feats)
        b = ref.reset(fr.coords, fr.feats) if i == 0 else ref.step(fr.coords, fr.feats)
        assert torch.equal(a.rows, b.rows)
        assert torch.equal(a.logits, b.logits) and torch.equal(a.features, b.features)
    assert load(d, mode="exact").mode == "exact"


def test_load_imports_neither_lightning_nor_hydra(artifact):
    d, _, _ = artifact
    code = textwrap.dedent(f"""
        import sys
        from importlib.abc import MetaPathFinder

        class Block(MetaPathFinder):
            def find_spec(self, name, path, target=None):
                if name.split(".")[0] in ("lightning", "pytorch_lightning", "hydra", "omegaconf"):
                    raise ImportError("blocked: " + name)
                return None

        sys.meta_path.insert(0, Block())
        import torch
        from insconv.incremental import load
        net = load({str(d)!r}, "cpu")
        c = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]], dtype=torch.int32)
        out = net.reset(c, torch.randn(3, 3))
        assert out.logits.shape == (3, 5)
        bad = [m for m in sys.modules if m.split(".")[0] in ("lightning", "hydra", "omegaconf")]
        assert not bad, bad
        print("ok")
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith("ok")


@pytest.mark.parametrize("name", [FILES["format"], FILES["config"], FILES["weights"], FILES["neighbour"]])
def test_missing_file(artifact, name):
    d, _, _ = artifact
    (d / name).unlink()
    with pytest.raises(ArtifactError, match="missing"):
        load(d)


def test_not_a_directory(tmp_path):
    with pytest.raises(ArtifactError, match="not found"):
        load(tmp_path / "nothing")


def test_version_and_format_mismatch(artifact):
    d, _, _ = artifact
    fmt = json.loads((d / FILES["format"]).read_text())
    (d / FILES["format"]).write_text(json.dumps({**fmt, "version": 99}))
    with pytest.raises(ArtifactError, match="version 99"):
        load(d)
    (d / FILES["format"]).write_text(json.dumps({**fmt, "format": "something-else"}))
    with pytest.raises(ArtifactError, match="format 'something-else'"):
        load(d)


def test_modified_file_fails_the_checksum(artifact):
    d, _, _ = artifact
    with open(d / FILES["weights"], "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(ArtifactError, match="checksum"):
        load(d)


def test_weights_that_do_not_fit_the_config(artifact):
    d, _, _ = artifact
    cfg = json.loads((d / FILES["config"]).read_text())
    cfg["model"]["m"] = 8
    (d / FILES["config"]).write_text(json.dumps(cfg))
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match="has shape"):
        load(d)
    cfg["model"]["m"], cfg["model"]["levels"] = 4, 4
    (d / FILES["config"]).write_text(json.dumps(cfg))
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match="do not fit"):
        load(d)
    cfg["model"]["levels"] = "3"
    (d / FILES["config"]).write_text(json.dumps(cfg))
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match="positive int"):
        load(d)


def test_weights_of_another_model(artifact):
    d, _, _ = artifact
    save_file({"encoder.weight": torch.zeros(3, 3)}, str(d / FILES["weights"]))
    _rewrite_checksum(d, FILES["weights"])
    with pytest.raises(ArtifactError, match="missing"):
        load(d)


def test_bad_neighbour_weights(artifact):
    d, _, _ = artifact
    nb = load_file(str(d / FILES["neighbour"]))
    bad = dict(nb)
    bad["backbone.stem.weight"] = torch.zeros(7)
    save_file(bad, str(d / FILES["neighbour"]))
    _rewrite_checksum(d, FILES["neighbour"])
    with pytest.raises(ArtifactError, match="backbone.stem"):
        load(d)
    save_file({**nb, "backbone.extra.weight": torch.zeros(3), "backbone.extra.bias": torch.zeros(()),
               "backbone.extra.gamma": torch.zeros(())}, str(d / FILES["neighbour"]))
    _rewrite_checksum(d, FILES["neighbour"])
    with pytest.raises(ArtifactError, match="no SSC layer"):
        load(d)


def test_bad_incremental_config(artifact):
    d, _, _ = artifact
    cfg = json.loads((d / FILES["config"]).read_text())
    cfg["incremental"]["mode"] = "turbo"
    (d / FILES["config"]).write_text(json.dumps(cfg))
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match="mode"):
        load(d)


def _edit_json(d: Path, name: str, edit) -> None:
    data = json.loads((d / name).read_text())
    edit(data)
    (d / name).write_text(json.dumps(data))
    if name != FILES["format"]:
        _rewrite_checksum(d, name)


@pytest.mark.parametrize("name, edit, message", [
    (FILES["format"], lambda f: f.pop("files"), r"format.json: field 'files' \(checksums\) missing"),
    (FILES["format"], lambda f: f["files"].pop(FILES["weights"]), "format.json: no checksum for required file weights"),
    (FILES["config"], lambda c: c.pop("dtype"), "config.json: field 'dtype' missing"),
    (FILES["config"], lambda c: c.update(dtype="bfloat16"), "config.json: dtype 'bfloat16' not one of"),
    (FILES["config"], lambda c: c.update(incremental="ins_np"), "config.json: field 'incremental' must be a mapping"),
    (FILES["config"], lambda c: c.update(model=[4, 3]), "model config must be a mapping, got list"),
    (FILES["config"], lambda c: c["model"].update(width=3), r"model config fields missing \[\], unknown \['width'\]"),
])  # fmt: skip
def test_bad_format_and_config_fields_are_named(artifact, name, edit, message):
    d, _, _ = artifact
    _edit_json(d, name, edit)
    with pytest.raises(ArtifactError, match=message):
        load(d)


def test_unreadable_json_and_safetensors(artifact):
    d, _, _ = artifact
    nb = (d / FILES["neighbour"]).read_bytes()
    (d / FILES["neighbour"]).write_bytes(b"not a safetensors file")
    _rewrite_checksum(d, FILES["neighbour"])
    with pytest.raises(ArtifactError, match="cannot read safetensors"):
        load(d)
    (d / FILES["neighbour"]).write_bytes(nb)
    _rewrite_checksum(d, FILES["neighbour"])
    save_file({**load_file(str(d / FILES["neighbour"])), "backbone.stem.scale": torch.zeros(())},
              str(d / FILES["neighbour"]))
    _rewrite_checksum(d, FILES["neighbour"])
    with pytest.raises(ArtifactError, match="unexpected tensor 'backbone.stem.scale'"):
        load(d)
    gamma = next(k for k in load_file(str(d / FILES["neighbour"])) if k.endswith(".gamma"))
    save_file({k: v for k, v in load_file(str(d / FILES["neighbour"])).items()
               if k != gamma and not k.endswith(".scale")}, str(d / FILES["neighbour"]))  # fmt: skip
    _rewrite_checksum(d, FILES["neighbour"])
    with pytest.raises(ArtifactError,
                       match=rf"layer '{gamma[:-6]}' needs weight, bias and gamma, has \['bias', 'weight'\]"):
        load(d)
    (d / FILES["config"]).write_text("{not json")
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match="config.json"):
        load(d)


def test_the_image2d_network_travels_with_the_artifact(tmp_path):
    """inputs + the 2D network: read back equal; a missing checksum or a network that does not fit
    its record is refused, naming the file."""
    from insconv.image import ImageSegNet
    from insconv.image.scene_features import ImageFeatures, load_image_features

    torch.manual_seed(0)
    image = ImageSegNet(width=4, depth=2).eval()
    record = ImageFeatures(image, "abc123", fill_radius=1).record()
    d = tmp_path / "art"
    d.mkdir()
    write_artifact(d, tiny_model(), {}, {"mode": "ins_np", "up_rule": "restrict"},
                   inputs={"features": ["color"], "image2d": record}, image2d=image)  # fmt: skip
    features = load_image_features(d)
    assert features.tag == "abc123_fill1" and features.net.config == image.config
    assert all(torch.equal(v, image.state_dict()[k]) for k, v in features.net.state_dict().items())
    with pytest.raises(ArtifactError, match="an 'image2d' record goes with the 2D network"):
        write_artifact(tmp_path, tiny_model(), {}, {}, inputs={"features": ["color"]}, image2d=image)
    cfg = json.loads((d / FILES["config"]).read_text())
    cfg["inputs"]["image2d"]["network"]["width"] = 8
    (d / FILES["config"]).write_text(json.dumps(cfg))
    _rewrite_checksum(d, FILES["config"])
    with pytest.raises(ArtifactError, match=r"image2d_network.safetensors.*tensor 'down.0.0.0.weight' has shape"):
        load_image_features(d)
    fmt = json.loads((d / FILES["format"]).read_text())
    fmt["files"].pop(FILES["image2d"])
    (d / FILES["format"]).write_text(json.dumps(fmt))
    with pytest.raises(ArtifactError, match="no checksum for image2d_network.safetensors"):
        load_image_features(d)
