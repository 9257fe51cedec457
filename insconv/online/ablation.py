"""The paper's ablations (Tables 4-7) over one or more trained model sets (training seeds),
written to ``docs/RESULTS.md``.

- Table 4 (effect of INS-Conv): ``frustum`` (standard sparse conv on the frustum's voxels),
  ``ins``, ``ins_np`` and ``exact`` (= full propagation), all without uncertainty selection;
  our extra rows: the ``full`` per-frame baseline and ``blocks`` re-inference.
- Table 5 (approximation error): per-frame MSE of the last-layer features against a full
  forward of the current scene, averaged over frames, for ``ins`` and ``ins_np``; at the
  updated sites (the sites INS-Conv computes) and over all voxels.
- Table 6 (temporal consistency loss): ``ins_np+unc`` with a model trained with and one
  trained without the consistency term (the same training seed).
- Table 7 (uncertainty-guided selection): ``ins_np`` vs ``ins_np+unc``: accuracy, network
  time per frame on this machine's device, input points per frame.
- The paper's claims, each as a difference paired by training seed with a verdict.
- Beyond the paper: ``ins_np+unc`` as configured (``conf/online``, what ``eval.py`` runs by
  default) against the paper's update and fusion.

Every incremental row runs with the paper's input selection (no context ring, every UNet level
every frame) and, where the configuration differs, once more with the configured selection
("ours"); all rows except the online-defaults one fuse instances by the paper's rule. Cells are
mean +- std over the model sets. Plus a plot of mIoU / AP50 against frames integrated and
stage-timing bars, both pooled over the model sets.
"""

from __future__ import annotations

import logging
import platform
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from insconv.json_io import write_json
from insconv.online.instance_fusion import PAPER_FUSION
from insconv.online.pipeline import OnlinePipeline
from insconv.online.records import timing_summary
from insconv.online.report import (
    TIMING_HEADERS,
    Spread,
    md_table,
    plot_curves,
    plot_timing_bars,
    timing_rows,
)
from insconv.online.runner import MethodRun, RunSettings, SceneSource, SequenceInput, parse_method, run_methods

log = logging.getLogger(__name__)

TABLE4 = ("frustum", "ins", "ins_np", "exact")
EXTRA4 = ("full", "blocks")
TABLE5 = ("ins", "ins_np")
SELECTABLE = ("ins", "ins_np", "ins_np+unc")  # the rows whose input selection can differ from the paper's
NO_CONSISTENCY = "ins_np+unc (w/o consist.)"
DEFAULTS = "ins_np+unc (online defaults)"
SELECTION_NAMES = {"paper": "the paper's", "ours": "our"}
PAPER_SELECTION = {"context_radius": 0, "coarse_from": None}
"""Pipeline overrides of the paper's input selection: no context ring, every level every frame."""
Z = 2.0
"""Standard errors of the mean a paired difference must clear to count as an effect."""
TOLERANCE = 1.0
"""Points of mIoU within which two methods count as equally accurate (the 'close to' claims)."""

PipelineFactory = Callable[..., OnlinePipeline]  # (method, uncertainty, fusion=..., **config overrides)


def ours(label: str) -> str:
    """The label of a row run with the configured input selection."""
    return f"{label} (our selection)"


def selected(label: str, selection: str) -> str:
    """The row of ``label`` under ``selection`` (``paper`` / ``ours``); rows whose input
    selection cannot differ (frustum, exact, full, blocks) have one row."""
    return ours(label) if selection == "ours" and label in (*SELECTABLE, NO_CONSISTENCY) else label


@dataclass
class ModelSet:
    """The networks of one training seed: the main model's pipeline factory
    ``(method, uncertainty, **overrides)`` and, for Table 6, the model trained without the
    consistency loss (or None)."""

    main: PipelineFactory
    no_consistency: PipelineFactory | None = None
    seed: int | None = None


@dataclass
class AblationSpec:
    """What to run.

    models: one :class:`ModelSet` per training seed (the tables give mean +- std over them).
    sequences: the evaluation sequences (synthetic val set). settings: run settings. out_dir:
    json + per-set summaries. results_md: the markdown written. setup: lines describing data,
    models and command for the header. device: where the networks run (for the Table 7
    header). our_selection: the configured input selection in words when it differs from the
    paper's (its rows run too), or None.
    """

    models: Sequence[ModelSet]
    sequences: Sequence[SequenceInput | SceneSource]
    settings: RunSettings
    out_dir: Path
    results_md: Path
    setup: list[str] = field(default_factory=list)
    device: str = "cpu"
    our_selection: str | None = None


