"""Read a trained network without Lightning or Hydra: the 3D network (:func:`read_network`) and the
2D one (:func:`read_image_network`).

Three kinds of file, all read with ``weights_only=True``: a training checkpoint of
:class:`insconv.lit.module.InsConvLitModule` (weights under ``state_dict["net.*"]``, the
constructor arguments, plain numbers, strings, lists and dicts, under ``hyper_parameters``), a
``torch.save``-d state dict of tensors, or a ``.safetensors`` state dict. The network's
arguments come from, by precedence: an explicit model config, the checkpoint's
``hyper_parameters``, the names and shapes of the state dict.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn

from insconv.image.network import IMAGE_NET_KEYS
from insconv.image.scene_features import ImageFeatures
from insconv.image.sparse_network import IMAGE_NETWORKS
from insconv.incremental.artifact import ArtifactError, check_model_config, check_state_dict
from insconv.models import NET_CONFIG_KEYS, InsConvNet

MODEL_TARGETS = ("insconv.models.InsConvNet", "insconv.models.segmentation.InsConvNet",
                 "insconv.lit.module.InsConvLitModule", "insconv.lit.InsConvLitModule")
"""The ``_target_`` values a model config may carry."""


class CheckpointError(ValueError):
    """A file that holds no readable InsConvNet (the message names the file and the cause)."""


def infer_model_config(state: dict[str, torch.Tensor]) -> dict[str, int] | None:
    """InsConvNet arguments from the keys and shapes of its state dict (None if not one)."""
    try:
        stem = state["backbone.stem.weight"]
        sem = state["heads.semantic.weight"]
        emb = state["heads.embedding.weight"]
    except KeyError:
        return None
    levels = 0
    prefix = "backbone.body"
    while any(k.startswith(prefix + ".pre_blocks.") for k in state):
        levels += 1
        prefix += ".inner"
    reps = len({m.group(1) for k in state if (m := re.match(r"backbone\.body\.pre_blocks\.(\d+)\.", k))})
    if stem.dim() != 3 or levels < 1 or reps < 1:
        return None
    return {"in_channels": int(stem.shape[1]), "m": int(stem.shape[2]), "levels": levels, "reps": reps,
            "num_classes": int(sem.shape[0]), "embed_dim": int(emb.shape[0])}


def _config_from(spec: Any, what: str) -> dict[str, Any]:
    if spec is None:
        return {}
    if not isinstance(spec, dict):
        raise CheckpointError(f"{what}: expected a mapping, got {type(spec).__name__}")
    target = spec.get("_target_")
    if target is not None and target not in MODEL_TARGETS:
        raise CheckpointError(f"{what}: _target_ {target!r} is not an InsConvNet (or its LightningModule)")
    return {k: spec[k] for k in NET_CONFIG_KEYS if k in spec and spec[k] is not None}


def _read_state(p: Path, net_prefix: str, map_location: str | torch.device) -> tuple[dict, dict, str]:
    """(state dict, hyper_parameters, kind) of a file."""
    if p.suffix == ".safetensors":
        try:
            return load_file(str(p), device=str(map_location)), {}, "safetensors state dict"
        except Exception as e:  # noqa: BLE001 - re-raised with the file name
            raise CheckpointError(f"{p}: cannot read safetensors ({e})") from e
    try:
        obj = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file name
        raise CheckpointError(f"{p}: cannot load with weights_only=True ({e})") from e
    if isinstance(obj, dict) and "state_dict" in obj:
        full = obj["state_dict"]
        state = {k[len(net_prefix):]: v for k, v in full.items() if k.startswith(net_prefix)}
        if not state:
            raise CheckpointError(f"{p}: no parameters under {net_prefix!r} (keys look like {list(full)[:3]}); "
                                  "is it a checkpoint of another model?")
        return state, dict(obj.get("hyper_parameters") or {}), "lightning checkpoint"
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj, {}, "state dict"
    raise CheckpointError(f"{p}: neither a Lightning checkpoint nor a state dict of tensors")


def read_network(
    path: str | Path,
    model_cfg: dict | None = None,
    net_prefix: str = "net.",
    map_location: str | torch.device = "cpu",
) -> tuple[InsConvNet, dict[str, Any]]:
    """The network of a file (eval mode) and its record: ``checkpoint`` (resolved path), ``kind``,
    ``config`` (the InsConvNet arguments used) and ``hyper_parameters`` (the checkpoint's, ``{}``
    for a state dict). Raises :class:`CheckpointError`."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    state, hparams, kind = _read_state(p, net_prefix, map_location)
    inferred = infer_model_config(state)
    if inferred is None:
        raise CheckpointError(f"{p}: not an InsConvNet state dict (no backbone.stem / heads weights); "
                              "is it a checkpoint of another model?")
    cfg = {**inferred, **_config_from(hparams, f"{p}: hyper_parameters"), **_config_from(model_cfg, "model")}
    try:
        cfg = check_model_config({k: int(v) for k, v in cfg.items()}, "model")
        net = InsConvNet(**cfg)
        check_state_dict(net, state, str(p))
    except (ArtifactError, ValueError) as e:
        raise CheckpointError(f"{e}; is it a checkpoint of another model?") from e
    net.load_state_dict(state)
    return net.eval(), {"checkpoint": str(p.resolve()), "kind": kind, "config": cfg, "hyper_parameters": hparams}


