"""The online runner: one command over a tiny ScanNet-layout data set, outputs, bad input."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from online.onlinekit import SCENE, write_tiny_dataset

from insconv.data.datasets.ply import read_ply
from insconv.data.datasets.scannet import read_scannet_mesh
from insconv.data.labels import colorize, instance_colors
from insconv.metrics.submission import read_instance_submission, read_semantic_submission
from insconv.online.report import FRAME_COLUMNS, fmt
from insconv.online.runner import SkippedFrameWarning, parse_method
from insconv.tasks.online import CONF_DIR, pipeline_factory, run

ALL_METHODS = ["full", "frustum", "blocks", "ins", "ins+unc", "ins_np", "ins_np+unc", "exact", "exact+unc"]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _overrides(root: Path, out: Path, methods, *extra: str) -> list[str]:
    """Hydra overrides of a tiny online run (a 3-level m4 network, 10 cm voxels)."""
    return [
        f"data.root={root}",
        f"out_dir={out}",
        "online.methods=[" + ",".join(methods) + "]",
        "+model._target_=insconv.models.InsConvNet",
        "+model.in_channels=3", "+model.m=4", "+model.levels=3", "+model.reps=1", "+model.embed_dim=4",
        "online.reconstruction.voxel_size=0.1",
        "online.clustering.min_size=3",
        "online.clustering.embed_threshold=1.0",
        "online.eval.every=2",
        "online.eval.min_region_size=3",
        "online.pipeline.refresh_every=3",
        "online.outputs.progress=false",
        *extra,
    ]


def _cfg(root: Path, out: Path, methods, *extra: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="online", overrides=_overrides(root, out, methods, *extra))


def test_eval_entry_point_runs_the_online_pipeline(tmp_path):
    """``python eval.py --config-name online ...`` as a user types it: the run's files appear."""
    import subprocess
    import sys

    root, out = tmp_path / "ds", tmp_path / "out"
    write_tiny_dataset(root, n=3)
    cmd = [sys.executable, "eval.py", "--config-name", "online", "threads=1", f"hydra.run.dir={tmp_path / 'hydra'}",
           *_overrides(root, out, ["ins_np+unc", "full"])]
    done = subprocess.run(cmd, cwd=Path(CONF_DIR).parent, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    data = json.loads((out / "metrics.json").read_text())
    assert set(data["methods"]) == {"ins_np+unc", "full"}
    assert data["methods"]["full"]["timing"]["frames"] == 3
    assert (out / "report.md").is_file() and (out / "frames.csv").is_file()


def test_every_method_in_one_run_writes_all_outputs(tmp_path):
    root = tmp_path / "ds"
    write_tiny_dataset(root, n=6)
    out = tmp_path / "out"
    summary = run(_cfg(root, out, ALL_METHODS, "online.outputs.submission=true", "online.outputs.save_every=3"))
    assert set(summary["methods"]) == set(ALL_METHODS)
    assert summary["primary"] is not None

    data = json.loads((out / "metrics.json").read_text())
    for label in ALL_METHODS:
        m = data["methods"][label]
        assert 0 <= m["metrics"]["miou"] <= 100
        assert set(m["metrics"]["iou"]) >= {"wall", "floor", "table"}
        assert m["timing"]["frames"] == 6 and m["timing"]["fps"] > 0
        assert m["skipped"] == 0
        assert [p["processed"] for p in m["curve"]] == [2, 4, 6]
        iou = m["curve"][-1]["iou"]  # per-class IoU per frame; the last point is the final scene
        assert set(iou) == set(m["metrics"]["iou"]) and iou["wall"] == pytest.approx(m["metrics"]["iou"]["wall"])
        for key in ("ap", "ap50", "ap25", "ap_any", "ap50_any", "ap25_any"):
            assert key in m["metrics"]
        tag = label.replace("+", "_")
        for kind, colors in (("semantic", lambda v: colorize(v["label"])),
                             ("instance", lambda v: instance_colors(v["instance"]))):
            v = read_ply(out / "ply" / tag / f"{SCENE}_{kind}.ply").elements["vertex"]
            assert len(v["x"]) == m["sequences"][0]["memory"][-1]["voxels"]
            rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
            assert (rgb == colors(v)).all()  # coloured by the predictions the file carries
        mem = m["sequences"][0]["memory"][-1]
        assert mem["bytes"] > 0 and mem["tsdf_bytes"] > 0 and mem["rss"] > mem["bytes"]
        frames = sorted((out / "frames" / tag / SCENE).glob("*.npz"))
        assert [f.name for f in frames] == ["000002.npz", "000005.npz"]
        saved = np.load(frames[-1])
        assert len(saved["semantic"]) == len(saved["grid"]) == m["sequences"][0]["memory"][-1]["voxels"]
    incremental = [lab for lab in ALL_METHODS if parse_method(lab)[0] in ("ins", "ins_np", "exact")]
    for label in incremental:
        kinds = [d["kind"] for d in data["methods"][label]["drift"]]
        assert kinds == ["before_refresh", "after_refresh", "before_refresh"]
        assert data["methods"][label]["timing"]["refreshes"] == 2

    # every processed frame's counts and stage times, consistent with the summary's means
    with open(out / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(FRAME_COLUMNS)
    for label in ALL_METHODS:
        mine = [r for r in rows if r["method"] == label]
        t = data["methods"][label]["timing"]
        assert [int(r["frame"]) for r in mine] == list(range(6)) and {r["scene"] for r in mine} == {SCENE}
        assert np.mean([int(r["points"]) for r in mine]) == pytest.approx(t["points"])
        net = np.mean([float(r["network_ms"]) + float(r["refresh_ms"]) for r in mine])
        assert net == pytest.approx(t["network_ms"], abs=1e-2)
        assert sum(int(r["refreshed"]) for r in mine) == t["refreshes"]

    report = (out / "report.md").read_text()
    assert "Table 3" in report and "ins_np+unc" in report and "Skipped frames: 0" in report
    assert "AP50 any class" in report
    assert (out / "curves.png").stat().st_size > 0 and (out / "timing.png").stat().st_size > 0

    # the submission files read back with the official format's readers
    nv = len(read_scannet_mesh(root / "scans" / SCENE).vertices)
    sub = out / "submission" / "ins_np_unc"
    sem = read_semantic_submission(sub / "semantic" / f"{SCENE}.txt", num_vertices=nv)
    assert sem.shape == (nv,) and ((sem >= 0) & (sem < 20)).all()
    masks, labels, scores = read_instance_submission(sub / "instance" / f"{SCENE}.txt", num_vertices=nv)
    assert masks.shape[1] == nv and len(labels) == len(scores) == masks.shape[0]
    assert np.isfinite(scores).all()
    # the benchmark-protocol figures are those of the submission files (an independent count here)
    gt = read_scannet_mesh(root / "scans" / SCENE).semantic
    ious = [np.sum((sem == c) & (gt == c)) / np.sum(((sem == c) | (gt == c)) & (gt >= 0))
            for c in range(20) if np.sum(gt == c)]  # fmt: skip
    vertex = data["methods"]["ins_np+unc"]["vertex_metrics"]
    assert vertex["miou"] == pytest.approx(100 * np.mean(ious))
    assert vertex["oacc"] == pytest.approx(100 * np.mean(sem[gt >= 0] == gt[gt >= 0]))
    assert "mesh vertices (ScanNet benchmark protocol)" in report and "## Final scene, voxels" in report
    assert all(data["methods"][label]["vertex_metrics"]["miou"] is not None for label in ALL_METHODS)


def test_exported_artifact_serves_incremental_and_plain_methods(tmp_path):
    from online.onlinekit import tiny_model

    from insconv.incremental.artifact import write_artifact

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=4)
    art = tmp_path / "artifact"
    art.mkdir()
    write_artifact(art, tiny_model(), {}, {"mode": "ins_np", "up_rule": "restrict"})
    out = tmp_path / "out"
    cfg = _cfg(root, out, ["ins_np+unc", "exact", "full"], f"artifact={art}",
               "online.pipeline.drift_every=1")
    summary = run(cfg)
    for label in ("ins_np+unc", "exact", "full"):
        assert summary["methods"][label]["timing"]["frames"] == 4
    # exact (from the artifact) agrees with the plain network built from the same artifact
    drift = summary["methods"]["exact"]["drift"]
    assert drift and all(d["network"]["max_abs"] < 1e-4 for d in drift)


def test_unlabelled_scans_give_predictions_without_metrics(tmp_path):
    root = tmp_path / "ds"
    scan = write_tiny_dataset(root, n=3)
    out = tmp_path / "out"
    summary = run(_cfg(root, out, ["ins_np+unc"], "online.eval.labels=false", "online.outputs.submission=true"))
    m = summary["methods"]["ins_np+unc"]
    assert m["metrics"]["miou"] is None and m["metrics"]["ap50"] is None and m["timing"]["frames"] == 3
    report = (out / "report.md").read_text()
    assert "No ground truth" in report and "Per-class IoU" not in report
    assert not (out / "curves.png").exists() and (out / "timing.png").is_file()
    nv = len(read_scannet_mesh(root / "scans" / SCENE, labels=False).vertices)
    sem = read_semantic_submission(out / "submission" / "ins_np_unc" / "semantic" / f"{SCENE}.txt", num_vertices=nv)
    assert sem.shape == (nv,)

    # exported frames without a mesh: predictions still, a submission skips the scene, naming why
    from insconv.online.runner import SkippedSceneWarning

    for f in scan.glob("*.ply"):
        f.unlink()
    with pytest.warns(SkippedSceneWarning), pytest.raises(
            ValueError, match=f"every scene failed to load \\(1\\): {SCENE}: .*_vh_clean_2.ply: missing file "
                              "\\(the submission export needs the scene's mesh\\)"):  # fmt: skip
        run(_cfg(root, tmp_path / "refused", ["ins_np+unc"], "online.eval.labels=false",
                 "online.outputs.submission=true"))
    assert not (tmp_path / "refused" / "metrics.json").exists()
    run(_cfg(root, tmp_path / "plain", ["ins_np+unc"], "online.eval.labels=false"))
    assert (tmp_path / "plain" / "ply" / "ins_np_unc" / f"{SCENE}_semantic.ply").is_file()
    with pytest.raises(ValueError, match="_vh_clean_2.ply: missing file"):  # ground truth needs the mesh
        run(_cfg(root, tmp_path / "labels", ["ins_np+unc"]))


def test_the_image2d_input_runs_online_from_the_config(tmp_path):
    """online.features [color, image2d] with online.image2d (a 2D checkpoint): every method runs,
    the frames' 2D stage is timed, the scene's voxels carry image features."""
    from insconv.image import ImageSegNet

    root, out = tmp_path / "ds", tmp_path / "out"
    write_tiny_dataset(root, n=4)
    ckpt = tmp_path / "image2d.pt"
    torch.save(ImageSegNet(width=4, depth=2).state_dict(), ckpt)
    cfg = _cfg(root, out, ["ins_np+unc", "full"], "model.in_channels=44", "online.features=[color,image2d]",
               "+online.image2d._target_=insconv.lit.checkpoint.image_features", f"+online.image2d.checkpoint={ckpt}")
    pipe = pipeline_factory(cfg)(*parse_method("full"))
    assert pipe.image2d is not None and pipe.scene.feature_names == ("color", "image2d")
    run(cfg)
    data = json.loads((out / "metrics.json").read_text())
    assert set(data["methods"]) == {"ins_np+unc", "full"}
    header = (out / "frames.csv").read_text().splitlines()[0]
    assert "image2d_ms" in header


def test_an_artifact_with_the_image2d_input_brings_its_2d_network_online(tmp_path):
    """An exported artifact of a network with the image2d input: its recorded features and 2D
    network drive the pipeline without online.features / online.image2d."""
    from online.onlinekit import write_image2d_artifact

    root, out = tmp_path / "ds", tmp_path / "out"
    write_tiny_dataset(root, n=3)
    art = write_image2d_artifact(tmp_path / "artifact")
    cfg = _cfg(root, out, ["ins_np+unc"], f"artifact={art}")
    pipe = pipeline_factory(cfg)(*parse_method("ins_np+unc"))
    assert pipe.scene.feature_names == ("color", "image2d") and pipe.image2d.tag == "abc123_fill1"
    summary = run(cfg)
    assert summary["methods"]["ins_np+unc"]["timing"]["frames"] == 3
    assert "image2d_ms" in (out / "frames.csv").read_text().splitlines()[0]


def test_training_checkpoint_serves_the_online_methods(tmp_path):
    """``checkpoint=<ckpt>``: the network read without Lightning, the same outputs as the model."""
    from online.onlinekit import tiny_model

    model = tiny_model(3)
    hp = {"in_channels": 3, "m": 4, "levels": 3, "reps": 1, "num_classes": 20, "embed_dim": 4, "lr": 0.01}
    ckpt = tmp_path / "last.ckpt"
    torch.save({"state_dict": {f"net.{k}": v for k, v in model.state_dict().items()}, "hyper_parameters": hp}, ckpt)
    root = tmp_path / "ds"
    write_tiny_dataset(root, n=3)
    cfg = _cfg(root, tmp_path / "out", ["ins_np+unc", "exact", "full"], f"checkpoint={ckpt}",
               "online.pipeline.drift_every=1")
    full = pipeline_factory(cfg)(*parse_method("full")).network.model  # the checkpoint, not cfg.model
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), model.state_dict().values()))
    summary = run(cfg)
    assert all(summary["methods"][k]["timing"]["frames"] == 3 for k in ("ins_np+unc", "exact", "full"))
    drift = summary["methods"]["exact"]["drift"]
    assert drift and all(d["network"]["max_abs"] < 1e-4 for d in drift)
    with pytest.raises(ValueError, match="checkpoint file not found"):
        run(_cfg(root, tmp_path / "none", ["full"], f"checkpoint={tmp_path / 'missing.ckpt'}"))