def factories(models: ModelSet, our_selection: bool) -> dict[str, Callable[[], OnlinePipeline]]:
    """Every pipeline of one model set: the paper's selection (:data:`PAPER_SELECTION`), with
    :func:`ours` rows under the configured selection when ``our_selection``; the paper's
    instance fusion (``PAPER_FUSION``) except the :data:`DEFAULTS` row (the configured
    pipeline); the Table 5 methods measure drift every frame (outside the timed stages)."""
    out: dict[str, Callable[[], OnlinePipeline]] = {}

    def add(label: str, make: PipelineFactory, selection: Mapping[str, Any]) -> None:
        base = label.split(" ")[0]
        method, unc = parse_method(base)
        extra = {"drift_every": 1} if base in TABLE5 else {}
        out[label] = partial(make, method, unc, fusion=PAPER_FUSION, **selection, **extra)

    for label in (*TABLE4, *EXTRA4, "ins_np+unc"):
        add(label, models.main, PAPER_SELECTION)
    if our_selection:
        for label in SELECTABLE:
            add(ours(label), models.main, {})
    out[DEFAULTS] = partial(models.main, "ins_np", True)
    if models.no_consistency is not None:
        add(NO_CONSISTENCY, models.no_consistency, PAPER_SELECTION)
        if our_selection:
            add(ours(NO_CONSISTENCY), models.no_consistency, {})
    return out


def drift_means(run: MethodRun) -> dict[str, float] | None:
    """Mean per-frame error of ``run`` against a full forward (1e-3): ``network`` (the
    incremental network's own estimate at every site, the paper's number), ``updated`` (the
    frame's updated sites), ``stored`` (the pipeline's stored outputs), ``kl`` (stored), and
    ``frames``; None without measurements."""
    per = run.drift()  # drift_every = 1: one measurement per frame
    if not per:
        return None
    return {
        "network": 1e3 * float(np.mean([d["network"]["mse"] for d in per])),
        "updated": 1e3 * float(np.mean([d["updated"]["mse"] for d in per])),
        "stored": 1e3 * float(np.mean([d["all"]["mse"] for d in per])),
        "kl": 1e3 * float(np.mean([d["all"]["kl"] for d in per])),
        "frames": len(per),
    }  # fmt: skip


def verdict(diff: Spread, claim: str, tolerance: float = TOLERANCE, paper: float | None = None) -> str:
    """Whether paired differences ``diff`` (one per model set) support a claim.

    claim: ``"up"`` / ``"down"`` (the difference is positive / negative), ``"close"`` (within
    +-tolerance) or ``"no loss"`` (not below -tolerance). An effect counts when the mean is
    :data:`Z` standard errors away from the bound; "not resolved" when the spread covers both.
    ``paper``: the paper's effect; an up / down effect under half its size is "weaker than the
    paper's".
    """
    if diff.sem is None:
        return "-" if not diff.values else "one model set: no verdict"
    lo, hi = diff.mean - Z * diff.sem, diff.mean + Z * diff.sem
    if claim == "up":
        ok, bad = lo > 0, hi <= 0
    elif claim == "down":
        ok, bad = hi < 0, lo >= 0
    elif claim == "close":
        ok, bad = -tolerance <= lo and hi <= tolerance, hi < -tolerance or lo > tolerance
    elif claim == "no loss":
        ok, bad = lo >= -tolerance, hi < -tolerance
    else:
        raise ValueError(f"unknown claim kind {claim!r}")
    if ok and paper is not None and abs(diff.mean) < abs(paper) / 2:
        return "weaker than the paper's"
    return "supported" if ok else "contradicted" if bad else "not resolved (seed spread)"


