"""Exported incremental-network artifact: write and load (no Lightning, no Hydra).

An artifact is a directory::

    format.json                        format name, version, sha256 of every other file
    config.json                        model config (InsConvNet arguments), incremental
                                       defaults (mode, up_rule), dtype, provenance
    weights.safetensors                InsConvNet state dict (BatchNorm running stats included)
    neighbour_propagation.safetensors  per SSC layer: <layer>.weight [C_in], .bias [], .gamma []
    image2d_network.safetensors        (with the ``image2d`` input) the 2D network's state dict
    validation.json / .md / _error.png the export's validation report

``config.json`` also records the network's input (``inputs``: feature names and, with the
``image2d`` input, the 2D network's config and projection settings), read by :func:`read_inputs`.

:func:`load` checks every part and raises :class:`ArtifactError` (a ``ValueError``) naming
the file and the problem: missing file, unknown format or version, checksum mismatch, config
fields, weights that do not fit the config, neighbour weights for unknown layers or with
wrong shapes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from insconv import __version__
from insconv.incremental.neighbour import NeighbourWeights
from insconv.incremental.network import IncrementalNet
from insconv.incremental.validate import write_report
from insconv.models.segmentation import NET_CONFIG_KEYS, InsConvNet

FORMAT_NAME = "insconv-incremental"
FORMAT_VERSION = 1
FILES = {
    "format": "format.json",
    "config": "config.json",
    "weights": "weights.safetensors",
    "neighbour": "neighbour_propagation.safetensors",
    "image2d": "image2d_network.safetensors",
    "report_json": "validation.json",
    "report_md": "validation.md",
    "plot": "validation_error.png",
}
DTYPES = {"float32": torch.float32, "float64": torch.float64}


class ArtifactError(ValueError):
    """A bad or incompatible artifact."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_positive_ints(cfg: object, keys: Sequence[str], where: str, what: str) -> dict[str, int]:
    """``cfg``'s fields ``keys`` (exactly those) as positive ints; ``ArtifactError`` naming ``where``
    and ``what`` otherwise."""
    if not isinstance(cfg, dict):
        raise ArtifactError(f"{where}: {what} config must be a mapping, got {type(cfg).__name__}")
    missing = [k for k in keys if k not in cfg]
    extra = [k for k in cfg if k not in keys]
    if missing or extra:
        raise ArtifactError(f"{where}: {what} config fields missing {missing}, unknown {extra}")
    out = {}
    for k in keys:
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ArtifactError(f"{where}: {what} field {k!r} must be a positive int, got {v!r}")
        out[k] = v
    return out


def check_model_config(cfg: object, where: str) -> dict[str, int]:
    """The InsConvNet arguments of ``cfg`` as ints (``ArtifactError`` on missing / extra / bad
    fields)."""
    return check_positive_ints(cfg, NET_CONFIG_KEYS, where, "model")


