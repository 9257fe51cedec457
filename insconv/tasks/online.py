"""Online evaluation task: ``run(cfg)`` (``mode=online`` or ``mode=ablation``) behind eval.py.

Composes ``conf/online.yaml``. The network comes from an exported artifact (``artifact=``:
every method; with its input features and, for the ``image2d`` input, its 2D network), a
Lightning checkpoint (``checkpoint=``) or a model config with random weights (``model=``, for
mechanics only). Writes into ``out_dir``: ``metrics.json``, ``report.md``,
``curves.png``, ``timing.png``, per-scene coloured PLYs and, on request, per-frame predictions
and ScanNet submission files. Standalone: ``python -m insconv.tasks.online [overrides]``.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from insconv.data.train.groups import feature_channels
from insconv.image.scene_features import load_image_features
from insconv.incremental.artifact import read_inputs
from insconv.lit import load_model  # the Lightning-free checkpoint reader
from insconv.models import NET_CONFIG_KEYS, InsConvNet
from insconv.online.ablation import AblationSpec, ModelSet, run_ablation
from insconv.online.evaluation import export_submission
from insconv.online.pipeline import OnlinePipeline, PipelineConfig
from insconv.online.report import write_prediction_plys, write_run_report
from insconv.online.runner import RunSettings, SceneSource, dataset_sequences, parse_method, run_methods
from insconv.online.sources import (
    IncrementalNetwork,
    PlainNetwork,
    incremental_from_model,
    load_artifact,
)
from insconv.tasks._hydra import torch_device

log = logging.getLogger(__name__)
CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def _network_of_training_config(cfg: DictConfig) -> InsConvNet:
    """The network of a training model config (conf/model/*.yaml) with random weights; input
    channels from ``online.features`` where the config leaves them to the data."""
    m = cfg.model
    missing = [k for k in NET_CONFIG_KEYS if k != "in_channels" and m.get(k) is None]
    if missing:
        raise ValueError(f"model: the config ({m.get('_target_')}) lacks the network fields {missing}")
    kw = {k: int(m[k]) for k in NET_CONFIG_KEYS if k != "in_channels"}
    in_channels = m.get("in_channels") or feature_channels(online_features(cfg))
    return InsConvNet(in_channels=int(in_channels), **kw)


def _plain_model(cfg: DictConfig) -> InsConvNet:
    if cfg.get("checkpoint"):
        return load_model(cfg.checkpoint)
    if cfg.get("model"):
        if cfg.model.get("_target_") != "insconv.models.InsConvNet":  # a training config (model=small)
            return _network_of_training_config(cfg)
        model = instantiate(cfg.model)
        if not isinstance(model, InsConvNet):
            raise ValueError(f"model: expected an InsConvNet config, got {type(model).__name__}")
        return model
    raise ValueError("online: give artifact=<exported dir>, checkpoint=<ckpt> or model=<config>")


def network_factory(cfg: DictConfig) -> Callable[[str], IncrementalNetwork | PlainNetwork]:
    """``method -> network`` built from ``cfg.artifact`` / ``cfg.checkpoint`` / ``cfg.model``.

    Plain methods share one plain network; every incremental network is a fresh one (own
    caches, shared weights), so pipelines can run side by side.
    """
    device = torch_device(cfg.get("device"))
    cache: dict[str, Any] = {}

    def make(method: str):
        incremental = method in ("ins", "ins_np", "exact")
        if cfg.get("artifact"):
            net, plain = load_artifact(cfg.artifact, method if incremental else "ins", device)
            plain = cache.setdefault("plain", plain)
            return IncrementalNetwork(net, device, reference=plain) if incremental else plain
        if "model" not in cache:
            cache["model"] = _plain_model(cfg)
            cache["plain"] = PlainNetwork(cache["model"], device)
        plain = cache["plain"]
        if not incremental:
            return plain
        return IncrementalNetwork(incremental_from_model(cache["model"], method, device), device, reference=plain)

    return make


def online_features(cfg: DictConfig, recorded: Mapping[str, Any] | None = None) -> tuple[str, ...]:
    """The network's input features: ``online.features``, else the ones the artifact records
    (``recorded``: its input record), else colour."""
    if cfg.online.get("features"):
        return tuple(cfg.online.features)
    return tuple((recorded or {}).get("features") or ("color",))


def pipeline_factory(cfg: DictConfig, make_network: Callable[[str], Any] | None = None
                     ) -> Callable[..., OnlinePipeline]:
    """``(method, uncertainty, fusion=None, **PipelineConfig overrides) -> OnlinePipeline`` from
    ``cfg.online``; ``fusion``: InstanceFusion arguments over ``cfg.online.instance_fusion``."""
    oc = cfg.online
    make_network = make_network or network_factory(cfg)
    pipe_kw = OmegaConf.to_container(oc.pipeline, resolve=True)
    artifact = read_inputs(cfg.artifact) if cfg.get("artifact") else None  # its input record, read once
    features = online_features(cfg, None if artifact is None else artifact[0])
    if oc.get("image2d"):  # one 2D network for every pipeline: the configured one, else the artifact's
        image2d = instantiate(oc.image2d)
    else:
        image2d = None if artifact is None else load_image_features(
            cfg.artifact, str(torch_device(cfg.get("device"))), inputs=artifact)  # fmt: skip

    def make(method: str, uncertainty: bool, fusion: Mapping[str, Any] | None = None,
             **overrides: Any) -> OnlinePipeline:
        return OnlinePipeline(
            PipelineConfig(method=method, uncertainty=uncertainty, **{**pipe_kw, **overrides}),
            make_network(method),
            reconstruction=instantiate(oc.reconstruction),
            clusterer=instantiate(oc.clustering),
            instance_fusion=instantiate(oc.instance_fusion, **(fusion or {})),
            semantic_fusion=instantiate(oc.semantic_fusion),
            feature_names=features,
            image2d=image2d,
        )

    return make


def sequences_from_cfg(cfg: DictConfig, split: str | None = None, max_frames: int | None = None,
                       frame_step: int | None = None, scenes: list[str] | None = None) -> list[SceneSource]:
    """The sequences of ``cfg.data`` (ScanNet v2 layout root), each read when its turn comes;
    arguments override the config. With ``online.outputs.submission`` a scene needs its mesh."""
    d = cfg.data
    return dataset_sequences(
        d.root, split if split is not None else d.split, scenes=scenes or d.get("scenes"),
        frame_step=frame_step or d.get("frame_step", 1),
        max_frames=max_frames if max_frames is not None else d.get("max_frames"),
        label_tolerance=d.get("label_tolerance", 0.1),
        labels=bool(cfg.online.eval.labels),
        require_mesh=bool(cfg.online.outputs.submission),
    )  # fmt: skip


def settings_from_cfg(cfg: DictConfig, out_dir: Path) -> RunSettings:
    oc = cfg.online
    return RunSettings(
        eval_every=int(oc.eval.every),
        save_every=int(oc.outputs.save_every),
        progress=bool(oc.outputs.progress),
        min_region_size=int(oc.eval.min_region_size),
        out_dir=out_dir,
    )


def output_dir(cfg: DictConfig) -> Path:
    """``cfg.out_dir``, else the Hydra run dir, else ``outputs/online/<time>``."""
    if cfg.get("out_dir"):
        return Path(cfg.out_dir)
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under @hydra.main
        return Path("outputs/online") / time.strftime("%Y-%m-%d_%H-%M-%S")


def _setup(cfg: DictConfig) -> None:
    torch.manual_seed(int(cfg.get("seed") or 0))
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))


def run_online(cfg: DictConfig) -> dict[str, Any]:
    """Run ``cfg.online.methods`` on the sequences of ``cfg.data`` and write the reports.

    Returns ``{method: summary}`` plus ``"primary"``: the first method's final mIoU.
    """
    _setup(cfg)
    out_dir = output_dir(cfg)
    oc = cfg.online
    seqs = sequences_from_cfg(cfg)
    voxel = float(oc.reconstruction.voxel_size)

    def on_result(res, pipe: OnlinePipeline, seq) -> None:
        if res.prediction is None:
            return
        tag = res.method.replace("+", "_")
        if oc.outputs.ply:
            write_prediction_plys(res.prediction, voxel, out_dir / "ply" / tag, res.name)
        if oc.outputs.submission:
            export_submission(res, seq.mesh_vertices, voxel, out_dir / "submission" / tag)

    make = pipeline_factory(cfg)
    pipelines = {label: partial(make, *parse_method(label)) for label in oc.methods}
    runs = run_methods(pipelines, seqs, settings_from_cfg(cfg, out_dir), on_result)
    summary = write_run_report(runs, out_dir, config=OmegaConf.to_container(cfg, resolve=True))
    first = next(iter(runs.values()))
    summary["primary"] = first.metrics.get("miou")
    log.info("online results written to %s", out_dir)
    return summary


def _with_source(cfg: DictConfig, artifact: Any, checkpoint: Any, model: Any) -> DictConfig:
    """A copy of ``cfg`` whose network comes from the given artifact / checkpoint / model config."""
    out = cfg.copy()
    OmegaConf.set_struct(out, False)
    out.artifact, out.checkpoint, out.model = artifact, checkpoint, model
    return out


def ablation_model_sets(cfg: DictConfig) -> list[ModelSet]:
    """One :class:`ModelSet` per ``online.ablation.seeds`` entry, or the one of ``cfg`` as given.

    For each seed the config's ``seed`` is set to it, so network paths that interpolate it
    (``artifact='artifacts/m32_s${seed}'``, the same in ``online.ablation.no_consistency``) name
    that seed's networks; a path that names the same network for every seed is refused.
    """
    seeds = cfg.online.ablation.get("seeds")
    per_seed = []
    for seed in seeds or [None]:
        c = copy.deepcopy(cfg)
        if seed is not None:
            OmegaConf.set_struct(c, False)
            c.seed = int(seed)
        nc = c.online.ablation.no_consistency
        per_seed.append((seed, _source(c), _source(nc), c))
    if seeds:
        for what, i in (("artifact= / checkpoint=", 1), ("online.ablation.no_consistency", 2)):
            srcs = [src[i] for src in per_seed]
            if any(srcs[0]) and len(set(srcs)) < len(srcs):
                raise ValueError(f"online.ablation.seeds={list(seeds)}: the {what} network is the same for two seeds "
                                 f"({srcs[0][0] or srcs[0][1] or 'a model config'}); put ${{seed}} in its path, e.g. "
                                 "artifact='artifacts/m32_s${seed}'")  # fmt: skip
    return [ModelSet(pipeline_factory(c), _no_consistency_factory(c), seed=None if seed is None else int(seed))
            for seed, _, _, c in per_seed]


def _no_consistency_factory(cfg: DictConfig) -> Callable[..., OnlinePipeline] | None:
    """The pipeline factory of ``online.ablation.no_consistency``'s network, None without one."""
    nc = cfg.online.ablation.no_consistency
    if not any(_source(nc)):
        return None
    return pipeline_factory(_with_source(cfg, nc.get("artifact"), nc.get("checkpoint"), nc.get("model")))


def _source(node: DictConfig) -> tuple[Any, Any, Any]:
    """``(artifact, checkpoint, model)`` of a config node, interpolations resolved; the model
    config as a hashable string."""
    model = node.get("model")
    return node.get("artifact"), node.get("checkpoint"), None if model is None else str(OmegaConf.to_container(model))


def run_ablation_task(cfg: DictConfig) -> dict[str, Any]:
    """Paper Tables 4-7 on ``cfg.online.ablation.split`` for every model set (training seed);
    writes ``cfg.online.ablation.results``."""
    _setup(cfg)
    ab = cfg.online.ablation
    seqs = sequences_from_cfg(cfg, split=ab.split, max_frames=ab.max_frames, frame_step=ab.frame_step,
                              scenes=ab.get("scenes"))
    models = ablation_model_sets(cfg)
    raw = OmegaConf.to_container(cfg, resolve=False)  # paths as written (with ${seed})
    nc = raw["online"]["ablation"]["no_consistency"]
    source = raw.get("artifact") or raw.get("checkpoint") or "random weights (model=...)"
    d, pipe = cfg.data, cfg.online.pipeline
    setup = [
        f"command: `python eval.py --config-name online {' '.join(_overrides())}`".rstrip(),
        f"data: `{d.root}` split `{ab.split}`, {len(seqs)} sequences "
        f"({', '.join(s.name for s in seqs)}), frame step {ab.frame_step}, max frames {ab.max_frames}",
        f"voxel size {cfg.online.reconstruction.voxel_size} m; network: {source}; "
        "Table 6 model: "
        f"{nc.get('artifact') or nc.get('checkpoint') or ('random weights' if nc.get('model') else 'none')}",
        f"pipeline: theta {pipe.theta}, refresh every {pipe.refresh_every} frames, "
        "instance fusion: the paper's rule (no contact gate, no adjacency merge), "
        f"alpha {cfg.online.instance_fusion.alpha}, "
        f"except the online-defaults row: {_fusion_text(cfg.online.instance_fusion)}",
    ]
    if ab.get("note"):
        setup.insert(0, f"**{ab.note}**")
    out_dir = output_dir(cfg)
    spec = AblationSpec(models, seqs, settings_from_cfg(cfg, out_dir), out_dir, Path(ab.results), setup=setup,
                        device=str(cfg.get("device") or "cpu"), our_selection=_selection_text(pipe))
    return run_ablation(spec)


def _fusion_text(fusion: DictConfig) -> str:
    """The configured instance fusion's departures from the paper's rule, in words."""
    gate = fusion.get("contact_radius")
    return (f"contact gate {'off' if gate is None else f'{gate} voxel(s)'}, "
            f"adjacency merge {'on' if fusion.get('merge_adjacent') else 'off'}, "
            "re-observed voxels outside every instance "
            f"{'released' if fusion.get('release_unassigned', True) else 'keep their instance'}, "
            f"alpha {fusion.alpha}")


def _selection_text(pipe: DictConfig) -> str | None:
    """The configured input selection in words, or None where it is the paper's (no context
    ring, every level every frame)."""
    radius = int(pipe.get("context_radius") or 0)
    every = int(pipe.get("coarse_every") or 1)
    lag = None if pipe.get("coarse_from") is None or every == 1 else (int(pipe.coarse_from), every)
    if not radius and lag is None:
        return None
    parts = [f"context ring {radius} voxel(s)" if radius else "no context ring",
             f"UNet levels >= {lag[0]} every {lag[1]} steps" if lag else "every level every frame"]
    return ", ".join(parts)


def _overrides() -> list[str]:
    """The command-line overrides of the current Hydra run (empty outside one)."""
    try:
        return list(OmegaConf.to_container(HydraConfig.get().overrides.task, resolve=False))  # as typed
    except Exception:  # not running under @hydra.main (e.g. compose in tests)
        return []


def run(cfg: DictConfig) -> dict[str, Any]:
    """Dispatch on ``cfg.mode``: ``online`` or ``ablation``."""
    mode = cfg.get("mode", "online")
    if mode == "online":
        return run_online(cfg)
    if mode == "ablation":
        return run_ablation_task(cfg)
    raise ValueError(f"mode must be 'online' or 'ablation', got {mode!r}")


def main() -> None:
    hydra.main(config_path=CONF_DIR, config_name="online", version_base="1.3")(run)()


if __name__ == "__main__":
    main()