class _Sets:
    """The runs of every model set: ``[{label: MethodRun}]`` in model-set order."""

    def __init__(self, per_set: Sequence[Mapping[str, MethodRun]]):
        self.per_set = per_set

    def has(self, label: str) -> bool:
        return all(label in runs for runs in self.per_set)

    def metric(self, label: str, key: str) -> Spread:
        return Spread.of(runs[label].metrics.get(key) for runs in self.per_set)

    def timing(self, label: str, key: str) -> Spread:
        return Spread.of(runs[label].timing.get(key) for runs in self.per_set)

    def drift(self, label: str, key: str) -> Spread:
        return Spread.of((drift_means(runs[label]) or {}).get(key) for runs in self.per_set)

    def paired(self, values: Callable[[Mapping[str, MethodRun]], float | None]) -> Spread:
        return Spread.of(values(runs) for runs in self.per_set)

    def pooled(self, label: str) -> MethodRun:
        """One run holding every model set's sequences (curves and timings over all of them)."""
        results = [r for runs in self.per_set for r in runs[label].results]
        return MethodRun(label, results, {}, timing_summary([rec for r in results for rec in r.records]), 0)


def _diff(a: str, b: str, key: str) -> Callable[[Mapping[str, MethodRun]], float | None]:
    """``runs -> runs[a].metrics[key] - runs[b].metrics[key]`` (None where either is)."""

    def get(runs: Mapping[str, MethodRun]) -> float | None:
        x, y = runs[a].metrics.get(key), runs[b].metrics.get(key)
        return None if x is None or y is None else float(x) - float(y)

    return get


def _ratio_minus_one(a: str, b: str, value: Callable[[MethodRun], float | None]) -> Callable[..., float | None]:
    def get(runs: Mapping[str, MethodRun]) -> float | None:
        x, y = value(runs[a]), value(runs[b])
        return None if x is None or not y else float(x) / float(y) - 1.0

    return get


def _drift_network(run: MethodRun) -> float | None:
    return (drift_means(run) or {}).get("network")


def _points(run: MethodRun) -> float | None:
    return run.timing.get("points")


def claims_rows(sets: _Sets, selections: Sequence[str]) -> list[list[Any]]:
    """``[claim, paper, measured (per selection), verdict (per selection)...]``: the paper's
    claims as differences paired by model set, for the paper's selection and, when given, ours."""

    specs = [  # (claim, the paper's figures, its effect, paired values, kind, scale)
        ("INS-Conv beats frustum-only inference: mIoU difference ins - frustum", "+14.1 (58.0 -> 72.1)", 14.1,
         lambda s: _diff(selected("ins", s), "frustum", "miou"), "up", 1.0),
        ("... and AP50 difference ins - frustum", "+30.4 (30.5 -> 60.9)", 30.4,
         lambda s: _diff(selected("ins", s), "frustum", "ap50"), "up", 1.0),
        ("neighbour propagation lowers the last-layer MSE: relative change ins_np / ins - 1 (%)", "-46 (9.3 -> 5.0)",
         -46.0, lambda s: _ratio_minus_one(selected("ins_np", s), selected("ins", s), _drift_network), "down", 100.0),
        ("INS-Conv + NP is as accurate as full propagation: mIoU difference ins_np - exact", "0.0 (72.2 / 72.2)",
         None, lambda s: _diff(selected("ins_np", s), "exact", "miou"), "close", 1.0),
        ("the consistency loss raises AP50: difference ours - w/o consist.", "+1.6 (59.6 -> 61.2)", 1.6,
         lambda s: _diff(selected("ins_np+unc", s), selected(NO_CONSISTENCY, s), "ap50"), "up", 1.0),
        ("uncertainty selection cuts the points per frame: relative change (%)", "-66 (19990 -> 6820)", -66.0,
         lambda s: _ratio_minus_one(selected("ins_np+unc", s), selected("ins_np", s), _points), "down", 100.0),
        ("... at no accuracy loss: mIoU difference ins_np+unc - ins_np", "+0.2 (72.2 -> 72.4)", None,
         lambda s: _diff(selected("ins_np+unc", s), selected("ins_np", s), "miou"), "no loss", 1.0),
    ]  # fmt: skip
    rows = []
    for text, paper, effect, get, claim, scale in specs:
        row: list[Any] = [text, paper]
        for s in selections:
            try:
                d = sets.paired(get(s))
            except KeyError:  # a row that was not run (no Table 6 model)
                row += ["-", "not run"]
                continue
            d = Spread(tuple(scale * v for v in d.values))
            row += [d, verdict(d, claim, paper=effect)]
        rows.append(row)
    return rows