def test_progress_bars_over_frames_and_sequences(tmp_path, capsys):
    import shutil

    root = tmp_path / "ds"
    scan = write_tiny_dataset(root, n=3)
    second = shutil.copytree(scan, root / "scans" / "scene0001_00")
    for f in second.glob(f"{SCENE}*"):
        f.rename(second / f.name.replace(SCENE, "scene0001_00"))
    run(_cfg(root, tmp_path / "out", ["ins_np+unc", "full"], "online.outputs.progress=true", "data.split=null"))
    err = capsys.readouterr().err
    assert "sequences" in err and "2 methods scene0000_00" in err and "frame" in err


def test_bad_frames_are_skipped_with_a_warning_and_counted(tmp_path):
    root = tmp_path / "ds"
    scan = write_tiny_dataset(root, n=6)
    (scan / "depth" / "1.png").unlink()  # missing frame file
    pose = np.loadtxt(scan / "pose" / "2.txt")
    pose[0, 0] = math.nan  # non-finite pose
    np.savetxt(scan / "pose" / "2.txt", pose)
    from PIL import Image

    Image.fromarray(np.zeros((60, 80), np.uint16)).save(scan / "depth" / "4.png")  # no valid depth
    (scan / "pose" / "5.txt").unlink()  # missing pose file
    out = tmp_path / "out"
    with pytest.warns(SkippedFrameWarning) as rec:
        summary = run(_cfg(root, out, ["ins_np+unc", "full"]))
    msgs = [str(w.message) for w in rec]
    assert any("frame 1" in m and "1.png" in m for m in msgs)
    assert any("frame 2" in m and "pose" in m for m in msgs)
    assert any("frame 4" in m and "no valid depth" in m for m in msgs)
    assert any("frame 5" in m and "5.txt: missing file" in m for m in msgs)
    for label in ("ins_np+unc", "full"):
        m = summary["methods"][label]
        assert m["skipped"] == 4
        seq = m["sequences"][0]
        assert [s["frame"] for s in seq["skipped_frames"]] == [1, 2, 4, 5]
        assert seq["processed"] == 2 and seq["final"]["miou"] is not None
    report = (out / "report.md").read_text()
    assert "Skipped frames: 4" in report  # one row per frame, not one per frame and method
    assert "| scene0000_00 | 2 | 2 | all |" in report


