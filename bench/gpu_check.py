"""The GPU check (``make gpu-check``): tests, engine, training and online step on one device.

One prepared run for the few minutes a GPU machine is lent (Python with torch + CUDA,
Lightning, numpy, scipy, safetensors; no network, no hydra-core / wandb / open3d unless their
wheels travel in ``.gpu/wheels``). Each step is a subprocess with its own time limit and log;
a failing step is reported and the next one runs. Everything goes to one folder:

    OUT/<step>.log     the step's stdout + stderr
    OUT/<step>.json    its figures (where the step writes any)
    OUT/summary.json   per step: command, exit code, seconds, headline figures
    OUT/summary.md     the same as a table (also printed)

Steps: ``tests`` -- pytest's device cases (tests/sparse: engine forward / backward against the
dense reference and the CPU; tests/test_device_paths.py: a small fit, run-to-run determinism,
incremental ``exact`` = full forward); ``engine`` -- bench/sparse_conv.py on the 2 cm
reference room (kernel map, SSC C = 32 / 64 fp32 and bf16, fwd + bwd, the device's dense fp32
GEMM rate with TF32 off); ``train`` -- bench/train_step.py, m32 at 5 cm, fp32 and bf16
autocast (steps/s, peak memory); ``online`` -- bench/online_replay.py: the stages after the
TSDF of a 2 cm online run (change sets recorded on the CPU box by ``make gpu-prepare``, as the
GPU machine has no open3d), ``ins_np+unc`` against the full forward + clustering.

    python bench/gpu_check.py --out gpu_check                      # on a CUDA machine
    .venv/bin/python bench/gpu_check.py --device cpu --quick --out /tmp/gpu_check   # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
RECORDING = REPO / ".gpu" / "online_2cm.npz"  # written by `make gpu-prepare`
TEST_PATHS = ("tests/sparse", "tests/test_device_paths.py")
QUICK_TEST_PATHS = ("tests/test_device_paths.py",)
STEPS = ("tests", "engine", "train", "online")


@dataclass
class StepResult:
    """One step: its command, exit code (None: not run), wall seconds and headline figures."""

    name: str
    command: list[str]
    returncode: int | None = None
    seconds: float = 0.0
    figures: dict = field(default_factory=dict)
    note: str = ""


def _python_env() -> dict[str, str]:
    """The environment of a step: this checkout importable without installing it."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("WANDB_MODE", "disabled")
    return env


def run_step(step: StepResult, out: Path, timeout_s: float) -> StepResult:
    """Run ``step.command`` in the repository root, its output to ``out/<name>.log``."""
    log = out / f"{step.name}.log"
    t0 = time.perf_counter()
    with open(log, "w") as f:
        f.write("$ " + " ".join(step.command) + "\n")
        f.flush()
        try:
            proc = subprocess.run(step.command, cwd=REPO, env=_python_env(), stdout=f, stderr=subprocess.STDOUT,
                                  timeout=timeout_s, check=False)  # fmt: skip
            step.returncode = proc.returncode
        except subprocess.TimeoutExpired:
            step.returncode = 124
            step.note = f"stopped after its {timeout_s:.0f} s limit"
    step.seconds = time.perf_counter() - t0
    return step


def pytest_summary(log: Path) -> str:
    """pytest's final summary line in ``log`` ('' if none)."""
    lines = [ln.strip().strip("=").strip() for ln in log.read_text().splitlines()]
    hits = [ln for ln in lines if any(w in ln for w in (" passed", " failed", " error", " skipped", "no tests ran"))]
    return hits[-1] if hits else ""


def tests_step(device: str, quick: bool) -> StepResult:
    paths = QUICK_TEST_PATHS if quick else TEST_PATHS
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=", "--import-mode=importlib",
           "-m", "not slow", "-k", device, *paths]  # fmt: skip
    return StepResult("tests", cmd)


def engine_step(device: str, quick: bool, out: Path) -> StepResult:
    cmd = [sys.executable, "bench/sparse_conv.py", "--device", device, "--no-spconv", "--json",
           str(out / "engine.json"), *(["--quick", "--voxel", "0.05"] if quick else [])]  # fmt: skip
    return StepResult("engine", cmd)


def train_step(device: str, quick: bool, out: Path) -> StepResult:
    precisions = ["fp32", "bf16"] if device == "cuda" else ["fp32"]  # CPU bf16: the engine step's flags say
    cmd = [sys.executable, "bench/train_step.py", "--device", device, "--models", "small" if quick else "m32",
           "--voxels", "0.05",
           "--precisions", *precisions, "--no-spconv", "--json", str(out / "train.json"),
           *(["--quick"] if quick else ["--rounds", "10", "--warmup", "3"])]  # fmt: skip
    return StepResult("train", cmd)


