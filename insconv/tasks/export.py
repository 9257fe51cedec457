"""Export task: a trained InsConvNet -> a validated incremental-inference artifact.

``export(cfg)`` (behind ``python -m export`` / ``python export/export.py``, config
``conf/export.yaml``):

1. reads the network with :func:`insconv.lit.checkpoint.read_network`: a Lightning
   checkpoint or a plain state dict (``.pt`` / ``.pth`` / ``.safetensors``) with an optional
   model config, else the config its hyper-parameters or its keys and shapes give;
2. fits neighbour-propagation weights per SSC layer on calibration sequences
   (:func:`insconv.incremental.validate.calibrate`);
3. validates ``exact``, ``ins`` and ``ins_np`` against a full forward on every frame of the
   validation sequences and fails (:class:`ExportError`, nothing written) when ``exact``
   differs from full by more than ``export.exact_atol``;
4. writes the artifact into a temporary directory beside ``out_dir``, loads it back with
   :func:`insconv.incremental.load`, checks it reproduces the model, and renames it.

A network with the ``image2d`` input takes its 2D network along (``image2d``: by default the one
its checkpoint records): the reconstructed sequences compute the image features with it and the
artifact carries its weights and projection settings (:func:`insconv.image.scene_features.load_image_features`).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from insconv.data.train.groups import change_set_channels
from insconv.image.scene_features import ImageFeatures, load_image_features
from insconv.incremental.artifact import (
    DTYPES,
    load,
    write_artifact,
)
from insconv.incremental.layers import MODES, UP_RULES
from insconv.incremental.sequences import (
    Sequence,
    growth_sequence,
    reconstructed_sequence,
    room_features,
    room_scene,
    room_sequence,
)
from insconv.incremental.validate import calibrate, full_forward, run_sequence, summarise
from insconv.lit.checkpoint import CheckpointError, image_features, read_network
from insconv.models.segmentation import InsConvNet
from insconv.tasks._hydra import torch_device

log = logging.getLogger(__name__)
SOURCES = ("room", "reconstructed", "growth")


class ExportError(RuntimeError):
    """The export cannot produce a valid artifact (bad input or failed validation)."""


ONLINE_INPUTS = (("color",), ("color", "tsdf"), ("color", "image2d"), ("color", "tsdf", "image2d"))
"""The input feature lists an exported network can take online, told apart by their channels."""


# -- inputs -------------------------------------------------------------------------------------
def input_features(in_channels: int, image2d: ImageFeatures | None) -> tuple[str, ...]:
    """The online input features of a network with ``in_channels`` (with the 2D network ``image2d``
    for the ``image2d`` input); :class:`ExportError` when none fits."""
    for names in ONLINE_INPUTS:
        if change_set_channels(names) == in_channels:
            if ("image2d" in names) != (image2d is not None):
                break
            return names
    options = ", ".join(f"{list(n)} ({change_set_channels(n)})" for n in ONLINE_INPUTS)
    have = "with" if image2d is not None else "without"
    raise ExportError(f"the model has {in_channels} input channels; online inputs are {options}: none fits "
                      f"{have} a 2D network (image2d.checkpoint=<the 2D network of its data.image2d>)")  # fmt: skip


def image_features_for(spec: dict | None, recorded: dict | None) -> ImageFeatures | None:
    """The 2D network of the ``image2d`` input: ``spec`` (``checkpoint``, ``fill_radius``,
    ``frame_step``; unset fields from the record) or what the 3D checkpoint records (``recorded``,
    :meth:`ImageFeatures.record`); refuses a checkpoint that is not the recorded one."""
    spec, recorded = dict(spec or {}), dict(recorded or {})
    path = spec.get("checkpoint") or recorded.get("checkpoint")
    if not path:
        return None
    settings = {k: int(spec[k] if spec.get(k) is not None else recorded.get(k, d))
                for k, d in (("frame_step", 1), ("fill_radius", 0))}  # fmt: skip
    try:
        features = image_features(path, **settings)
    except CheckpointError as e:
        where = "image2d.checkpoint" if spec.get("checkpoint") else "the 2D network the 3D checkpoint records"
        raise ExportError(f"{where}: {e}") from e
    tag = recorded.get("checkpoint_tag")
    if tag is not None and features.checkpoint_tag != tag:
        raise ExportError(f"image2d.checkpoint {path} (tag {features.checkpoint_tag}) is not the 2D network the 3D "
                          f"network was trained with: {recorded.get('checkpoint')} (tag {tag})")  # fmt: skip
    return features


# -- sequences ----------------------------------------------------------------------------------
def make_sequences(spec: dict, in_channels: int, image2d: ImageFeatures | None = None) -> list[Sequence]:
    """Sequences of a calibration / validation spec: ``source`` (room | reconstructed |
    growth), ``sequences``, ``frames``, ``voxel_size``, ``seed`` (+ source extras); the
    reconstructed source computes the network's online input features (:func:`input_features`)."""
    source = spec.get("source", "room")
    if source not in SOURCES:
        raise ExportError(f"sequence source must be one of {SOURCES}, got {source!r}")
    n, frames, vs, seed = int(spec["sequences"]), int(spec["frames"]), float(spec["voxel_size"]), int(spec["seed"])
    if n < 1 or frames < 2:
        raise ExportError(f"need sequences >= 1 and frames >= 2, got {n}, {frames}")
    out = []
    for i in range(n):
        s = seed + i
        if source == "room":
            out.append(room_sequence(vs, frames, seed=s, channels=in_channels,
                                     yaw_step_deg=float(spec.get("yaw_step_deg", 5.0))))
        elif source == "growth":
            sc = room_scene(vs, s)
            feats = room_features(sc.colour, sc.normal, sc.centre, in_channels)
            out.append(growth_sequence(sc.coords, feats, frames, seed=s, name=f"growth(room {s})"))
        else:
            out.append(reconstructed_sequence(vs, frames, room_seed=s, room_type=spec.get("room_type", "living_room"),
                                              width=int(spec.get("width", 160)), height=int(spec.get("height", 120)),
                                              features=input_features(in_channels, image2d),
                                              frame_step=int(spec.get("frame_step", 2)), image2d=image2d))
    return out