def test_skipped_frames_are_named_by_their_file_id(tmp_path):
    root = tmp_path / "ds"
    scan = write_tiny_dataset(root, n=8)
    (scan / "depth" / "4.png").unlink()  # with frame_step 2, file 4 is the sequence's frame 2
    out = tmp_path / "out"
    with pytest.warns(SkippedFrameWarning, match=r"scene0000_00 frame 2 \(file 4\)"):
        summary = run(_cfg(root, out, ["ins_np+unc"], "data.frame_step=2"))
    assert summary["methods"]["ins_np+unc"]["sequences"][0]["skipped_frames"][0]["file"] == 4
    assert "| scene0000_00 | 2 | 4 | all |" in (out / "report.md").read_text()


def test_bad_scenes_are_skipped_and_the_batch_goes_on(tmp_path):
    """One good and three bad scenes: the good scene's results and three named skips."""
    import shutil

    from data.roomkit import write_tiny_scan

    from insconv.data.datasets.scannet import scan_files
    from insconv.data.datasets.scannet_write import write_split
    from insconv.online.runner import SkippedSceneWarning

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=3)
    bad = {"scene0001_00": "truncated", "scene0002_00": "segments", "scene0003_00": "no frames"}
    for i, name in enumerate(bad, start=1):
        write_tiny_scan(root, name, seed=i, n=3)
    files = {name: scan_files(root / "scans" / name) for name in bad}
    ply = files["scene0001_00"]["mesh"]
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])
    agg = files["scene0002_00"]["aggregation"]
    data = json.loads(agg.read_text())
    del data["segGroups"][0]["segments"]
    agg.write_text(json.dumps(data))
    for sub in ("pose", "color", "depth", "intrinsic"):
        shutil.rmtree(root / "scans" / "scene0003_00" / sub)
    write_split(root, "val", [SCENE, *bad])
    out = tmp_path / "out"
    with pytest.warns(SkippedSceneWarning) as rec:
        summary = run(_cfg(root, out, ["ins_np+unc", "full"]))
    msgs = {m.split(":")[0]: m for m in (str(w.message) for w in rec)}
    assert set(msgs) == {f"skipping scene {n}" for n in bad}
    assert "_vh_clean_2.ply" in msgs["skipping scene scene0001_00"]
    assert "segments" in msgs["skipping scene scene0002_00"]
    assert "no frames" in msgs["skipping scene scene0003_00"]
    for label in ("ins_np+unc", "full"):
        m = summary["methods"][label]
        assert [s["scene"] for s in m["sequences"]] == [SCENE] and m["metrics"]["miou"] is not None
        assert set(m["skipped_scenes"]) == set(bad)
    report = (out / "report.md").read_text()
    assert "Skipped scenes: 3" in report and "| scene0002_00 |" in report
    assert set(json.loads((out / "metrics.json").read_text())["methods"]["full"]["skipped_scenes"]) == set(bad)
    # every scene bad: a clear error, not an empty report
    write_split(root, "val", list(bad))
    with pytest.warns(SkippedSceneWarning), pytest.raises(ValueError, match="every scene failed to load \\(3\\)"):
        run(_cfg(root, tmp_path / "out2", ["full"]))


