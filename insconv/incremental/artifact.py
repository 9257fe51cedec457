"""Exported incremental-network artifact: write and load (no Lightning, no Hydra).

An artifact is a directory::

    format.json                        format name, version, sha256 of every other file
    config.json                        model config (InsConvNet arguments), incremental
                                       defaults (mode, up_rule), dtype, provenance
    weights.safetensors                InsConvNet state dict (BatchNorm running stats included)
    neighbour_propagation.safetensors  per SSC layer: <layer>.weight [C_in], .bias [], .gamma []
    validation.json / .md / _error.png the export's validation report

:func:`load` checks every part and raises :class:`ArtifactError` (a ``ValueError``) naming
the file and the problem: missing file, unknown format or version, checksum mismatch, config
fields, weights that do not fit the config, neighbour weights for unknown layers or with
wrong shapes.
"""

from __future__ import annotations

import hashlib
import json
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


def check_model_config(cfg: object, where: str) -> dict[str, int]:
    """The InsConvNet arguments of ``cfg`` as ints (``ArtifactError`` on missing / extra / bad
    fields)."""
    if not isinstance(cfg, dict):
        raise ArtifactError(f"{where}: model config must be a mapping, got {type(cfg).__name__}")
    missing = [k for k in NET_CONFIG_KEYS if k not in cfg]
    extra = [k for k in cfg if k not in NET_CONFIG_KEYS]
    if missing or extra:
        raise ArtifactError(f"{where}: model config fields missing {missing}, unknown {extra}")
    out = {}
    for k in NET_CONFIG_KEYS:
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ArtifactError(f"{where}: model field {k!r} must be a positive int, got {v!r}")
        out[k] = v
    return out


def check_state_dict(model: InsConvNet, state: dict[str, torch.Tensor], where: str) -> None:
    """Raise ``ArtifactError`` unless ``state`` has exactly the model's keys and shapes."""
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


def write_artifact(directory: str | Path, model: InsConvNet, neighbour: dict[str, NeighbourWeights],
                   incremental: dict, report: dict | None = None, source: dict | None = None) -> Path:
    """Write an artifact into the existing empty ``directory`` (callers write into a temporary
    directory and rename it, see :func:`insconv.tasks.export.export`)."""
    d = Path(directory)
    dtype = next(model.parameters()).dtype
    dname = {v: k for k, v in DTYPES.items()}.get(dtype)
    if dname is None:
        raise ArtifactError(f"unsupported model dtype {dtype}")
    config = {"model": check_model_config(dict(model.config), "model"), "incremental": dict(incremental),
              "dtype": dname, "source": dict(source or {})}
    (d / FILES["config"]).write_text(json.dumps(config, indent=2, sort_keys=True))
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(d / FILES["weights"]),
              metadata={"format": FORMAT_NAME})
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
    for field in ("model", "incremental", "dtype"):
        if field not in config:
            raise ArtifactError(f"{d / FILES['config']}: field {field!r} missing")
    try:
        weights = load_file(str(d / FILES["weights"]))
        neighbour = load_file(str(d / FILES["neighbour"]))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types
        raise ArtifactError(f"{d}: cannot read safetensors ({e})") from e
    return config, weights, neighbour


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