def run_ablation(spec: AblationSpec) -> dict[str, Any]:
    """Run every ablation for every model set, write ``spec.results_md`` and
    ``spec.out_dir/ablation.json`` (per-set run summaries, the tables' values)."""
    if not spec.models:
        raise ValueError("ablation: no model set given")
    selections = ["paper", *(["ours"] if spec.our_selection else [])]
    per_set = []
    for i, models in enumerate(spec.models):
        log.info("ablation: model set %d / %d (seed %s)", i + 1, len(spec.models), models.seed)
        per_set.append(run_methods(factories(models, spec.our_selection is not None), spec.sequences, spec.settings))
    sets = _Sets(per_set)
    nocons = sets.has(NO_CONSISTENCY)

    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md_path = Path(spec.results_md)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = md_path.parent / "figures"
    labels = [label for label in per_set[0] if label not in (NO_CONSISTENCY, ours(NO_CONSISTENCY))]
    pooled = {label: sets.pooled(label) for label in per_set[0]}
    curve_png = plot_curves({k: r.curve() for k, r in pooled.items()}, ["miou", "ap50"], fig_dir / "online_curves.png",
                            f"accuracy vs frames integrated ({len(per_set)} model set(s) pooled)")  # fmt: skip
    timing_png = plot_timing_bars({k: pooled[k].timing for k in labels}, fig_dir / "online_timing.png",
                                  "stage time per frame")

    def acc(label: str) -> list[Spread]:
        return [sets.metric(label, k) for k in ("miou", "ap50", "ap", "ap25")]

    seeds = [m.seed for m in spec.models]
    md = ["# Results: online ablations (paper Tables 4-7 analogues)\n"]
    md += [f"- {s}" for s in spec.setup]
    md.append(f"- model sets: {len(per_set)} (training seeds {', '.join(str(s) for s in seeds)}); every cell is "
              "the mean +- sample std over them, the claims pair the runs by seed")
    md.append(f"- input selection: paper = no context ring, every UNet level every frame; "
              f"ours = {spec.our_selection or 'the same (the configuration selects as the paper does)'}")
    md.append(f"- machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
              f"{torch.get_num_threads()} CPU threads\n")  # fmt: skip
    md.append("Regenerate with the command above; every number below comes from that run. Within a model set "
              "all methods ran in one process, interleaved frame by frame (each method processes frame i "
              "before any processes frame i+1), so machine load affects their timings alike.\n")

    md.append("## Table 4: effect of INS-Conv\n")
    names4 = {"frustum": "w/o INS-Conv (frustum)", "ins": "INS-Conv, w/o neighbor prop. (ins)",
              "ins_np": "INS-Conv + neighbor prop. (ins_np)", "exact": "full propagation (exact)",
              "full": "full forward every frame (full)", "blocks": "block re-inference (blocks)"}  # fmt: skip
    rows4 = []
    for k in (*TABLE4, *EXTRA4):
        for s in selections if k in SELECTABLE else ["paper"]:
            rows4.append([names4[k], s if k in SELECTABLE else "-", *acc(selected(k, s))])
    md.append(md_table(["method", "selection", "mIoU", "AP50", "AP", "AP25"], rows4))
    md.append("\nThe paper's rows are frustum, ins, ins_np and exact; `full` and `blocks` are our baselines. "
              "All without uncertainty selection.\n")

    md.append("## Table 5: approximation error to full propagation\n")
    rows5 = []
    for k, name in (("ins", "w/o neighbor prop. (ins)"), ("ins_np", "ours (ins_np)")):
        for s in selections:
            label = selected(k, s)
            rows5.append([name, s, *(sets.drift(label, q) for q in ("network", "updated", "stored", "kl")),
                          (drift_means(per_set[0][label]) or {}).get("frames")])  # fmt: skip
    md.append(md_table(["method", "selection", "MSE network, all sites (1e-3)", "MSE updated sites (1e-3)",
                        "MSE stored outputs (1e-3)", "KL stored (1e-3)", "frames per set"],
                       rows5, digits=3))  # fmt: skip
    md.append("\nPer-frame MSE of the last-layer features against a full forward of the current "
              "scene, averaged over frames (the paper's definition): of the incremental network's "
              "own estimate at every site (the paper's number), at the frame's updated sites, and of "
              "the pipeline's stored outputs (a voxel keeps the output of its last update); "
              "refreshes as configured.\n")

    md.append("## Table 6: temporal consistency constraint\n")
    rows6 = []
    if nocons:
        for s in selections:
            for name, label in (("w/o consist.", NO_CONSISTENCY), ("ours", "ins_np+unc")):
                lb = selected(label, s)
                rows6.append([name, s, sets.metric(lb, "ap50"), sets.metric(lb, "miou"), sets.metric(lb, "ap")])
        md.append(md_table(["model", "selection", "AP50", "mIoU", "AP"], rows6))
        md.append("\nBoth models trained with the same seeds and recipe except the consistency weight; `ins_np+unc`.\n")
    else:
        md.append("Not run: no model trained without the consistency loss was given "
                  "(`online.ablation.no_consistency.artifact` / `.checkpoint`).\n")

    md.append("\n## Table 7: uncertainty-guided input selection\n")
    rows7 = []
    for s in selections:
        for name, k in (("w/o uncert.", "ins_np"), ("ours", "ins_np+unc")):
            lb = selected(k, s)
            rows7.append([name, s, sets.metric(lb, "miou"), sets.metric(lb, "ap50"),
                          sets.timing(lb, "network_ms"), sets.timing(lb, "points")])  # fmt: skip
    md.append(md_table(["method", "selection", "mIoU", "AP50", f"network ms / frame ({spec.device})",
                        "#pts / frame"], rows7))  # fmt: skip

    md.append("\n## The paper's claims, measured\n")
    claim_headers = ["claim", "paper"]
    for s in selections:
        claim_headers += [f"measured, {SELECTION_NAMES[s]} selection", "verdict"]
    rows_c = claims_rows(sets, selections)
    md.append(md_table(claim_headers, rows_c))
    md.append(f"\nEach difference is paired by training seed (mean +- std over the model sets). An effect is "
              f"'supported' when its mean lies more than {Z:g} standard errors beyond zero in the claimed "
              f"direction and reaches half the paper's effect ('weaker than the paper's' when it clears zero but not "
              f"that), 'contradicted' when it does not point that way at all; 'close' / 'no loss' claims allow "
              f"{TOLERANCE:g} point of mIoU. The paper's figures are on ScanNet with m64.\n")

    md.append("\n## Beyond the paper: the online defaults\n")
    rows8 = [["paper: its selection and fusion", "ins_np+unc"]]
    if spec.our_selection:
        rows8.append(["our selection, paper's fusion", ours("ins_np+unc")])
    rows8.append(["as configured (conf/online: selection, instance fusion)", DEFAULTS])
    rows8.append(["full forward every frame (full)", "full"])
    md.append(md_table(["ins_np+unc", "mIoU", "AP50", "AP50 any class", "AP", f"network ms / frame ({spec.device})"],
                       [[name, sets.metric(k, "miou"), sets.metric(k, "ap50"), sets.metric(k, "ap50_any"),
                         sets.metric(k, "ap"), sets.timing(k, "network_ms")] for name, k in rows8]))  # fmt: skip
    md.append("\nWhat `eval.py` runs by default against the paper's rows (docs/ONLINE.md: context ring, coarse "
              "lag, contact gate and adjacency merge of the instance fusion); AP50 any class scores the "
              "instance masks with every thing class counted as one.\n")

    md.append("\n## Accuracy vs frames integrated\n")
    md.append(f"![curves]({curve_png.relative_to(md_path.parent).as_posix()})\n")
    md.append("## Stage timings per frame (all model sets)\n")
    md.append(md_table(TIMING_HEADERS, timing_rows({k: pooled[k].timing for k in labels})))
    md.append(f"\n![timings]({timing_png.relative_to(md_path.parent).as_posix()})\n")
    skipped = sum(r.skipped for runs in per_set for r in runs.values())
    md.append(f"\nSkipped frames (all methods and model sets): {skipped}.\n")
    md_path.write_text("\n".join(md))

    def cells(rows: list[list[Any]]) -> list[list[Any]]:
        return [[{"mean": c.mean, "std": c.std, "values": list(c.values)} if isinstance(c, Spread) else c
                 for c in r] for r in rows]  # fmt: skip

    summary = {"model_sets": [{"seed": m.seed, "runs": {k: r.summary() for k, r in runs.items()}}
                              for m, runs in zip(spec.models, per_set)],
               "table4": cells(rows4), "table5": cells(rows5), "table6": cells(rows6), "table7": cells(rows7),
               "claims": cells(rows_c)}  # fmt: skip
    write_json(out / "ablation.json", summary)
    return summary