def test_stage_settings_of_the_config_reach_the_pipeline(tmp_path):
    # regression: the fusion states define __len__, and an empty one used to be replaced by a
    # default-built one (`fusion or InstanceFusion()`), dropping every configured setting
    cfg = _cfg(tmp_path, tmp_path / "out", ["ins_np+unc"], "online.instance_fusion.contact_radius=1",
               "online.instance_fusion.alpha=0.8", "online.semantic_fusion.mode=log",
               "online.clustering.min_size=7")
    pipe = pipeline_factory(cfg)(*parse_method("ins_np+unc"))
    assert pipe.instance_fusion.contact_radius == 1 and pipe.instance_fusion.alpha == 0.8
    assert pipe.semantic_fusion.mode == "log"
    assert pipe.clusterer.min_size == 7
    # the ablation's rows fuse by the paper's rule whatever the configured fusion
    from insconv.online.ablation import (
        DEFAULTS,
        PAPER_FUSION,
        PAPER_SELECTION,
        ModelSet,
        factories,
        ours,
    )

    paper = pipeline_factory(cfg)("ins_np", True, fusion=PAPER_FUSION).instance_fusion
    assert paper.contact_radius is None and not paper.merge_adjacent and paper.release_unassigned
    assert paper.alpha == 0.8  # what the ablation does not override still comes from the config
    record = lambda *args, **kw: (args, kw)  # noqa: E731
    rows = factories(ModelSet(record, record), our_selection=True)
    assert len(rows) == 13
    assert all(make()[1]["fusion"] == PAPER_FUSION for label, make in rows.items() if label != DEFAULTS)
    assert rows[DEFAULTS]() == (("ins_np", True), {})  # the configured pipeline: its fusion, its selection
    # the paper's rows select as the paper does; 'ours' rows keep the configured selection
    assert rows["ins_np"]()[1] == {"fusion": PAPER_FUSION, **PAPER_SELECTION, "drift_every": 1}
    assert rows[ours("ins_np")]()[1] == {"fusion": PAPER_FUSION, "drift_every": 1}
    assert rows[ours("ins_np+unc")]() == (("ins_np", True), {"fusion": PAPER_FUSION})
    assert len(factories(ModelSet(record), our_selection=False)) == 8