def check_state_dict(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Raise ``ArtifactError`` unless ``state`` has exactly the model's keys and shapes
    (``model.config``: its constructor arguments, named in the message)."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ArtifactError(
            f"{where}: weights do not fit the model config {model.config}: "
            f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    for k, v in expected.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ArtifactError(f"{where}: tensor {k!r} has shape {list(state[k].shape)}, the model config "
                                f"{model.config} needs {list(v.shape)}")


def neighbour_tensors(weights: dict[str, NeighbourWeights]) -> dict[str, torch.Tensor]:
    out = {}
    for name, w in weights.items():
        out[f"{name}.weight"] = w.weight.detach().cpu().contiguous()
        out[f"{name}.bias"] = w.bias.detach().cpu().reshape(()).contiguous()
        out[f"{name}.gamma"] = w.gamma.detach().cpu().reshape(()).contiguous()
    return out


def parse_neighbour(tensors: dict[str, torch.Tensor], net: IncrementalNet, where: str) -> dict[str, NeighbourWeights]:
    layers: dict[str, dict[str, torch.Tensor]] = {}
    for key, t in tensors.items():
        name, _, part = key.rpartition(".")
        if part not in ("weight", "bias", "gamma") or not name:
            raise ArtifactError(f"{where}: unexpected tensor {key!r}")
        layers.setdefault(name, {})[part] = t
    out = {}
    for name, parts in layers.items():
        op = net.ssc_layers.get(name)
        if op is None:
            raise ArtifactError(f"{where}: neighbour weights for {name!r}, which is no SSC layer of the model")
        if set(parts) != {"weight", "bias", "gamma"}:
            raise ArtifactError(f"{where}: layer {name!r} needs weight, bias and gamma, has {sorted(parts)}")
        if (tuple(parts["weight"].shape) != (op.in_channels,) or parts["bias"].numel() != 1
                or parts["gamma"].numel() != 1):
            raise ArtifactError(f"{where}: layer {name!r}: weight {list(parts['weight'].shape)} (needs "
                                f"[{op.in_channels}]), bias / gamma must be scalars")
        out[name] = NeighbourWeights(parts["weight"], parts["bias"].reshape(()), parts["gamma"].reshape(()))
    return out


def _state_of(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def write_artifact(directory: str | Path, model: InsConvNet, neighbour: dict[str, NeighbourWeights],
                   incremental: dict, report: dict | None = None, source: dict | None = None,
                   inputs: dict | None = None, image2d: torch.nn.Module | None = None) -> Path:  # fmt: skip
    """Write an artifact into the existing empty ``directory`` (callers write into a temporary
    directory and rename it, see :func:`insconv.tasks.export.export`).

    inputs: the input record (plain JSON values): ``features`` (names) and, with the 2D network
    ``image2d`` (its weights are written too), ``image2d`` (its config and projection settings).
    """
    d = Path(directory)
    dtype = next(model.parameters()).dtype
    dname = {v: k for k, v in DTYPES.items()}.get(dtype)
    if dname is None:
        raise ArtifactError(f"unsupported model dtype {dtype}")
    inputs = dict(inputs or {})
    if ("image2d" in inputs) != (image2d is not None):
        raise ArtifactError("inputs: an 'image2d' record goes with the 2D network's weights (image2d), and back")
    config = {"model": check_model_config(dict(model.config), "model"), "incremental": dict(incremental),
              "dtype": dname, "source": dict(source or {}), "inputs": inputs}
    if image2d is not None:
        save_file(_state_of(image2d), str(d / FILES["image2d"]), metadata={"format": FORMAT_NAME})
    (d / FILES["config"]).write_text(json.dumps(config, indent=2, sort_keys=True))
    save_file(_state_of(model), str(d / FILES["weights"]), metadata={"format": FORMAT_NAME})
    save_file(neighbour_tensors(neighbour), str(d / FILES["neighbour"]), metadata={"format": FORMAT_NAME})
    if report is not None:
        write_report(report, d, FILES)
    files = {n: _sha256(d / n) for n in sorted(p.name for p in d.iterdir() if p.is_file())}
    (d / FILES["format"]).write_text(json.dumps(
        {"format": FORMAT_NAME, "version": FORMAT_VERSION, "insconv_version": __version__, "files": files},
        indent=2, sort_keys=True))
    return d


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path}: cannot read JSON ({e})") from e
    if not isinstance(data, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    return data


def read_artifact(path: str | Path) -> tuple[dict, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Check an artifact directory; returns ``(config, weights, neighbour tensors)``."""
    d = Path(path)
    config = read_config(d)
    try:
        weights = load_file(str(d / FILES["weights"]))
        neighbour = load_file(str(d / FILES["neighbour"]))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types
        raise ArtifactError(f"{d}: cannot read safetensors ({e})") from e
    return config, weights, neighbour


def read_config(path: str | Path) -> dict:
    """The ``config.json`` of an artifact directory, after checking its format and every file's checksum."""
    d = Path(path)
    if not d.is_dir():
        raise ArtifactError(f"{d}: artifact directory not found")
    fmt_path = d / FILES["format"]
    if not fmt_path.is_file():
        raise ArtifactError(f"{d}: missing {FILES['format']} (not an insconv incremental artifact)")
    fmt = _read_json(fmt_path)
    if fmt.get("format") != FORMAT_NAME:
        raise ArtifactError(f"{fmt_path}: format {fmt.get('format')!r}, expected {FORMAT_NAME!r}")
    if fmt.get("version") != FORMAT_VERSION:
        raise ArtifactError(f"{fmt_path}: artifact format version {fmt.get('version')!r}; this insconv reads "
                            f"version {FORMAT_VERSION} (re-export the checkpoint)")
    sums = fmt.get("files")
    if not isinstance(sums, dict):
        raise ArtifactError(f"{fmt_path}: field 'files' (checksums) missing")
    for key in ("config", "weights", "neighbour"):
        if FILES[key] not in sums:
            raise ArtifactError(f"{fmt_path}: no checksum for required file {FILES[key]}")
    for name, digest in sums.items():
        p = d / name
        if not p.is_file():
            raise ArtifactError(f"{d}: missing file {name}")
        if _sha256(p) != digest:
            raise ArtifactError(f"{p}: checksum mismatch (file modified or truncated)")
    config = _read_json(d / FILES["config"])
    for key in ("model", "incremental", "dtype"):
        if key not in config:
            raise ArtifactError(f"{d / FILES['config']}: field {key!r} missing")
    if "image2d" in (config.get("inputs") or {}) and FILES["image2d"] not in sums:
        raise ArtifactError(f"{fmt_path}: no checksum for {FILES['image2d']} (config.json has an image2d network)")
    return config


def read_inputs(path: str | Path) -> tuple[dict, dict[str, torch.Tensor] | None]:
    """The input record of an artifact (checksums checked; ``{}`` for an artifact without one)
    and the 2D network's state dict (None without the ``image2d`` input)."""
    d = Path(path)
    inputs = read_config(d).get("inputs", {})
    if not isinstance(inputs, dict):
        raise ArtifactError(f"{d / FILES['config']}: field 'inputs' must be a mapping")
    if "image2d" not in inputs:
        return inputs, None
    try:
        return inputs, load_file(str(d / FILES["image2d"]))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types
        raise ArtifactError(f"{d / FILES['image2d']}: cannot read safetensors ({e})") from e


def load(path: str | Path, device: str | torch.device = "cpu", mode: str | None = None) -> IncrementalNet:
    """The ready :class:`IncrementalNet` of an exported artifact on ``device``.

    mode: overrides the artifact's default mode (``exact`` | ``ins`` | ``ins_np``).
    """
    d = Path(path)
    config, weights, neighbour = read_artifact(d)
    cfg_path = d / FILES["config"]
    model_cfg = check_model_config(config["model"], str(cfg_path))
    inc = config["incremental"]
    if not isinstance(inc, dict):
        raise ArtifactError(f"{cfg_path}: field 'incremental' must be a mapping")
    dtype = DTYPES.get(config["dtype"])
    if dtype is None:
        raise ArtifactError(f"{cfg_path}: dtype {config['dtype']!r} not one of {sorted(DTYPES)}")
    model = InsConvNet(**model_cfg)
    check_state_dict(model, weights, str(d / FILES["weights"]))
    model.load_state_dict(weights)
    model = model.to(device=torch.device(device), dtype=dtype).eval()
    try:
        net = IncrementalNet(model, mode=mode or inc.get("mode", "ins_np"), up_rule=inc.get("up_rule", "restrict"))
    except ValueError as e:
        raise ArtifactError(f"{cfg_path}: {e}") from e
    net.set_neighbour_weights(parse_neighbour(neighbour, net, str(d / FILES["neighbour"])))
    return net