def infer_image_config(state: dict[str, torch.Tensor]) -> tuple[str, dict[str, int]] | None:
    """(kind, arguments) of a 2D network (:data:`insconv.image.sparse_network.IMAGE_NETWORKS`) from the
    keys and shapes of its state dict (None if not one)."""
    depth = len({m.group(1) for k in state if (m := re.match(r"down\.(\d+)\.", k))})
    if "down.0.0.0.weight" in state and "head.weight" in state:  # ImageSegNet: conv [out, in, 3, 3]
        first, classes = state["down.0.0.0.weight"], state["head.weight"].shape[0]
        kind, cin, width = "dense", first.shape[1], first.shape[0]
    elif "down.0.0.conv.weight" in state and "head.linear.weight" in state:  # SparsePixelNet: [8, in, out]
        first, classes = state["down.0.0.conv.weight"], state["head.linear.weight"].shape[0]
        kind, cin, width = "sparse", first.shape[1], first.shape[2]
    else:
        return None
    return kind, {"in_channels": int(cin), "num_classes": int(classes), "width": int(width), "depth": depth}


def read_image_network(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """The 2D network (dense or sparse) of a training checkpoint of
    :class:`insconv.lit.image_module.ImageSegLitModule` or of a state dict (eval mode), and its record
    (``checkpoint``, ``kind``, ``network``: dense | sparse, ``config``, ``sha1``: of the file).
    Raises :class:`CheckpointError`."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    state, hparams, kind = _read_state(p, "net.", map_location)
    inferred = infer_image_config(state)
    if inferred is None:
        raise CheckpointError(f"{p}: not a 2D network state dict (no down.0 / head weights); is it a checkpoint "
                              "of the 3D network? (train the 2D one with experiment=image2d)")  # fmt: skip
    network, cfg = inferred
    cfg = {**cfg, **{k: int(hparams[k]) for k in IMAGE_NET_KEYS if hparams.get(k) is not None}}
    net = IMAGE_NETWORKS[network](**cfg)
    try:
        net.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{p}: weights do not fit {type(net).__name__}{cfg} ({e})") from e
    digest = hashlib.sha1(p.read_bytes()).hexdigest()
    return net.eval(), {"checkpoint": str(p.resolve()), "kind": kind, "network": network, "config": cfg,
                        "sha1": digest}  # fmt: skip


def image_features(checkpoint: str | None, frame_step: int = 1, batch_size: int = 8, device: str = "cpu",
                   fill_radius: int = 0) -> ImageFeatures:  # fmt: skip
    """:class:`insconv.image.scene_features.ImageFeatures` of a 2D checkpoint (``data.image2d``), tagged by the
    first 12 hex digits of the file's SHA-1."""
    if not checkpoint:
        raise CheckpointError("data.image2d.checkpoint: not set; train the 2D network first (python train.py "
                              "experiment=image2d) and pass its best checkpoint")  # fmt: skip
    net, record = read_image_network(checkpoint)
    return ImageFeatures(net, record["sha1"][:12], frame_step=frame_step, batch_size=batch_size, device=device,
                         fill_radius=fill_radius, checkpoint=record["checkpoint"])  # fmt: skip