def test_missing_data_root_and_bad_method_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match="missing data set folder"):
        run(_cfg(tmp_path / "nothing", tmp_path / "out", ["full"]))
    root = tmp_path / "ds"
    write_tiny_dataset(root, n=2)
    with pytest.raises(ValueError, match="unknown online method 'frustum\\+unc'"):
        run(_cfg(root, tmp_path / "out", ["frustum+unc"]))


def _md_table(text: str, heading: str) -> dict[tuple[str, str], list[str]]:
    """Rows of the markdown table under ``## heading``: (first, second cell) -> the other cells."""
    section = text.split(f"## {heading}")[1].split("\n## ")[0]
    rows = [ln.strip(" |").split(" | ") for ln in section.splitlines() if ln.startswith("| ")]
    return {(c[0], c[1]): c[2:] for c in rows[2:]}  # after the header and the separator


def test_ablation_writes_results_with_all_tables(tmp_path):
    root = tmp_path / "ds"
    write_tiny_dataset(root, n=5)
    results = tmp_path / "docs" / "RESULTS.md"
    cfg = _cfg(
        root, tmp_path / "out", ["ins_np+unc"], "mode=ablation", f"online.ablation.results={results}",
        "+online.ablation.no_consistency.model._target_=insconv.models.InsConvNet",
        "+online.ablation.no_consistency.model.m=4", "+online.ablation.no_consistency.model.levels=3",
        "+online.ablation.no_consistency.model.reps=1", "+online.ablation.no_consistency.model.embed_dim=4",
    )
    summary = run(cfg)
    (one,) = summary["model_sets"]
    runs = one["runs"]
    # the paper's selection for every row, the configured one (context ring 2, coarse lag 1 / 4) once more
    assert set(runs) == {"frustum", "ins", "ins_np", "exact", "full", "blocks", "ins_np+unc",
                         "ins (our selection)", "ins_np (our selection)", "ins_np+unc (our selection)",
                         "ins_np+unc (online defaults)", "ins_np+unc (w/o consist.)",
                         "ins_np+unc (w/o consist.) (our selection)"}
    text = results.read_text()
    assert "ours = context ring 2 voxel(s), UNet levels >= 1 every 4 steps" in text
    assert "except the online-defaults row: contact gate 1 voxel(s), adjacency merge on" in text
    assert runs["ins_np+unc (w/o consist.)"]["timing"]["frames"] == 5
    for heading in ("Table 4", "Table 5", "Table 6", "Table 7", "The paper's claims", "Beyond the paper",
                    "Accuracy vs frames integrated"):
        assert heading in text
    assert "Not run" not in text
    # the tables carry the runs' numbers (one model set: plain values, no spread, no verdict)
    table4 = _md_table(text, "Table 4")
    for label, name, sel in (("frustum", "w/o INS-Conv (frustum)", "-"),
                             ("ins_np", "INS-Conv + neighbor prop. (ins_np)", "paper"),
                             ("ins_np (our selection)", "INS-Conv + neighbor prop. (ins_np)", "ours"),
                             ("exact", "full propagation (exact)", "-"),
                             ("full", "full forward every frame (full)", "-")):
        m = runs[label]["metrics"]
        assert table4[(name, sel)] == [fmt(m[k]) for k in ("miou", "ap50", "ap", "ap25")], label
    t = runs["ins_np+unc"]["timing"]
    assert _md_table(text, "Table 7")[("ours", "paper")][2:] == [fmt(t["network_ms"]), fmt(t["points"])]
    # Table 5: one error measurement per frame after the first, for ins and ins_np, both selections
    table5 = _md_table(text, "Table 5")
    assert set(table5) == {(n, s) for n in ("w/o neighbor prop. (ins)", "ours (ins_np)") for s in ("paper", "ours")}
    assert all(cells[-1] == "4" for cells in table5.values())
    claims = _md_table(text, "The paper's claims, measured")
    assert len(claims) == 7 and all(c[1] == "one model set: no verdict" for c in claims.values())
    assert (results.parent / "figures" / "online_curves.png").stat().st_size > 0
    assert (results.parent / "figures" / "online_timing.png").stat().st_size > 0
    assert json.loads((tmp_path / "out" / "ablation.json").read_text())["table5"]


