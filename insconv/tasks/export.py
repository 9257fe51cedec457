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
from insconv.lit.checkpoint import CheckpointError, read_network
from insconv.models.segmentation import InsConvNet
from insconv.tasks._hydra import torch_device

log = logging.getLogger(__name__)
SOURCES = ("room", "reconstructed", "growth")


class ExportError(RuntimeError):
    """The export cannot produce a valid artifact (bad input or failed validation)."""


# -- sequences ----------------------------------------------------------------------------------
def _features_for(in_channels: int) -> tuple[str, ...]:
    if in_channels == 3:
        return ("color",)
    if in_channels == 4:
        return ("color", "tsdf")
    raise ExportError(f"source 'reconstructed' provides colour (3) or colour+tsdf (4) channels; "
                      f"the model has {in_channels} input channels (use source=room)")


def make_sequences(spec: dict, in_channels: int) -> list[Sequence]:
    """Sequences of a calibration / validation spec: ``source`` (room | reconstructed |
    growth), ``sequences``, ``frames``, ``voxel_size``, ``seed`` (+ source extras)."""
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
                                              features=_features_for(in_channels),
                                              frame_step=int(spec.get("frame_step", 2))))
    return out


# -- the task -------------------------------------------------------------------------------------
CONFIG_KEYS = ("ckpt", "model", "net_prefix", "out_dir", "overwrite", "device", "dtype", "seed", "threads", "export")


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

    cal = dict(e.get("calibration") or {})
    val = dict(e.get("validation") or {})
    t0 = time.perf_counter()
    cal_seqs = make_sequences(cal, cfg_model["in_channels"])
    neighbour, cal_report = calibrate(
        model, cal_seqs, up_rule=up_rule, max_sites=int(cal.get("max_sites", 2000)), steps=int(cal.get("steps", 200)),
        lr=float(cal.get("lr", 0.05)), seed=int(c.get("seed", 0)), targets=cal.get("targets", "exact"),
        rounds=int(cal.get("rounds", 2)))
    cal_seconds = time.perf_counter() - t0
    log.info("calibrated neighbour propagation on %d sequence(s) in %.1fs", len(cal_seqs), cal_seconds)

    t0 = time.perf_counter()
    val_seqs = make_sequences(val, cfg_model["in_channels"])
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
        "meta": {"checkpoint": source["checkpoint"], "kind": source["kind"], "model": cfg_model,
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
                       {**source, "exported_at": time.strftime("%Y-%m-%dT%H:%M:%S")})
        _check_round_trip(tmp, model, val_seqs[0], atol)
        _publish_permissions(tmp)
        _replace_dir(tmp, out, bool(c.get("overwrite", False)))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %s in %.1fs: %s", out, time.perf_counter() - t_start, verdict)
    return {"out_dir": str(out), "passed": passed, "verdict": verdict, "summary": summary}


def _check_round_trip(path: Path, model: InsConvNet, seq: Sequence, atol: float) -> None:
    """The written artifact, loaded back, must reproduce the model's full forward."""
    net = load(path, next(model.parameters()).device, mode="exact")
    f0 = seq.frames[0]
    out = net.reset(f0.coords, f0.feats)
    ref = full_forward(model, f0.coords, f0.feats)
    err = float((out.features - ref["features"]).abs().max()) if out.features.numel() else 0.0
    if err > atol:
        raise ExportError(f"artifact round trip: loaded network differs from the model by {err:.3g}")
