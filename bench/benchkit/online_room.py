"""The online benchmarks' room and pipelines: one synthetic furnished room
(``generate_room(seed)``) scanned along a handheld trajectory and rendered, the pipeline of a
method with the shared bench options, the shipped or the paper's instance fusion. Needs open3d
(the TSDF) and omegaconf (the shipped settings)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from omegaconf import OmegaConf

from insconv.data.recon.tsdf import MeshLabeler, ReconstructionConfig
from insconv.data.scene import InMemorySequence
from insconv.data.synth.render import RoomRenderer
from insconv.data.synth.rooms import generate_room
from insconv.data.synth.trajectory import generate_trajectory
from insconv.models import InsConvNet
from insconv.online.clustering import InstanceClusterer
from insconv.online.instance_fusion import PAPER_FUSION, InstanceFusion
from insconv.online.pipeline import OnlinePipeline, PipelineConfig
from insconv.online.runner import parse_method
from insconv.online.sources import (
    IncrementalNetwork,
    PlainNetwork,
    incremental_from_model,
    load_artifact,
)
from insconv.tasks.online import CONF_DIR


def bench_sequence(args) -> tuple:
    """The bench room ``(room, rendered InMemorySequence, MeshLabeler)`` from ``args``
    (room_seed, room_type, frames, width, height)."""
    room = generate_room(args.room_seed, args.room_type)
    traj = generate_trajectory(room, args.frames, args.room_seed, args.width, args.height)
    renderer = RoomRenderer(room, traj.intrinsic, traj.width, traj.height)
    frames = [renderer.render(p, index=i) for i, p in enumerate(traj.poses)]
    seq = InMemorySequence(traj.intrinsic, traj.poses, frames, traj.width, traj.height, name=room.name)
    labeler = MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=0.1)
    return room, seq, labeler


def add_bench_arguments(ap: argparse.ArgumentParser) -> None:
    """Room, trajectory, network and selection options shared by the online benchmarks."""
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--refresh-every", type=int, default=100)
    ap.add_argument("--theta", type=float, default=0.4, help="uncertainty threshold of the selection")
    ap.add_argument("--context-radius", type=int, default=PipelineConfig.context_radius,
                    help="voxels within k voxels of the input join it (0: the paper's selection)")
    ap.add_argument("--coarse-from", type=lambda v: None if v == "none" else int(v), default=PipelineConfig.coarse_from,
                    help="UNet levels >= this run only every --coarse-every steps ('none': every step, the paper)")
    ap.add_argument("--coarse-every", type=int, default=PipelineConfig.coarse_every)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--room-seed", type=int, default=0)
    ap.add_argument("--room-type", default="living_room")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--artifact", default=None, help="exported model (insconv.incremental.load)")
    ap.add_argument("--fusion", choices=("online", "paper"), default="online",
                    help="instance fusion settings: those of conf/online/default.yaml, or the paper's rule")


def bench_networks(args, method: str) -> tuple:
    """``(incremental network in method, plain network)``: ``args.artifact``, else a random m32."""
    if args.artifact:
        return load_artifact(args.artifact, method)
    torch.manual_seed(0)
    model = InsConvNet(in_channels=3, m=32, levels=7, reps=2)
    return incremental_from_model(model, method), PlainNetwork(model)


def build(args, voxel: float, label: str, **config) -> OnlinePipeline:
    """The online pipeline of method ``label`` with the bench options of ``args``, the shipped
    clustering / fusion settings; ``config``: further :class:`PipelineConfig` fields (default:
    no drift measurement)."""
    method, unc = parse_method(label)
    net, plain = bench_networks(args, method)
    config.setdefault("drift_around_refresh", False)
    cfg = PipelineConfig(method=method, uncertainty=unc, theta=args.theta, refresh_every=args.refresh_every,
                         context_radius=args.context_radius, coarse_from=args.coarse_from,
                         coarse_every=args.coarse_every, **config)
    min_size = max(3, int(round(50 * (0.05 / voxel) ** 2)))
    return OnlinePipeline(cfg, IncrementalNetwork(net, reference=plain),
                          ReconstructionConfig(voxel_size=voxel),
                          clusterer=InstanceClusterer(min_size=min_size),
                          instance_fusion=instance_fusion(args.fusion))


def fusion_settings(kind: str) -> dict:
    """:class:`InstanceFusion` arguments: the shipped online settings (``online``, from
    conf/online/default.yaml) or the paper's rule (``paper``: no contact gate, no adjacency
    merge, unassigned voxels released)."""
    conf = OmegaConf.to_container(OmegaConf.load(Path(CONF_DIR) / "online" / "default.yaml").instance_fusion)
    conf.pop("_target_")
    return {**conf, **(PAPER_FUSION if kind == "paper" else {})}


def instance_fusion(kind: str) -> InstanceFusion:
    """The instance fusion of :func:`fusion_settings` ``(kind)``."""
    return InstanceFusion(**fusion_settings(kind))