# -- the task -------------------------------------------------------------------------------------
CONFIG_KEYS = ("ckpt", "model", "net_prefix", "out_dir", "overwrite", "device", "dtype", "seed", "threads", "export",
               "image2d")  # fmt: skip


def _plain(cfg: Any) -> dict:
    """The export's config keys as plain containers (only these are resolved, so a composed
    config works outside a Hydra run too)."""
    if isinstance(cfg, dict):
        return cfg
    out = {}
    for k in CONFIG_KEYS:
        v = cfg.get(k)
        out[k] = OmegaConf.to_container(v, resolve=True) if isinstance(v, DictConfig) else v
    return out


def _publish_permissions(d: Path) -> None:
    """``mkdtemp`` makes a private directory; give the artifact the usual umask permissions."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(d, 0o777 & ~mask)
    for f in d.iterdir():
        os.chmod(f, 0o666 & ~mask)


def _replace_dir(tmp: Path, out: Path, overwrite: bool) -> None:
    if out.exists():
        if not overwrite:
            raise ExportError(f"out_dir {out} exists; pass overwrite=true or another out_dir")
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        os.replace(out, old / out.name)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def export(cfg: Any) -> dict:
    """Run the export described by ``cfg`` (see ``conf/export.yaml``); returns a summary dict
    (``out_dir``, ``passed``, per-mode ``summary``). Raises :class:`ExportError`."""
    c = _plain(cfg)
    e = c.get("export") or {}
    if not c.get("ckpt"):
        raise ExportError("ckpt: give the checkpoint or state dict to export (ckpt=...)")
    out = Path(c["out_dir"]).resolve()
    if out.exists() and not c.get("overwrite", False):
        raise ExportError(f"out_dir {out} exists; pass overwrite=true or another out_dir")
    mode, up_rule = e.get("mode", "ins_np"), e.get("up_rule", "restrict")
    if mode not in MODES or up_rule not in UP_RULES:
        raise ExportError(f"export.mode must be in {MODES} and export.up_rule in {UP_RULES}, got {mode!r}, {up_rule!r}")
    dtype = DTYPES.get(str(c.get("dtype", "float32")))
    if dtype is None:
        raise ExportError(f"dtype must be one of {sorted(DTYPES)}, got {c.get('dtype')!r}")
    atol = float(e.get("exact_atol", 1e-4))
    if c.get("threads"):
        torch.set_num_threads(int(c["threads"]))
    torch.manual_seed(int(c.get("seed", 0)))
    t_start = time.perf_counter()

    try:
        model, source = read_network(c["ckpt"], c.get("model"), c.get("net_prefix", "net."))
    except CheckpointError as e:
        raise ExportError(f"ckpt: {e}") from e
    model = model.to(device=torch_device(c.get("device")), dtype=dtype).eval()
    cfg_model = source["config"]
    log.info("exporting %s (%s): %s", source["checkpoint"], source["kind"], cfg_model)
    image2d = image_features_for(c.get("image2d"), source["hyper_parameters"].get("image2d"))
    features = input_features(cfg_model["in_channels"], image2d)
    inputs = {"features": list(features), **({} if image2d is None else {"image2d": image2d.record()})}

    cal = dict(e.get("calibration") or {})
    val = dict(e.get("validation") or {})
    t0 = time.perf_counter()
    cal_seqs = make_sequences(cal, cfg_model["in_channels"], image2d)
    neighbour, cal_report = calibrate(
        model, cal_seqs, up_rule=up_rule, max_sites=int(cal.get("max_sites", 2000)), steps=int(cal.get("steps", 200)),
        lr=float(cal.get("lr", 0.05)), seed=int(c.get("seed", 0)), targets=cal.get("targets", "exact"),
        rounds=int(cal.get("rounds", 2)))
    cal_seconds = time.perf_counter() - t0
    log.info("calibrated neighbour propagation on %d sequence(s) in %.1fs", len(cal_seqs), cal_seconds)

    t0 = time.perf_counter()
    val_seqs = make_sequences(val, cfg_model["in_channels"], image2d)
    seq_reports, records = [], []
    for seq in val_seqs:
        rec = run_sequence(model, seq, ("exact", "ins", "ins_np"), neighbour, up_rule, val.get("refresh_every"))
        seq_reports.append({"name": seq.name, "frames": rec, "summary": summarise(rec)})
        records += rec
    summary = summarise(records)
    exact_err = summary["exact"]["max_abs_all"]
    worst = max(((r["modes"]["exact"]["all"]["max_abs"], s["name"], r["frame"])
                 for s in seq_reports for r in s["frames"]), default=(0.0, "", 0))
    passed = exact_err <= atol
    verdict = (f"exact mode max abs feature error {exact_err:.3g} (worst: {worst[1]} frame {worst[2]}) "
               f"{'<=' if passed else '>'} tolerance {atol:g} ({str(dtype).replace('torch.', '')})")
    report = {
        "meta": {"checkpoint": source["checkpoint"], "kind": source["kind"], "model": cfg_model, "inputs": inputs,
                 "dtype": str(dtype).replace("torch.", ""), "default_mode": mode, "up_rule": up_rule,
                 "exact_atol": atol, "calibration": cal, "validation": val,
                 "calibration_seconds": round(cal_seconds, 2),
                 "validation_seconds": round(time.perf_counter() - t0, 2), "threads": torch.get_num_threads()},
        "passed": passed, "verdict": verdict, "summary": summary, "calibration": cal_report,
        "sequences": seq_reports,
    }
    if not passed:
        raise ExportError(f"validation failed: {verdict}; no artifact written")

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        write_artifact(tmp, model, neighbour, {"mode": mode, "up_rule": up_rule}, report,
                       {**source, "exported_at": time.strftime("%Y-%m-%dT%H:%M:%S")}, inputs,
                       None if image2d is None else image2d.net)  # fmt: skip
        _check_round_trip(tmp, model, val_seqs[0], atol, image2d)
        _publish_permissions(tmp)
        _replace_dir(tmp, out, bool(c.get("overwrite", False)))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %s in %.1fs: %s", out, time.perf_counter() - t_start, verdict)
    return {"out_dir": str(out), "passed": passed, "verdict": verdict, "summary": summary}


def _check_round_trip(path: Path, model: InsConvNet, seq: Sequence, atol: float,
                      image2d: ImageFeatures | None) -> None:  # fmt: skip
    """The written artifact, loaded back, must reproduce the model's full forward and carry the 2D
    network's weights."""
    if image2d is not None:
        loaded = load_image_features(path)
        ref = image2d.net.state_dict()
        if loaded is None or any(not torch.equal(v.cpu(), ref[k].cpu()) for k, v in loaded.net.state_dict().items()):
            raise ExportError("artifact round trip: the 2D network read back differs from the exported one")
    net = load(path, next(model.parameters()).device, mode="exact")
    f0 = seq.frames[0]
    out = net.reset(f0.coords, f0.feats)
    ref = full_forward(model, f0.coords, f0.feats)
    err = float((out.features - ref["features"]).abs().max()) if out.features.numel() else 0.0
    if err > atol:
        raise ExportError(f"artifact round trip: loaded network differs from the model by {err:.3g}")