def online_step(device: str, quick: bool, out: Path, recording: Path) -> StepResult:
    cmd = [sys.executable, "bench/online_replay.py", "replay", "--recording", str(recording), "--device", device,
           "--methods", "ins_np+unc", "--json", str(out / "online.json"),
           *(["--frames", "6"] if quick else [])]  # fmt: skip
    step = StepResult("online", cmd)
    if not recording.is_file():
        step.note = f"not run: no recording at {recording} (make gpu-prepare writes it)"
    return step


def _read_json(p: Path):
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def headline(step: StepResult, out: Path) -> dict:
    """The figures the summary table shows for ``step``."""
    if step.name == "tests":
        return {"pytest": pytest_summary(out / "tests.log")}
    data = _read_json(out / f"{step.name}.json")
    if data is None:
        return {}
    if step.name == "engine":
        keep = ("voxels", "bitwise_equal", "gemm_fp32_gflops", "map_ms")
        return {k: _round(v) for k, v in data.items() if k in keep or k.startswith("ssc_fwd")}
    rows = data if isinstance(data, list) else [data]
    figs = {}
    if step.name == "online":
        for r in rows:
            figs.update({f"{r['label']} FPS joint": _round(1e3 / r["ins_joint"]),
                         f"{r['label']} network ms": _round(r["ins_net"]), "full network ms": _round(r["full_net"]),
                         "joint speed-up": _round(r["full_joint"] / r["ins_joint"])})  # fmt: skip
        return figs
    for r in rows:
        tag = f"{r.get('model')}@{r.get('voxel')} {r.get('precision', 'fp32')}"
        if "step_s" in r:
            figs[f"{tag} steps/s"] = round(1.0 / r["step_s"], 2)
        if "cuda_peak_mib" in r:
            figs[f"{tag} peak MiB"] = round(r["cuda_peak_mib"], 1)
        for k in ("step_error", "forward_error"):
            if k in r:
                figs[f"{tag} {k}"] = r[k]
    return figs


def _round(v):
    return float(f"{v:.3g}") if isinstance(v, float) else v


def summary_markdown(steps: list[StepResult], device: str, machine: str) -> str:
    lines = [f"# GPU check: {device} ({machine}), torch {torch.__version__}, Python {platform.python_version()}", "",
             "| step | exit | seconds | figures |", "| --- | --- | --- | --- |"]  # fmt: skip
    for s in steps:
        figs = "; ".join(f"{k} = {v}" for k, v in s.figures.items()) or "-"
        if s.note:
            figs += f" ({s.note})"
        lines.append(f"| {s.name} | {s.returncode} | {s.seconds:.1f} | {figs} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="output folder (created)")
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--quick", action="store_true", help="shrunk sizes (the CPU smoke run)")
    ap.add_argument("--steps", nargs="+", choices=list(STEPS), default=list(STEPS))
    ap.add_argument("--recording", type=Path, default=RECORDING, help="change sets for the online step (%(default)s)")
    ap.add_argument("--step-timeout", type=float, default=180.0, help="seconds per step (180)")
    args = ap.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device cuda: CUDA is not available (torch {torch.__version__}); use --device cpu")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    build = {"tests": lambda: tests_step(args.device, args.quick),
             "engine": lambda: engine_step(args.device, args.quick, out),
             "train": lambda: train_step(args.device, args.quick, out),
             "online": lambda: online_step(args.device, args.quick, out, args.recording)}  # fmt: skip
    steps = []
    for name in args.steps:
        s = build[name]()
        if s.note.startswith("not run"):
            steps.append(s)
            print(f"[gpu-check] {name}: {s.note}", flush=True)
            continue
        s = run_step(s, out, args.step_timeout)
        s.figures = headline(s, out)
        steps.append(s)
        print(f"[gpu-check] {name}: exit {s.returncode} in {s.seconds:.1f} s", flush=True)
    (out / "summary.json").write_text(json.dumps({"device": args.device, "torch": torch.__version__,
                                                  "steps": [asdict(s) for s in steps]}, indent=1))  # fmt: skip
    machine = (_read_json(out / "engine.json") or {}).get("machine", platform.machine())
    md = summary_markdown(steps, args.device, machine)
    (out / "summary.md").write_text(md)
    print(md)
    return 0 if all(s.returncode == 0 for s in steps) else 1


if __name__ == "__main__":
    sys.exit(main())