def test_ablation_over_seeds_gives_mean_and_spread_and_paired_claims(tmp_path):
    from online.onlinekit import tiny_model

    from insconv.incremental.artifact import write_artifact

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=3)
    for kind, base in (("main", 0), ("nocons", 10)):
        for seed in (1, 2, 3):
            art = tmp_path / f"{kind}_s{seed}"
            art.mkdir()
            write_artifact(art, tiny_model(base + seed), {}, {"mode": "ins_np", "up_rule": "restrict"})
    results = tmp_path / "RESULTS.md"
    paper_selection = ["online.pipeline.context_radius=0", "online.pipeline.coarse_from=null"]
    common = ["mode=ablation", f"online.ablation.results={results}", *paper_selection]
    with pytest.raises(ValueError, match="no_consistency network is the same for two seeds"):
        run(_cfg(root, tmp_path / "bad", ["full"], *common, "online.ablation.seeds=[1,2]",
                 f"artifact={tmp_path}/main_s${{seed}}",
                 f"online.ablation.no_consistency.artifact={tmp_path}/nocons_s1"))
    summary = run(_cfg(root, tmp_path / "out", ["full"], *common, "online.ablation.seeds=[1,2,3]",
                       f"artifact={tmp_path}/main_s${{seed}}",
                       f"online.ablation.no_consistency.artifact={tmp_path}/nocons_s${{seed}}"))
    sets = summary["model_sets"]
    assert [s["seed"] for s in sets] == [1, 2, 3]
    # the configured selection is the paper's: no 'ours' rows
    assert not any("our selection" in label for label in sets[0]["runs"])
    # three different networks: their Table 5 errors differ, the cell is their mean +- std
    mse = [1e3 * np.mean([d["network"]["mse"] for d in s["runs"]["ins_np"]["drift"]]) for s in sets]
    assert len(set(mse)) == 3
    (row5,) = [r for r in summary["table5"] if r[:2] == ["ours (ins_np)", "paper"]]
    assert row5[2]["values"] == pytest.approx(mse)
    text = results.read_text()
    assert "ours = the same" in text and "training seeds 1, 2, 3" in text and "main_s${seed}" in text
    cell = _md_table(text, "Table 5")[("ours (ins_np)", "paper")][0]
    assert cell == f"{np.mean(mse):.3f} +- {np.std(mse, ddof=1):.3f}"
    # the claims pair the runs by seed: the relative MSE change ins_np / ins - 1, per model set
    mse_ins = [1e3 * np.mean([d["network"]["mse"] for d in s["runs"]["ins"]["drift"]]) for s in sets]
    (row,) = [r for r in summary["claims"] if r[0].startswith("neighbour propagation")]
    assert row[2]["values"] == pytest.approx([100 * (a / b - 1) for a, b in zip(mse, mse_ins)])
    assert row[3] in ("supported", "contradicted", "not resolved (seed spread)")
    (row,) = [r for r in summary["claims"] if r[0].startswith("the consistency loss")]
    assert row[2] == {"mean": None, "std": None, "values": []} and row[3] == "-"  # no AP50 of random networks


