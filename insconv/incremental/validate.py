"""Validation of incremental inference against full propagation, and calibration.

Per frame of a sequence every mode steps its own :class:`IncrementalNet` and is compared with
a full forward of the current scene: max abs / relative error and MSE of the last-layer
features, KL(full || incremental) of the semantic probabilities and the argmax change rate,
both at the sites the step updated and over the whole cached state. ``matplotlib`` is
imported only by :func:`write_report`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch
from torch import Tensor

from insconv.incremental.neighbour import (
    CalibrationRecorder,
    NeighbourWeights,
    NPSamples,
    fit_neighbour_weights,
)
from insconv.incremental.network import IncrementalNet, IncrementalOutput
from insconv.incremental.sequences import Sequence
from insconv.metrics.approx_error import approx_error
from insconv.models.segmentation import InsConvNet
from insconv.plots import pyplot
from insconv.sparse.tensor import SparseTensor


def full_forward(model: InsConvNet, coords: Tensor, feats: Tensor) -> dict[str, Tensor]:
    """Full forward of ``coords [N, 4]`` / ``feats [N, C]`` (moved to the model's device and
    dtype); outputs in the given row order."""
    p = next(model.parameters())
    with torch.no_grad():
        st = SparseTensor(coords.to(p.device), feats.to(p.device, p.dtype))
        out = model(st)
    res = {"features": out.features, "logits": out.logits, "embedding": out.embedding,
           "uncertainty": out.uncertainty}
    if st.input_order is not None:
        inv = torch.empty_like(st.input_order)
        inv[st.input_order] = torch.arange(st.input_order.numel(), device=inv.device)
        res = {k: v[inv] for k, v in res.items()}
    return res


def compare(ref_features: Tensor, ref_logits: Tensor, features: Tensor, logits: Tensor) -> dict[str, float]:
    """Error of an estimate against the full forward at the same sites ``[U, *]``:
    :func:`insconv.metrics.approx_error.approx_error` (``max_abs``, ``max_rel``,
    ``max_row_rel``, ``mean_abs``, ``mse`` of the last-layer features; ``kl`` =
    mean KL(full || estimate) of the semantic probabilities; ``changed_argmax``) plus ``sites``."""
    out = approx_error(features, ref_features, logits, ref_logits)
    out["sites"] = int(ref_features.shape[0])
    return out


def _compare_out(ref: dict[str, Tensor], out: IncrementalOutput) -> dict[str, float]:
    return compare(ref["features"][out.rows], ref["logits"][out.rows], out.features, out.logits)


def run_sequence(model: InsConvNet, sequence: Sequence, modes: tuple[str, ...] = ("exact", "ins", "ins_np"),
                 neighbour: dict[str, NeighbourWeights] | None = None, up_rule: str = "restrict",
                 refresh_every: int | None = None) -> list[dict]:
    """Step every mode through ``sequence`` and compare with full forwards, frame by frame.

    Returns one record per frame after frame 0: scene / input / new sites, full-forward
    seconds, and per mode its seconds, updated sites, ``updated`` and ``all`` metrics
    (:func:`compare`). ``refresh_every``: full refresh of the approximate modes every N steps.
    """
    nets = {m: IncrementalNet(model, mode=m, neighbour=neighbour, up_rule=up_rule) for m in modes}
    f0 = sequence.frames[0]
    for net in nets.values():
        net.reset(f0.coords, f0.feats)
    records = []
    for t, fr in enumerate(sequence.frames[1:], start=1):
        rec: dict = {"frame": t, "input_sites": int(fr.coords.shape[0]), "new_sites": fr.num_new, "modes": {}}
        outs = {}
        for m, net in nets.items():
            t0 = time.perf_counter()
            if refresh_every and m != "exact" and t % refresh_every == 0:
                net.step(fr.coords, fr.feats)
                out = net.refresh()
            else:
                out = net.step(fr.coords, fr.feats)
            outs[m] = (out, time.perf_counter() - t0)
        coords, feats = next(iter(nets.values())).scene()
        t0 = time.perf_counter()
        ref = full_forward(model, coords, feats)
        rec["full_seconds"] = time.perf_counter() - t0
        rec["scene_sites"] = int(coords.shape[0])
        for m, (out, sec) in outs.items():
            net = nets[m]
            if not torch.equal(net.scene()[0], coords):
                raise RuntimeError(f"mode {m}: scene rows diverged from the other modes")
            rec["modes"][m] = {"seconds": sec, "updated_sites": int(out.rows.numel()),
                               "updated": _compare_out(ref, out), "all": _compare_out(ref, net.outputs())}
        records.append(rec)
    return records


def summarise(records: list[dict]) -> dict[str, dict]:
    """Per mode over frames: worst max abs / max rel feature error (``_all``: whole cached
    state, ``_updated``: returned sites), mean MSE, KL and argmax change rate, mean updated
    sites, mean seconds per step, mean full-forward seconds and the speed-up."""
    out: dict[str, dict] = {}
    if not records:
        return out
    full = sum(r["full_seconds"] for r in records) / len(records)
    for m in records[0]["modes"]:
        rs = [r["modes"][m] for r in records]

        def worst(where, key, rs=rs):
            return max(x[where][key] for x in rs)

        def mean(where, key, rs=rs):
            return sum(x[where][key] for x in rs) / len(rs)

        sec = sum(x["seconds"] for x in rs) / len(rs)
        out[m] = {
            "frames": len(rs), "max_abs_all": worst("all", "max_abs"), "max_rel_all": worst("all", "max_rel"),
            "max_abs_updated": worst("updated", "max_abs"),
            "mse_updated": mean("updated", "mse"), "mse_all": mean("all", "mse"),
            "kl_updated": mean("updated", "kl"), "kl_all": mean("all", "kl"),
            "changed_argmax_updated": mean("updated", "changed_argmax"),
            "changed_argmax_all": mean("all", "changed_argmax"),
            "updated_sites": sum(x["updated_sites"] for x in rs) / len(rs),
            "seconds": sec, "full_seconds": full, "speedup": full / sec if sec > 0 else math.inf,
        }
    return out


def calibrate(model: InsConvNet, sequences: list[Sequence], up_rule: str = "restrict", max_sites: int = 2000,
              steps: int = 200, lr: float = 0.05, seed: int = 0, targets: str = "on_policy",
              rounds: int = 2) -> tuple[dict[str, NeighbourWeights], dict]:
    """Fit neighbour-propagation weights per SSC layer on ``sequences``.

    targets ``"exact"``: samples from an ``exact``-mode run (true frame-to-frame residuals at
    the sites the ``ins`` set truncates). ``"on_policy"``: ``rounds`` runs of the approximate
    net (round 0 without propagation, then ``ins_np`` with the weights fitted so far) in
    lockstep with an ``exact`` net; targets are the exact current inputs minus the cached
    ones (see :class:`CalibrationRecorder`); samples of all rounds are pooled.
    Returns the weights and a per-layer report (:func:`fit_neighbour_weights`).
    """
    if targets not in ("exact", "on_policy"):
        raise ValueError(f"targets must be 'exact' or 'on_policy', got {targets!r}")
    dtype = next(model.parameters()).dtype
    ref = IncrementalNet(model, mode="exact", up_rule=up_rule)
    weights: dict[str, NeighbourWeights] = {}
    report: dict[str, dict] = {}
    recorder = CalibrationRecorder(max_sites=max_sites, seed=seed)
    for r in range(1 if targets == "exact" else max(1, rounds)):
        approx = None
        if targets == "on_policy":
            recorder.reference = ref
            approx = IncrementalNet(model, mode="ins_np" if weights else "ins", neighbour=weights, up_rule=up_rule)
        for seq in sequences:
            f0 = seq.frames[0]
            ref.reset(f0.coords, f0.feats)
            if approx is not None:
                approx.reset(f0.coords, f0.feats)
            for fr in seq.frames[1:]:
                if approx is None:
                    ref.step(fr.coords, fr.feats, mode="exact", recorder=recorder)
                else:
                    ref.step(fr.coords, fr.feats, mode="exact")
                    approx.step(fr.coords, fr.feats, recorder=recorder)
        weights, report = {}, {}
        for name in ref.ssc_layers:
            items = recorder.samples.get(name)
            if not items:
                report[name] = {"unchanged_sites": 0}
                continue
            weights[name], report[name] = fit_neighbour_weights(NPSamples.cat(items), steps=steps, lr=lr, dtype=dtype)
            report[name]["round"] = r
    return weights, report


# -- reports ----------------------------------------------------------------------------------
def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.3g}"
    return str(x)


def report_markdown(report: dict) -> str:
    """Markdown summary of an export validation report."""
    lines = ["# INS-Conv export validation", ""]
    meta = report.get("meta", {})
    for k, v in meta.items():
        lines.append(f"- {k}: `{v}`")
    lines += ["", f"Verdict: **{'PASS' if report.get('passed') else 'FAIL'}** — {report.get('verdict', '')}", ""]
    summary = report.get("summary", {})
    if summary:
        cols = ["frames", "max_abs_all", "max_rel_all", "mse_updated", "kl_updated",
                "changed_argmax_updated", "mse_all", "kl_all", "changed_argmax_all", "seconds", "speedup"]
        lines += ["## Error vs full forward (all validation frames)", "",
                  "| mode | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
        for m, s in summary.items():
            lines.append(f"| {m} | " + " | ".join(_fmt(s[c]) for c in cols) + " |")
        lines += ["", "`updated`: sites the step returned; `all`: whole cached state. Max abs / rel "
                  "(max abs over max |full|) and MSE of last-layer features (worst frame / mean over "
                  "frames); KL(full || mode) of semantic probabilities (nats); changed_argmax: fraction "
                  "of sites whose class differs from the full forward; seconds per step and speed-up "
                  "over a full forward of the current scene.", ""]
    cal = report.get("calibration", {})
    if cal:
        lines += ["## Neighbour propagation calibration (per SSC layer)", "",
                  "| layer | unchanged sites | MSE without | MSE uniform (paper, l=0) | MSE fitted | gamma |",
                  "|---|---|---|---|---|---|"]
        for name, r in cal.items():
            if not r.get("unchanged_sites"):
                lines.append(f"| {name} | 0 | | | | |")
                continue
            lines.append(f"| {name} | {r['unchanged_sites']} | {_fmt(r['mse_without'])} | "
                         f"{_fmt(r['mse_uniform'])} | {_fmt(r['mse_fitted'])} | {_fmt(r['gamma'])} |")
        lines.append("")
    return "\n".join(lines)


def plot_errors(report: dict, path: Path) -> None:
    """PNG of per-frame error vs frame for every mode (frames of all sequences in order)."""
    plt = pyplot()

    frames = [r for seq in report.get("sequences", []) for r in seq["frames"]]
    modes = list(frames[0]["modes"]) if frames else []
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    x = list(range(1, len(frames) + 1))
    panels = [("all", "max_abs", "max |feature error| (all sites)", True),
              ("updated", "kl", "mean KL full||mode (updated sites)", True),
              ("updated", "changed_argmax", "argmax change rate (updated sites)", False)]
    for ax, (where, key, title, log) in zip(axes, panels):
        for m in modes:
            y = [max(r["modes"][m][where][key], 1e-18) if log else r["modes"][m][where][key] for r in frames]
            ax.plot(x, y, marker="o", ms=3, label=m)
        if log:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("frame")
        ax.grid(alpha=0.3)
    if modes:
        axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(report: dict, out_dir: Path, names: dict[str, str]) -> None:
    """Write ``report`` as json, markdown and PNG into ``out_dir`` (file names from ``names``:
    keys ``report_json``, ``report_md``, ``plot``)."""
    out_dir = Path(out_dir)
    (out_dir / names["report_json"]).write_text(json.dumps(report, indent=2, allow_nan=True))
    (out_dir / names["report_md"]).write_text(report_markdown(report))
    plot_errors(report, out_dir / names["plot"])
