"""The paper's ablations (Tables 4-7) on a set of sequences, written to ``docs/RESULTS.md``.

- Table 4 (effect of INS-Conv): ``frustum`` (standard sparse conv on the frustum's voxels),
  ``ins``, ``ins_np`` and ``exact`` (= full propagation), all without uncertainty selection;
  our extra rows: the ``full`` per-frame baseline and ``blocks`` re-inference.
- Table 5 (approximation error): per-frame MSE of the last-layer features against a full
  forward of the current scene, averaged over frames, for ``ins`` and ``ins_np``; at the
  updated sites (the sites INS-Conv computes) and over all voxels.
- Table 6 (temporal consistency loss): ``ins_np+unc`` with a model trained with and one
  trained without the consistency term.
- Table 7 (uncertainty-guided selection): ``ins_np`` vs ``ins_np+unc``: accuracy, network
  time per frame on this machine's device, input points per frame.
- Beyond the paper: ``ins_np+unc`` as configured (coarse lag and instance fusion of
  ``conf/online``, what ``eval.py`` runs by default) against the paper's update and fusion.

Plus a plot of mIoU / AP50 against frames integrated per method and stage-timing bars.
"""

from __future__ import annotations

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
from insconv.online.report import md_table, plot_curves, plot_timing_bars
from insconv.online.runner import (
    MethodRun,
    RunSettings,
    SceneSource,
    SequenceInput,
    parse_method,
    run_methods,
)

TABLE4 = ("frustum", "ins", "ins_np", "exact")
EXTRA4 = ("full", "blocks")
TABLE5 = ("ins", "ins_np")
TABLE7 = ("ins_np", "ins_np+unc")
NO_CONSISTENCY = "ins_np+unc (w/o consist.)"
LAGGED = "ins_np+unc (coarse lag)"
DEFAULTS = "ins_np+unc (online defaults)"
PAPER_UPDATE = {"coarse_from": None}  # the paper's rows update every level every frame

PipelineFactory = Callable[..., OnlinePipeline]  # (method, uncertainty, fusion=..., **config overrides)


@dataclass
class AblationSpec:
    """What to run.

    main: pipeline factory with the main model, ``(method, uncertainty, **overrides)``.
    no_consistency: the same with a model trained without the consistency loss (Table 6), or
    None. sequences: the evaluation sequences (synthetic val set). settings: run settings.
    out_dir: json + figures. results_md: the markdown written. setup: lines describing data,
    model and command for the header. device: where the networks run (for the Table 7 header).
    coarse_lag: ``(from_level, every)`` of the configured pipeline, or None: the paper's rows
    run without it, and with it ``ins_np+unc`` runs once more as configured (Table 7).
    """

    main: PipelineFactory
    sequences: Sequence[SequenceInput | SceneSource]
    settings: RunSettings
    out_dir: Path
    results_md: Path
    no_consistency: PipelineFactory | None = None
    setup: list[str] = field(default_factory=list)
    device: str = "cpu"
    coarse_lag: tuple[int, int] | None = None


def _factories(spec: AblationSpec) -> dict[str, Callable[[], OnlinePipeline]]:
    """Every pipeline of the ablation: the paper's update (no coarse lag) except the
    :data:`LAGGED` row, the paper's instance fusion (``PAPER_FUSION``) except the
    :data:`DEFAULTS` row (the configured pipeline); the Table 5 methods measure drift every
    frame (outside the timed stages)."""
    out: dict[str, Callable[[], OnlinePipeline]] = {}
    for label in (*TABLE4, *EXTRA4, "ins_np+unc"):
        method, unc = parse_method(label)
        extra = {"drift_every": 1} if label in TABLE5 else {}
        out[label] = partial(spec.main, method, unc, fusion=PAPER_FUSION, **PAPER_UPDATE, **extra)
    if spec.coarse_lag is not None:
        out[LAGGED] = partial(spec.main, "ins_np", True, fusion=PAPER_FUSION)
    out[DEFAULTS] = partial(spec.main, "ins_np", True)
    if spec.no_consistency is not None:
        out[NO_CONSISTENCY] = partial(spec.no_consistency, "ins_np", True, fusion=PAPER_FUSION, **PAPER_UPDATE)
    return out