def test_ablation_header_gives_the_overrides_as_typed(tmp_path):
    """Hydra resolves ``${seed}`` inside its record of the overrides; the header shows them raw."""
    from hydra.core.hydra_config import HydraConfig

    from insconv.tasks.online import _overrides

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("online", overrides=["artifact=/x/m_s${seed}"], return_hydra_config=True)
    HydraConfig().set_config(cfg)
    try:
        assert _overrides() == ["artifact=/x/m_s${seed}"]
    finally:
        HydraConfig.instance().cfg = None  # no Hydra run for the tests after this one


def test_claim_verdicts_follow_the_paired_spread():
    from insconv.online.ablation import verdict
    from insconv.online.report import Spread

    assert verdict(Spread((3.0, 4.0, 5.0)), "up") == "supported"
    assert verdict(Spread((-3.0, 4.0, 5.0)), "up") == "not resolved (seed spread)"
    assert verdict(Spread((0.0, 0.0, 0.0)), "down") == "contradicted"  # no change at all
    assert verdict(Spread((-0.2, 0.1, 0.3)), "close") == "supported"
    assert verdict(Spread((-5.0, -4.0, -6.0)), "no loss") == "contradicted"
    assert verdict(Spread((2.0,)), "up") == "one model set: no verdict"
    # an effect in the claimed direction but under half the paper's size
    assert verdict(Spread((-3.0, -4.0, -5.0)), "down", paper=-46.0) == "weaker than the paper's"
    assert verdict(Spread((-30.0, -24.0, -27.0)), "down", paper=-46.0) == "supported"
    assert Spread.of([1.0, None, float("nan"), 3.0]).text() == "2.0 +- 1.4"


