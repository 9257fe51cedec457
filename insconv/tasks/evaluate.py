"""Offline evaluation task: ``evaluate(cfg) -> dict``, behind eval.py.

Full-scene inference of a training checkpoint (read without Lightning, ``weights_only``) on
the scenes of a split: for the complete reconstruction (level 1.0) and optionally partial
reconstructions at ``cfg.levels``, per-voxel semantic mIoU / mAcc / per-class IoU, and
instance AP / AP@50 / AP@25 (ScanNet protocol) of the embedding + connectivity clustering the
online pipeline uses (:class:`insconv.online.clustering.InstanceClusterer`); on the partial
scenes also the uncertainty head's calibration against the labels its loss uses (AUROC,
positive rate, reliability bins, selection at the online theta). Writes ``metrics.json``,
``metrics.md`` and, with partial levels, ``reliability.png`` into the run directory and
returns the metrics dict.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from insconv.data.labels import SCANNET20_CLASSES, THING_CLASSES
from insconv.data.train.groups import GroupBuilder, Member
from insconv.json_io import write_json
from insconv.lit.checkpoint import read_network
from insconv.losses import InsConvLoss, uncertainty_targets
from insconv.metrics import InstanceAPEvaluator, SemanticMetrics
from insconv.metrics.calibration import UncertaintyCalibration, plot_reliability
from insconv.models import InsConvNet
from insconv.online.selection import DEFAULT_THETA
from insconv.sparse import SparseTensor
from insconv.tasks._hydra import output_dir, torch_device

log = logging.getLogger(__name__)


@torch.no_grad()
def predict_member(net: InsConvNet, member: Member, device: torch.device) -> dict[str, torch.Tensor]:
    """Network outputs on one voxelized scene (rows aligned with ``member``)."""
    grid = torch.from_numpy(member.grid.astype(np.int32))
    coords = torch.cat([torch.zeros(len(grid), 1, dtype=torch.int32), grid], 1).to(device)
    x = SparseTensor(coords, torch.from_numpy(member.feats).to(device), _checked=True)
    out = net(x)
    return {"coords": coords, "logits": out.logits, "embedding": out.embedding,
            "uncertainty": torch.sigmoid(out.uncertainty)}  # fmt: skip


class LevelEvaluator:
    """Semantic and instance metrics accumulated over the scenes of one completeness level."""

    def __init__(self, num_classes: int, clusterer: Any, min_region_size: int) -> None:
        self.semantic = SemanticMetrics(num_classes)
        self.instances = InstanceAPEvaluator(THING_CLASSES, min_region_size=min_region_size)
        self.clusterer = clusterer
        self.calibration = UncertaintyCalibration(thetas=(DEFAULT_THETA,))
        # the untrained reference: 1 - the partial prediction's top softmax probability
        self.confidence = UncertaintyCalibration(thetas=(DEFAULT_THETA,))
        self.scenes = 0
        self.voxels = 0

    def add(self, member: Member, pred: dict[str, torch.Tensor]) -> None:
        logits = pred["logits"].float().cpu()
        sem_t = torch.from_numpy(member.semantic)
        self.semantic.update(logits.argmax(1), sem_t)
        clusters = self.clusterer(pred["coords"].cpu(), torch.softmax(logits, 1), pred["embedding"].float().cpu())
        self.instances.add_clusters(member.semantic, member.instance, clusters)
        self.scenes += 1
        self.voxels += len(member)

    def add_uncertainty(self, member: Member, pred: dict[str, torch.Tensor], complete: dict[str, torch.Tensor],
                        threshold: float) -> None:  # fmt: skip
        """Score a partial member's uncertainty against the labels of its complete scene."""
        rows = torch.from_numpy(np.flatnonzero(member.corr >= 0)).to(pred["logits"].device)
        if rows.numel() == 0:
            return
        corr = torch.from_numpy(member.corr).to(rows.device)[rows]
        t = uncertainty_targets(pred["logits"][rows], pred["embedding"][rows], complete["logits"],
                                complete["embedding"], corr, threshold)  # fmt: skip
        self.calibration.add(pred["uncertainty"][rows].float().cpu(), t.target.cpu())
        top = torch.softmax(pred["logits"][rows].float(), dim=1).amax(dim=1)
        self.confidence.add((1.0 - top).clamp(0.0, 1.0).cpu(), t.target.cpu())

    def compute(self, class_names: list[str]) -> dict[str, Any]:
        s = self.semantic.compute()
        ap = self.instances.compute() if self.scenes else {"ap": float("nan"), "ap50": float("nan"),
                                                           "ap25": float("nan"), "per_class": {}}  # fmt: skip
        return {
            "scenes": self.scenes, "voxels": self.voxels,
            "miou": float(s["miou"]), "macc": float(s["macc"]), "oacc": float(s["oacc"]),
            "iou": {class_names[c]: float(v) for c, v in enumerate(s["iou"])},
            "acc": {class_names[c]: float(v) for c, v in enumerate(s["acc"])},
            "ap": float(ap["ap"]), "ap50": float(ap["ap50"]), "ap25": float(ap["ap25"]),
            "ap_per_class": {v["name"]: {"ap": v["ap"], "ap50": v["ap50"], "ap25": v["ap25"]}
                             for v in ap["per_class"].values()},
            "uncertainty": self.calibration.compute() if len(self.calibration) else None,
            "uncertainty_confidence_auroc": self.confidence.compute()["auroc"] if len(self.confidence) else None,
        }  # fmt: skip