def table5_rows(runs: Mapping[str, MethodRun]) -> list[list[Any]]:
    """``[method, MSE network (1e-3), MSE updated (1e-3), MSE stored (1e-3), KL (1e-3), frames]``
    for ``ins`` / ``ins_np``: the incremental network's own estimate at every site, the frame's
    updated sites, and the pipeline's stored outputs of all voxels, against a full forward."""
    rows = []
    for label in TABLE5:
        if label not in runs:
            continue
        per = runs[label].drift()  # drift_every = 1: one measurement per frame (any kind)
        if not per:
            continue
        rows.append([
            {"ins": "w/o neighbor prop. (ins)", "ins_np": "ours (ins_np)"}[label],
            1e3 * float(np.mean([d["network"]["mse"] for d in per])),
            1e3 * float(np.mean([d["updated"]["mse"] for d in per])),
            1e3 * float(np.mean([d["all"]["mse"] for d in per])),
            1e3 * float(np.mean([d["all"]["kl"] for d in per])),
            len(per),
        ])  # fmt: skip
    return rows


def run_ablation(spec: AblationSpec) -> dict[str, Any]:
    """Run every ablation, write ``spec.results_md`` and ``spec.out_dir/ablation.json``."""
    labels = [*TABLE4, *EXTRA4, "ins_np+unc", *([LAGGED] if spec.coarse_lag is not None else []), DEFAULTS]
    main = run_methods(_factories(spec), spec.sequences, spec.settings)
    nocons = main.pop(NO_CONSISTENCY, None)

    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md_path = Path(spec.results_md)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = md_path.parent / "figures"
    curves = {k: main[k].curve() for k in labels}
    if nocons is not None:
        curves[NO_CONSISTENCY] = nocons.curve()
    curve_png = plot_curves(curves, ["miou", "ap50"], fig_dir / "online_curves.png",
                            "accuracy vs frames integrated")
    timing_png = plot_timing_bars({k: main[k].timing for k in labels}, fig_dir / "online_timing.png",
                                  "stage time per frame")

    def acc(run: MethodRun) -> list[Any]:
        m = run.metrics
        return [m.get("miou"), m.get("ap50"), m.get("ap"), m.get("ap25")]

    md = ["# Results: online ablations (paper Tables 4-7 analogues)\n"]
    md += [f"- {s}" for s in spec.setup]
    md.append(f"- machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
              f"{torch.get_num_threads()} CPU threads\n")  # fmt: skip
    md.append("Regenerate with the command above; every number below comes from that run. All "
              "methods ran in one process, interleaved frame by frame (each method processes frame i "
              "before any processes frame i+1), so machine load affects their timings alike.\n")

    md.append("## Table 4: effect of INS-Conv\n")
    names4 = {"frustum": "w/o INS-Conv (frustum)", "ins": "INS-Conv, w/o neighbor prop. (ins)",
              "ins_np": "INS-Conv + neighbor prop. (ins_np)", "exact": "full propagation (exact)",
              "full": "full forward every frame (full)", "blocks": "block re-inference (blocks)"}  # fmt: skip
    md.append(md_table(["method", "mIoU", "AP50", "AP", "AP25"],
                       [[names4[k], *acc(main[k])] for k in (*TABLE4, *EXTRA4)]))  # fmt: skip
    md.append("\nThe first four rows are the paper's; the last two are our baselines (`full`, `blocks`). "
              "All without uncertainty selection.\n")

    md.append("## Table 5: approximation error to full propagation\n")
    rows5 = table5_rows(main)
    md.append(md_table(["method", "MSE network, all sites (1e-3)", "MSE updated sites (1e-3)",
                        "MSE stored outputs (1e-3)", "KL stored (1e-3)", "frames"], rows5, digits=3))  # fmt: skip
    md.append("\nPer-frame MSE of the last-layer features against a full forward of the current "
              "scene, averaged over frames (the paper's definition): of the incremental network's "
              "own estimate at every site (the paper's number), at the frame's updated sites, and of "
              "the pipeline's stored outputs (a voxel keeps the output of its last update); "
              "refreshes as configured.\n")

    md.append("## Table 6: temporal consistency constraint\n")
    if nocons is not None:
        md.append(md_table(["model", "AP50", "mIoU", "AP"], [
            ["w/o consist.", nocons.metrics.get("ap50"), nocons.metrics.get("miou"), nocons.metrics.get("ap")],
            ["ours", main["ins_np+unc"].metrics.get("ap50"), main["ins_np+unc"].metrics.get("miou"),
             main["ins_np+unc"].metrics.get("ap")],
        ]))  # fmt: skip
    else:
        md.append("Not run: no model trained without the consistency loss was given "
                  "(`online.ablation.no_consistency.artifact` / `.checkpoint`).\n")

    md.append("\n## Table 7: uncertainty-guided input selection\n")
    rows7 = []
    names7 = [("ins_np", "w/o uncert."), ("ins_np+unc", "ours")]
    if spec.coarse_lag is not None:
        names7.append((LAGGED, f"ours + coarse lag (levels >= {spec.coarse_lag[0]} every {spec.coarse_lag[1]} steps)"))
    for k, name in names7:
        t, m = main[k].timing, main[k].metrics
        rows7.append([name, m.get("miou"), m.get("ap50"), t.get("network_ms"), t.get("points")])
    md.append(md_table(["method", "mIoU", "AP50", f"network ms / frame ({spec.device})", "#pts / frame"], rows7))
    md.append("\nThe paper's rows update every UNet level every frame; the coarse lag (our default, not "
              "in the paper, docs/ONLINE.md) is the last row when configured.\n")

    md.append("\n## Beyond the paper: the online defaults\n")
    rows8 = [["paper: every level every frame, paper's fusion", "ins_np+unc"]]
    if spec.coarse_lag is not None:
        rows8.append(["+ coarse lag", LAGGED])
    rows8.append(["as configured (conf/online: coarse lag, instance fusion)", DEFAULTS])
    rows8.append(["full forward every frame (full)", "full"])
    md.append(md_table(["ins_np+unc", "mIoU", "AP50", "AP50 any class", "AP", f"network ms / frame ({spec.device})"],
                       [[name, main[k].metrics.get("miou"), main[k].metrics.get("ap50"), main[k].metrics.get("ap50_any"),
                         main[k].metrics.get("ap"), main[k].timing.get("network_ms")] for name, k in rows8]))  # fmt: skip
    md.append("\nWhat `eval.py` runs by default against the paper's rows (docs/ONLINE.md: coarse lag, contact "
              "gate and adjacency merge of the instance fusion); AP50 any class scores the instance masks "
              "with every thing class counted as one.\n")

    md.append("\n## Accuracy vs frames integrated\n")
    md.append(f"![curves]({curve_png.relative_to(md_path.parent).as_posix()})\n")
    md.append("## Stage timings per frame\n")
    from insconv.online.report import TIMING_HEADERS, timing_rows

    md.append(md_table(TIMING_HEADERS, timing_rows({k: main[k].timing for k in labels})))
    md.append(f"\n![timings]({timing_png.relative_to(md_path.parent).as_posix()})\n")
    skipped = sum(r.skipped for r in main.values())
    md.append(f"\nSkipped frames (all methods): {skipped}.\n")
    md_path.write_text("\n".join(md))

    summary = {"main": {k: r.summary() for k, r in main.items()},
               "no_consistency": None if nocons is None else nocons.summary(),
               "table5": rows5}  # fmt: skip
    write_json(out / "ablation.json", summary)
    return summary