def test_scene_metrics_score_masks_with_and_without_their_labels():
    from insconv.data.labels import SCANNET20_CLASSES
    from insconv.online.evaluation import evaluate_prediction
    from insconv.online.pipeline import ScenePrediction

    chair, table = SCANNET20_CLASSES.index("chair"), SCANNET20_CLASSES.index("table")
    # 40 voxels: a chair (0-19), a table (20-39); predicted: the chair's mask labelled table,
    # the table's mask labelled table
    gt_sem = np.array([chair] * 20 + [table] * 20)
    gt_inst = np.array([1] * 20 + [2] * 20)
    inst = np.array([1] * 20 + [2] * 20)
    pred = ScenePrediction(grid=np.zeros((40, 3), np.int32), semantic=np.full(40, table), instance=inst,
                           instance_ids=np.array([1, 2]), instance_labels=np.array([table, table]),
                           instance_scores=np.array([0.9, 0.8]), gt_semantic=gt_sem, gt_instance=gt_inst)
    m = evaluate_prediction(pred, min_region_size=5)
    # class-aware: chair has no hit (AP 0); table: the 0.9 false positive ranks above the hit,
    # precision 0.5 at recall 1 over the benchmark's step widths 0.5: AP 25
    assert m["ap_per_class"]["chair"]["ap50"] == 0.0
    assert m["ap_per_class"]["table"]["ap50"] == pytest.approx(25.0)
    assert m["ap50"] == pytest.approx(12.5)
    # class-agnostic: both masks are hits
    assert m["ap50_any"] == pytest.approx(100.0) and m["ap_any"] == pytest.approx(100.0)


def test_a_sens_only_scan_runs_online_like_its_exported_frames(tmp_path):
    """A download with only ``<scene>.sens`` (no exported frames) gives the exported run's results."""
    from data.senskit import sens_only_copy

    exported = tmp_path / "exported"
    scan = write_tiny_dataset(exported, n=4)
    sens_root = tmp_path / "sens"
    sens_only_copy(scan, sens_root / "scans" / SCENE)
    (sens_root / "scannetv2_val.txt").write_text((exported / "scannetv2_val.txt").read_text())
    assert not (sens_root / "scans" / SCENE / "pose").exists()
    res = {}
    for name, root in (("exported", exported), ("sens", sens_root)):
        run(_cfg(root, tmp_path / f"out_{name}", ["ins_np+unc"]))
        res[name] = json.loads((tmp_path / f"out_{name}" / "metrics.json").read_text())["methods"]["ins_np+unc"]
    assert res["sens"]["timing"]["frames"] == res["exported"]["timing"]["frames"] == 4
    for key in ("miou", "macc", "oacc", "ap50"):
        assert res["sens"]["metrics"][key] == pytest.approx(res["exported"]["metrics"][key], abs=0.5), key
    assert (res["sens"]["sequences"][0]["memory"][-1]["voxels"] ==
            res["exported"]["sequences"][0]["memory"][-1]["voxels"])


def test_a_training_model_config_gives_random_weights_online(tmp_path):
    """``eval.py --config-name online model=small`` (as docs/ONLINE.md shows it) composes and runs."""
    from insconv.tasks.online import _plain_model

    root = tmp_path / "ds"
    write_tiny_dataset(root, n=2)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="online", overrides=[
            f"data.root={root}", f"out_dir={tmp_path / 'out'}", "model=small", "online.methods=[ins_np+unc]",
            "online.reconstruction.voxel_size=0.1", "online.outputs.progress=false"])  # fmt: skip
    net = _plain_model(cfg)
    assert (net.backbone.m, net.backbone.levels, net.backbone.in_channels) == (16, 5, 3)
    summary = run(cfg)
    assert summary["methods"]["ins_np+unc"]["timing"]["frames"] == 2