def _pct(x: float | None) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def markdown_report(metrics: dict[str, Any]) -> str:
    """Tables: overall per level, per-class IoU / Acc and AP@50 at each level."""
    levels = metrics["levels"]
    lines = [f"# Evaluation: {metrics['checkpoint']}", "",
             f"Split `{metrics['split']}`, {metrics['scenes']} scenes, voxel size {metrics['voxel_size']} m.", "",
             "| level | scenes | voxels | mIoU | mAcc | OA | AP | AP@50 | AP@25 |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for tag, m in levels.items():
        lines.append(f"| {tag} | {m['scenes']} | {m['voxels']} | {_pct(m['miou'])} | {_pct(m['macc'])} | "
                     f"{_pct(m['oacc'])} | {_pct(m['ap'])} | {_pct(m['ap50'])} | {_pct(m['ap25'])} |")  # fmt: skip
    tags = list(levels)
    lines += ["", "Per class (IoU / Acc / AP@50, %; '-' = class absent):", "",
              "| class | " + " | ".join(f"IoU {t} | Acc {t} | AP@50 {t}" for t in tags) + " |",
              "|---|" + "---|---|---|" * len(tags)]  # fmt: skip
    for name in next(iter(levels.values()))["iou"]:
        cells = []
        for t in tags:
            m = levels[t]
            ap = m["ap_per_class"].get(name, {}).get("ap50")
            cells += [_pct(m["iou"][name]), _pct(m["acc"][name]), _pct(ap)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    unc = {t: m["uncertainty"] for t, m in levels.items() if m.get("uncertainty")}
    if unc:
        lines += ["", "Uncertainty head on the partial scenes (positive: the voxel's output still changes; "
                  "see reliability.png; AUROC of 1 - max softmax: the same labels scored by the semantic head's "
                  "own confidence, no uncertainty head):", "",
                  "| level | voxels | AUROC | AUROC of 1 - max softmax | positive rate | mean prob | ECE | theta | "
                  "selected | recall | precision |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for t, u in unc.items():
            conf = levels[t].get("uncertainty_confidence_auroc")
            for th, v in u["theta"].items():
                lines.append(f"| {t} | {u['voxels']} | {u['auroc']:.3f} | {'-' if conf is None else f'{conf:.3f}'} | "
                             f"{_pct(u['pos_rate'])} | {u['mean_prob']:.3f} | "
                             f"{u['ece']:.3f} | {th} | {_pct(v['selected'])} | {_pct(v['recall'])} | "
                             f"{_pct(v['precision'])} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Evaluate ``cfg.ckpt_path`` on ``cfg.split``; write metrics.json / metrics.md."""
    t0 = time.perf_counter()
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    device = torch_device(cfg.get("device"))
    net, record = read_network(cfg.ckpt_path)
    net = net.to(device)
    net_cfg, hp = record["config"], record["hyper_parameters"]
    dm = instantiate(cfg.data)
    if dm.in_channels != net_cfg["in_channels"]:
        raise ValueError(f"data.features give {dm.in_channels} channels but the checkpoint expects "
                         f"{net_cfg['in_channels']}")
    dm.prepare_data()
    train_names, val_names = dm.split_names()
    if cfg.split not in ("train", "val"):
        raise ValueError(f"split: must be train or val, got {cfg.split!r}")
    names = train_names if cfg.split == "train" else val_names
    if cfg.get("max_scenes"):
        names = names[: int(cfg.max_scenes)]
    if not names:
        raise ValueError(f"split {cfg.split!r} has no cached scenes in {dm.cache_dir}")
    builder: GroupBuilder = dm.val_builder
    clusterer = instantiate(cfg.clustering)
    num_classes = net_cfg["num_classes"]
    class_names = list(hp.get("class_names") or SCANNET20_CLASSES[:num_classes])
    levels = sorted({float(v) for v in (cfg.get("levels") or [])} - {1.0})
    threshold = float((hp.get("loss") or {}).get("uncertainty_threshold", InsConvLoss().uncertainty_threshold))
    evals: dict[float, LevelEvaluator] = {}
    for i, name in enumerate(names):
        src = dm.source(name)
        group = builder.build(src, np.random.default_rng([int(dm.seed), i]), levels=levels,
                              augment=False, crop=False)  # fmt: skip
        complete = predict_member(net, group.complete, device)
        for member in group.members:  # partial members carry the cached level they came from
            ev = evals.setdefault(member.level, LevelEvaluator(num_classes, clusterer, int(cfg.min_region_size)))
            pred = complete if member is group.complete else predict_member(net, member, device)
            ev.add(member, pred)
            if member is not group.complete:
                ev.add_uncertainty(member, pred, complete, threshold)
        log.info("[%d/%d] %s: %d voxels", i + 1, len(names), name, len(group.complete))
    per_level = {f"{lv:.3f}": ev.compute(class_names) for lv, ev in sorted(evals.items(), key=lambda kv: -kv[0])}
    metrics = {
        "checkpoint": str(cfg.ckpt_path), "split": cfg.split, "scenes": len(names),
        "voxel_size": builder.voxel_size, "levels": per_level, "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    out = output_dir(cfg)
    write_json(out / "metrics.json", metrics)
    (out / "metrics.md").write_text(markdown_report(metrics))
    unc = {f"level {t}": m["uncertainty"] for t, m in per_level.items() if m["uncertainty"]}
    if unc:
        plot_reliability(unc, out / "reliability.png")
    full = per_level["1.000"]
    log.info("mIoU %.1f  mAcc %.1f  AP@50 %.1f  AP@25 %.1f  -> %s", 100 * full["miou"], 100 * full["macc"],
             100 * full["ap50"], 100 * full["ap25"], out / "metrics.json")  # fmt: skip
    return metrics
