"""``make gpu-check``'s script on the CPU with shrunk sizes, so it cannot rot between GPU runs
(~1 min): every step runs, writes its log and figures, and a failing step is reported while
the others still run."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", BENCH / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_gpu_check_runs_every_step_on_the_cpu(tmp_path):
    rec = tmp_path / "online.npz"  # what `make gpu-prepare` records, shrunk
    subprocess.run([sys.executable, str(BENCH / "online_replay.py"), "record", "--out", str(rec), "--voxel", "0.1",
                    "--frames", "8", "--width", "80", "--height", "60"], check=True, capture_output=True,
                   timeout=300, cwd=tmp_path)  # fmt: skip
    out = tmp_path / "check"
    res = subprocess.run([sys.executable, str(BENCH / "gpu_check.py"), "--device", "cpu", "--quick", "--out", str(out),
                          "--recording", str(rec)], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    steps = {s["name"]: s for s in summary["steps"]}
    assert list(steps) == ["tests", "engine", "train", "online"] and all(s["returncode"] == 0 for s in steps.values())
    assert steps["tests"]["figures"]["pytest"].startswith("3 passed")  # the cpu cases of test_device_paths
    eng = steps["engine"]["figures"]
    assert eng["bitwise_equal"] is True and eng["voxels"] > 10_000 and eng["ssc_fwd_c32_ms"] > 0
    train = json.loads((out / "train.json").read_text())
    assert [(r["model"], r["precision"]) for r in train] == [("small", "fp32")] and train[0]["step_s"] > 0
    assert steps["train"]["figures"]["small@0.05 fp32 steps/s"] > 0
    online = json.loads((out / "online.json").read_text())
    assert [(r["label"], r["frames"]) for r in online] == [("ins_np+unc", 6)] and online[0]["full_samples"] >= 1
    assert steps["online"]["figures"]["ins_np+unc FPS joint"] > 0
    for name in steps:
        assert (out / f"{name}.log").read_text().startswith("$ ")
    table = (out / "summary.md").read_text()
    assert "| tests | 0 |" in table and "| engine | 0 |" in table and table in res.stdout


def test_a_failing_or_missing_step_is_reported_and_the_check_fails(tmp_path):
    gc = _gpu_check()
    rc = gc.main(["--device", "cpu", "--quick", "--out", str(tmp_path), "--steps", "tests", "online",
                  "--step-timeout", "0.5", "--recording", str(tmp_path / "none.npz")])  # fmt: skip
    assert rc == 1
    tests, online = json.loads((tmp_path / "summary.json").read_text())["steps"]
    assert tests["returncode"] == 124 and "limit" in tests["note"]
    assert online["returncode"] is None and "make gpu-prepare" in online["note"]
    table = (tmp_path / "summary.md").read_text()
    assert "| tests | 124 |" in table and "| online | None |" in table


def test_cuda_without_a_gpu_is_refused_with_the_way_out(tmp_path, capsys):
    import pytest
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    gc = _gpu_check()
    with pytest.raises(SystemExit):
        gc.main(["--out", str(tmp_path)])
    assert "use --device cpu" in capsys.readouterr().err
