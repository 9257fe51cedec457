"""The per-frame online segmentation pipeline (INS-Conv Sec. 3.4) and its baselines.

One :meth:`OnlinePipeline.process` call per RGB-D frame:

1. ``tsdf``: integrate the frame into the TSDF (:class:`insconv.data.recon.tsdf.TSDFReconstructor`)
   and apply its change set (new voxels + voxels whose features changed beyond the
   reconstruction's thresholds) to the :class:`~insconv.online.voxels.VoxelScene`.
   ``image2d`` (with the ``image2d`` input): the frame's 2D class probabilities join every
   voxel's multi-view aggregate; voxels whose aggregate moved more than ``image2d_threshold``
   since it was last set enter the change set, as a colour change does.
2. ``selection``: choose the network input (the method's :class:`~insconv.online.methods.InputSelection`).
3. ``network``: run it; outputs cover the *updated* voxels.
4. ``clustering``: cluster the updated voxels into current instances (embeddings + spatial
   connectivity, thing classes only).
5. ``fusion``: fuse them into the global instance set (similarity S, alpha).
6. ``semantic``: force each voxel of a global instance to the instance's majority label and
   fuse the frame's semantics into the per-voxel fused state.

Incremental methods also run a full refresh every ``refresh_every`` frames (``refresh`` stage):
the frame's incremental step runs as usual, then a full forward of the current scene resets
every cache. Its outputs only measure the drift (``use_refresh_outputs=False``, the paper's
protocol) or replace the frame's outputs (``True``).

Methods (``PipelineConfig.method``): :mod:`insconv.online.methods`, one input-selection object each.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX
from insconv.data.recon.tsdf import (
    ChangeSet,
    ReconstructionConfig,
    TSDFReconstructor,
    check_frame_input,
)
from insconv.data.train.groups import change_set_channels
from insconv.image.projection import voxel_keys
from insconv.image.scene_features import ImageFeatures
from insconv.incremental.growth import GrowBuffer
from insconv.metrics.approx_error import approx_error
from insconv.models import SegmentationOutput
from insconv.online.clustering import InstanceClusterer
from insconv.online.instance_fusion import InstanceFusion
from insconv.online.methods import INCREMENTAL_METHODS, FrameView, InputSelection, build_selection
from insconv.online.selection import DEFAULT_THETA
from insconv.online.semantic_fusion import SemanticFusion
from insconv.online.sources import IncrementalNetwork, PlainNetwork, take
from insconv.online.voxels import VoxelScene, row_buffer

STAGES = ("tsdf", "image2d", "selection", "network", "refresh", "clustering", "fusion", "semantic")
JOINT_STAGES = tuple(s for s in STAGES if s != "tsdf")
"""Stages of a frame's joint (semantic + instance) time: all but the TSDF."""


IMAGE2D_PIXELS = ("all", "new")
"""Which pixels of a frame the 2D network serves (:attr:`PipelineConfig.image2d_pixels`)."""


def method_label(method: str, uncertainty: bool) -> str:
    """Display name, e.g. ``ins_np+unc``."""
    return f"{method}+unc" if uncertainty and method in INCREMENTAL_METHODS else method


@dataclass
class PipelineConfig:
    """Pipeline settings (plain primitives; see ``conf/online/``).

    method: one of :data:`insconv.online.methods.METHODS`. uncertainty: uncertainty-guided selection (incremental
    methods only). theta: uncertainty threshold. surround_pixel_margin / surround_depth_margin:
    enlargement of the frustum in which uncertain voxels are added (image fraction / metres).
    context_radius: ``ins`` / ``ins_np`` only: voxels within this many voxels (Chebyshev) of
    the selected input join it with their current features, i.e. zero residual (0 = the
    paper's selection; see docs/ONLINE.md). coarse_from / coarse_every: ``ins`` / ``ins_np``
    only (``exact`` stays equal to a full forward every frame): UNet levels ``>= coarse_from``
    run only every ``coarse_every``-th step and then catch up on the summed change (None / 1:
    every step, the paper; see docs/ONLINE.md). refresh_every: full refresh period in frames
    (0 = never). use_refresh_outputs: whether a refresh's full outputs replace the frame's
    outputs. block_size: edge of the ``blocks`` method's blocks in voxels. force_majority:
    instance-majority semantic labels.
    image2d_threshold: with the ``image2d`` input, the largest change of a voxel's mean class
    probability (since its image features were last set) that does not make it a changed voxel.
    image2d_pixels: ``all``: the 2D network runs on the whole frame and every pixel joins the
    aggregates; ``new``: only pixels whose voxel the frame's TSDF change set adds or changes
    (their outputs computed exactly on their receptive field, the SCN idea).
    drift_every: measure the error against a full forward every k processed frames
    (0 = only around refreshes). drift_around_refresh: measure just before and just after
    each refresh. keep_features: keep each voxel's latest last-layer features / logits
    (needed for drift; on automatically when drift is measured).
    """

    method: str = "ins_np"
    uncertainty: bool = True
    theta: float = DEFAULT_THETA
    surround_pixel_margin: float = 0.25
    surround_depth_margin: float = 0.5
    context_radius: int = 2
    coarse_from: int | None = 1
    coarse_every: int = 4
    refresh_every: int = 100
    use_refresh_outputs: bool = False
    block_size: int = 16
    force_majority: bool = True
    image2d_threshold: float = 0.05
    image2d_pixels: str = "all"
    drift_every: int = 0
    drift_around_refresh: bool = True
    keep_features: bool = False

    def __post_init__(self) -> None:
        self.selection()  # refuses an unknown method or block size
        if not 0.0 <= self.theta <= 1.0:
            raise ValueError(f"theta must lie in [0, 1], got {self.theta}")
        if self.image2d_pixels not in IMAGE2D_PIXELS:
            raise ValueError(f"image2d_pixels must be one of {IMAGE2D_PIXELS}, got {self.image2d_pixels!r}")
        if self.refresh_every < 0 or self.drift_every < 0 or self.context_radius < 0:
            raise ValueError("refresh_every, drift_every and context_radius must be >= 0")
        if self.coarse_every < 1 or (self.coarse_from is not None and self.coarse_from < 1):
            raise ValueError(f"coarse_every must be >= 1 and coarse_from >= 1 or null, got "
                             f"{self.coarse_every}, {self.coarse_from}")

    @property
    def incremental(self) -> bool:
        return self.method in INCREMENTAL_METHODS

    def selection(self) -> InputSelection:
        """A new input selection of :attr:`method` with these settings."""
        return build_selection(self.method, uncertainty=self.uncertainty, theta=self.theta,
                               surround_pixel_margin=self.surround_pixel_margin,
                               surround_depth_margin=self.surround_depth_margin,
                               context_radius=self.context_radius, block_size=self.block_size)  # fmt: skip

    @property
    def label(self) -> str:
        return method_label(self.method, self.uncertainty)


@dataclass
class FrameRecord:
    """What one processed frame did (counts are voxels; ``image2d_pixels``: pixels the 2D network computed)."""

    index: int
    timings: dict[str, float] = field(default_factory=dict)
    num_voxels: int = 0
    num_changed: int = 0
    num_new: int = 0
    num_input: int = 0
    num_added: int = 0
    num_context: int = 0
    num_dropped: int = 0
    num_updated: int = 0
    num_instances: int = 0
    image2d_pixels: int = 0
    refreshed: bool = False
    drift: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def total_time(self) -> float:
        return float(sum(self.timings.values()))


@dataclass
class ScenePrediction:
    """Predictions for the ``N`` voxels of the current scene (row order of the VoxelScene).

    grid int32 ``[N, 3]``; semantic int64 ``[N]`` (0..C-1; voxels never predicted get
    ``fill_label`` and are counted in ``num_unpredicted``); instance int64 ``[N]`` (0 = none);
    instance_ids / instance_labels int64 ``[K]``, instance_scores float64 ``[K]``;
    gt_semantic / gt_instance int64 ``[N]``.
    """

    grid: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    instance_ids: np.ndarray
    instance_labels: np.ndarray
    instance_scores: np.ndarray
    gt_semantic: np.ndarray
    gt_instance: np.ndarray
    num_unpredicted: int = 0

    def instance_masks(self) -> np.ndarray:
        """bool ``[K, N]`` mask of each predicted instance."""
        return self.instance[None, :] == self.instance_ids[:, None]


class _Timer:
    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0


class OnlinePipeline:
    """Online semantic + instance segmentation of a growing reconstruction.

    Args:
        config: :class:`PipelineConfig`.
        network: :class:`IncrementalNetwork` for ``ins`` / ``ins_np`` / ``exact``, else
            :class:`PlainNetwork`.
        reconstruction: TSDF settings (voxel size, change thresholds ...).
        labeler: ground-truth label transfer for new voxels (see
            :class:`insconv.data.recon.tsdf.MeshLabeler`), or None.
        clusterer, instance_fusion, semantic_fusion: the stages (defaults: paper settings).
        reference: plain network with the same weights for drift measurement (defaults to
            ``network`` for plain methods, ``network.reference`` for incremental ones).
        feature_names: network input features (see :mod:`insconv.online.voxels`).
        image2d: the 2D network's image features (:class:`insconv.image.scene_features.ImageFeatures`),
            required by and only with the ``image2d`` input.
    """

    def __init__(
        self,
        config: PipelineConfig,
        network: IncrementalNetwork | PlainNetwork,
        reconstruction: ReconstructionConfig | None = None,
        labeler=None,
        clusterer: InstanceClusterer | None = None,
        instance_fusion: InstanceFusion | None = None,
        semantic_fusion: SemanticFusion | None = None,
        reference: PlainNetwork | None = None,
        feature_names: tuple[str, ...] = ("color",),
        image2d: ImageFeatures | None = None,
    ) -> None:
        self.config = config
        if ("image2d" in feature_names) != (image2d is not None):
            raise ValueError("the 'image2d' input needs the 2D network (image2d) and the 2D network the input"
                             f" (features {list(feature_names)})")  # fmt: skip
        self.image2d = image2d
        if config.incremental != bool(getattr(network, "incremental", False)):
            want = "an IncrementalNetwork" if config.incremental else "a PlainNetwork"
            raise ValueError(f"method {config.method!r} needs {want}, got {type(network).__name__}")
        self.network = network
        self.selection = config.selection()
        if self.selection.coarse_lag and config.coarse_from is not None and config.coarse_every > 1:
            network.set_coarse_lag(config.coarse_from, config.coarse_every)
        if reference is None:
            reference = network.reference if config.incremental else network
        self.reference = reference
        self.recon_config = reconstruction or ReconstructionConfig()
        self.labeler = labeler
        # `is None`, not `or`: the fusion states define __len__, so an empty one is falsy
        self.clusterer = InstanceClusterer() if clusterer is None else clusterer
        self.instance_fusion = InstanceFusion() if instance_fusion is None else instance_fusion
        self.semantic_fusion = SemanticFusion() if semantic_fusion is None else semantic_fusion
        if not self.selection.accumulates:
            self.semantic_fusion.mode = "latest"
        self.feature_names = tuple(feature_names)
        want = network.in_channels
        if want is not None and change_set_channels(self.feature_names) != want:
            raise ValueError(
                f"input features {list(self.feature_names)} give {change_set_channels(self.feature_names)} "
                f"channels but the network expects {want}"
            )
        self.measure_drift = self.reference is not None and self.selection.approximate and (
            config.drift_every > 0 or (config.incremental and config.refresh_every > 0 and config.drift_around_refresh)
        )
        self.keep_features = config.keep_features or self.measure_drift
        self.device = network.device
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Start a new sequence."""
        self._recon: TSDFReconstructor | None = None  # made by the first frame (replays need none)
        self.scene = VoxelScene(self.recon_config.voxel_size, self.feature_names)
        rc = self.recon_config
        self._views = None if self.image2d is None else self.image2d.views(rc.voxel_size, rc.depth_min, rc.depth_max)
        self.instance_fusion.reset()
        self.semantic_fusion.reset()
        self._unc = row_buffer((), torch.float32, fill=float("nan"))
        self._feat: GrowBuffer | None = None
        self._logit: GrowBuffer | None = None
        self.selection.reset()
        self.frames = 0  # processed frames with a non-empty reconstruction
        self._started = False
        self._after_refresh = False

    def _store(self, rows: Tensor, out: SegmentationOutput) -> None:
        n = len(self.scene)
        self._unc.resize(n)
        self._unc.data[rows] = torch.sigmoid(out.uncertainty).to(torch.float32)
        if self.keep_features:
            if self._feat is None:
                self._feat = row_buffer((out.features.shape[1],), torch.float32)
                self._logit = row_buffer((out.logits.shape[1],), torch.float32)
            for g, v in ((self._feat, out.features), (self._logit, out.logits)):
                g.resize(n)
                g.data[rows] = v.to(torch.float32)

    @property
    def uncertainty(self) -> np.ndarray:
        """float32 ``[N]`` stored uncertainty probability per voxel (NaN = never predicted)."""
        self._unc.resize(len(self.scene))
        return self._unc.data.numpy()

    def nbytes(self) -> int:
        """Bytes of per-voxel state: scene, stored outputs, the incremental network's caches and
        the semantic / instance fusion states (the TSDF: :meth:`tsdf_nbytes`)."""
        extra = sum(g.nbytes for g in (self._unc, self._feat, self._logit) if g is not None)
        extra += self.selection.nbytes()
        net = self.network.nbytes() if self.config.incremental else 0
        fusion = self.semantic_fusion.nbytes() + self.instance_fusion.nbytes()
        views = 0 if self._views is None else self._views.nbytes
        return self.scene.nbytes() + extra + net + fusion + views

    @property
    def recon(self) -> TSDFReconstructor:
        """The sequence's TSDF volume."""
        if self._recon is None:
            self._recon = TSDFReconstructor(self.recon_config, self.labeler)
        return self._recon

    def tsdf_nbytes(self) -> int:
        """Bytes of the TSDF volume's voxel blocks (allocated capacity; 0 before the first frame)."""
        return 0 if self._recon is None else self._recon.nbytes()

    # --------------------------------------------------------------- one frame
    def process(self, depth: np.ndarray, color: np.ndarray, intrinsic: np.ndarray, pose: np.ndarray,
                index: int, where: str | None = None) -> FrameRecord:
        """Process one frame (depth float32 ``[H, W]`` m, color uint8 ``[H, W, 3]``,
        intrinsic ``[3, 3]``, pose ``[4, 4]`` camera-to-world) and return its record.

        Raises ``ValueError`` (naming ``where``) for a frame without valid depth or with an
        invalid pose; the pipeline state is unchanged then.
        """
        where = where or f"frame {index}"
        check_frame_input(depth, pose, self.recon_config, where)
        timer = _Timer(self.device)
        with timer("tsdf"):
            cs = self.recon.integrate(depth, color, intrinsic, pose, where=where)
        touched = None
        if self.image2d is not None:
            with timer("image2d"):
                wanted = [cs.grid] if self.config.image2d_pixels == "new" else None
                touched = self._views.add([color], [depth], [pose], intrinsic, wanted)
        rec = self.process_changes(cs, intrinsic, pose, depth.shape[:2], index, timer, touched)
        rec.image2d_pixels = 0 if self._views is None else self._views.pixels
        return rec

    def _image_changes(self, rows: Tensor, touched: Tensor) -> Tensor:
        """Set the image features of the change set's ``rows`` and of the scene's voxels among
        ``touched`` whose aggregate moved beyond ``image2d_threshold``; the change set's rows
        followed by those other changed rows."""
        seen = self.scene.rows_of(voxel_keys(touched))
        extra = seen[seen >= 0]
        candidates = torch.unique(torch.cat([rows, extra]))
        if candidates.numel() == 0:
            return rows
        grid = torch.from_numpy(self.scene.grid[candidates.numpy()])
        current = self._views.query(grid)
        c = self._views.aggregate.channels
        moved = (current[:, :c] - torch.from_numpy(self.scene.image2d[candidates.numpy(), :c])).abs().amax(1)
        in_rows = torch.zeros(len(self.scene), dtype=torch.bool)
        in_rows[rows] = True
        update = in_rows[candidates] | (moved > self.config.image2d_threshold)
        self.scene.set_image2d(candidates[update], current[update])
        return torch.cat([rows, candidates[update & ~in_rows[candidates]]])

    def process_changes(self, cs: ChangeSet, intrinsic: np.ndarray, pose: np.ndarray, image_hw: tuple[int, int],
                        index: int, timer: _Timer | None = None,
                        touched: Tensor | None = None) -> FrameRecord:  # fmt: skip
        """The stages after the TSDF integration for a frame whose change set ``cs`` is given
        (from :meth:`process`, or recorded: :mod:`insconv.online.replay`); ``image_hw`` =
        (height, width) pixels of the frame; ``touched``: the voxels the frame's pixels hit (the
        ``image2d`` input; :meth:`process` adds the view). Applying ``cs`` to the voxel scene counts as ``tsdf``."""
        cfg = self.config
        if self.image2d is not None and touched is None:
            raise ValueError("the 'image2d' input needs each frame's image: run process(), not a replay of change sets")
        rec = FrameRecord(index)
        timer = timer or _Timer(self.device)
        with timer("tsdf"):
            rows, is_new = self.scene.apply(cs.grid, cs.colors, cs.tsdf, cs.semantic, cs.instance)
            self.selection.on_apply(cs.grid, is_new.numpy())
        if touched is not None:
            with timer("image2d"):
                rows = self._image_changes(rows, touched)
        n = len(self.scene)
        rec.num_voxels, rec.num_changed, rec.num_new = n, int(rows.numel()), int(is_new.sum())
        if n == 0:
            rec.timings = timer.times
            return rec
        self.frames += 1
        h, w = image_hw

        refresh = (
            cfg.incremental and self._started and cfg.refresh_every > 0
            and self.frames % cfg.refresh_every == 0
        )
        full_out = pre_refresh = None
        first = cfg.incremental and not self._started
        if first or (refresh and cfg.use_refresh_outputs):
            with timer("refresh" if self._started else "network"):
                full_out = self.network.reset(self.scene.coords(), self.scene.features())
            out_rows, out = self._rows_of(full_out)
            rec.num_input = n
            if self._started:
                rec.refreshed = True
            self._started = True
        else:
            with timer("selection"):
                rc = self.recon_config
                x = self.selection.select(self.scene, FrameView(
                    rows, cs.blocks, self.uncertainty, intrinsic, pose, w, h, rc.depth_min, rc.depth_max,
                    rc.block_resolution))  # fmt: skip
            rec.num_input = int(x.rows.numel())
            if x.selection is not None:
                rec.num_added, rec.num_dropped = x.selection.num_added, x.selection.num_dropped
                rec.num_context = rec.num_input - x.selection.num_selected
            with timer("network"):
                out_rows, out = self._infer(x.rows, x.coords, x.feats, complete=refresh)
            if refresh:
                if self.measure_drift:  # the network's own estimate just before the refresh
                    pre_refresh = self.network.estimate()
                with timer("refresh"):
                    full_out = self.network.reset(self.scene.coords(), self.scene.features())
                rec.refreshed = True
        rec.num_updated = int(out_rows.numel())
        if out_rows.numel():
            self._store(out_rows, out)
        if self.measure_drift and self.frames > 1 and self._feat is not None:
            before = rec.refreshed and not cfg.use_refresh_outputs
            self._measure(rec, out_rows, full_out if before else None, pre_refresh)
        self._after_refresh = rec.refreshed
        self._segment(out_rows, out, timer)
        rec.num_instances = len(self.instance_fusion)
        rec.timings = timer.times
        return rec

    def finish(self, rec: FrameRecord | None = None) -> bool:
        """End of a sequence: run what the network still holds back (the pending window of a
        coarse lag, ``coarse_every > 1``) and segment its outputs like a frame's. Its stage
        times are added to ``rec`` (the last frame's record). True when there was work."""
        if not (self.config.incremental and self._started):
            return False
        timer = _Timer(self.device)
        with timer("network"):
            full = self.network.flush()
        if full is None:
            return False
        out_rows, out = self._rows_of(full)
        if out_rows.numel():
            self._store(out_rows, out)
        self._segment(out_rows, out, timer)
        if rec is not None:
            for stage, t in timer.times.items():
                rec.timings[stage] = rec.timings.get(stage, 0.0) + t
            rec.num_updated += int(out_rows.numel())
            rec.num_instances = len(self.instance_fusion)
        return True

    def _segment(self, out_rows: Tensor, out: SegmentationOutput, timer: _Timer) -> None:
        """Cluster the network outputs at ``out_rows``, fuse instances and semantics."""
        if out_rows.numel() == 0:
            return
        cfg = self.config
        keys = self.scene.keys(out_rows)
        probs = torch.softmax(out.logits, dim=1)
        pred = probs.argmax(dim=1)
        with timer("clustering"):
            clusters = self.clusterer(self.scene.coords(out_rows), probs, out.embedding)
        with timer("fusion"):
            if self.selection.instances_per_frame:
                self.instance_fusion.reset()
            self.instance_fusion.update(keys, clusters.instance_ids, clusters.means, pred)
        with timer("semantic"):
            obs = probs
            if cfg.force_majority and self.selection.instance_majority:
                forced = self.instance_fusion.force_majority_labels(keys, pred)
                differ = forced != pred
                if bool(differ.any()):
                    obs = probs.clone()
                    obs[differ] = torch.nn.functional.one_hot(forced[differ], probs.shape[1]).to(probs.dtype)
            self.semantic_fusion.update(keys, obs)

    def _rows_of(self, out: SegmentationOutput) -> tuple[Tensor, SegmentationOutput]:
        rows = self.scene.rows_of_coords(out.coords)
        ok = rows >= 0
        if not bool(ok.all()):
            rows, out = rows[ok], take(out, torch.nonzero(ok).squeeze(1))
        return rows, out

    def _infer(self, rows: Tensor, coords: Tensor, feats: Tensor,
               complete: bool = False) -> tuple[Tensor, SegmentationOutput | None]:
        """Run the network; ``(updated rows [U], outputs at them)``. ``complete``: an
        incremental network holds nothing back (before a refresh, whose outputs are not used)."""
        if self.config.incremental:
            if rows.numel() == 0:
                full = self.network.flush() if complete else None
                return (rows, None) if full is None else self._rows_of(full)
            return self._rows_of(self.network.step(coords, feats, complete=complete))
        if rows.numel() == 0:
            return rows, None
        out, order = self.network.forward(coords, feats)
        return rows[order], out

    # ------------------------------------------------------------------ drift
    def _measure(self, rec: FrameRecord, updated: Tensor, refresh_out: SegmentationOutput | None,
                 estimate: SegmentationOutput | None = None) -> None:
        """Error against a full forward of the scene (the refresh's, when given) of the stored
        outputs (``all`` voxels that have one: a coarse lag may still hold new ones back;
        ``updated`` ones) and of the incremental network's own estimate at every site
        (``network``; ``estimate`` or queried now)."""
        cfg = self.config
        periodic = cfg.drift_every > 0 and self.frames % cfg.drift_every == 0
        after = cfg.drift_around_refresh and self._after_refresh
        if refresh_out is None and not (periodic or after):
            return
        if refresh_out is not None:
            rows, full = self._rows_of(refresh_out)
        else:
            full, order = self.reference.forward(self.scene.coords(), self.scene.features())
            rows = torch.arange(len(self.scene))[order]
        for g in (self._feat, self._logit):
            g.resize(len(self.scene))
        inc_f, inc_l = self._feat.data[rows], self._logit.data[rows]
        have = torch.from_numpy(~np.isnan(self.uncertainty[rows.numpy()]))
        err_all = approx_error(inc_f[have], full.features[have], inc_l[have], full.logits[have])
        pos = torch.full((len(self.scene),), -1, dtype=torch.int64)
        pos[rows] = torch.arange(rows.numel())
        upd = pos[updated]
        upd = upd[upd >= 0]
        err_upd = approx_error(inc_f[upd], full.features[upd], inc_l[upd], full.logits[upd])
        tag = "before_refresh" if refresh_out is not None else ("after_refresh" if after else "periodic")
        rec.drift[tag] = {"all": err_all, "updated": err_upd}
        if estimate is None and self.config.incremental:
            estimate = self.network.estimate()
        if estimate is not None:
            erows, est = self._rows_of(estimate)
            epos = pos[erows]
            ok = epos >= 0
            e = take(est, torch.nonzero(ok).squeeze(1))
            j = epos[ok]
            rec.drift[tag]["network"] = approx_error(e.features, full.features[j], e.logits, full.logits[j])

    # ------------------------------------------------------------- predictions
    def predictions(self, fill_label: int = 0) -> ScenePrediction:
        """Current semantic + instance predictions of every voxel of the scene."""
        keys = self.scene.keys()
        sem = self.semantic_fusion.labels(keys)
        if self.config.force_majority and self.selection.instance_majority:
            sem = self.instance_fusion.force_majority_labels(keys, sem)
        unknown = sem == IGNORE_INDEX
        sem = torch.where(unknown, torch.full_like(sem, fill_label), sem)
        inst = self.instance_fusion.instance_of(keys)
        g = self.instance_fusion.instances()
        ids, labels = g.ids, g.labels
        scores = torch.zeros(ids.numel(), dtype=torch.float64)
        if ids.numel():
            probs = self.semantic_fusion.probs(keys)
            slot = torch.full((int(ids.max()) + 1,), -1, dtype=torch.int64)
            slot[ids] = torch.arange(ids.numel())
            own = inst > 0
            j = slot[inst[own]]
            lab = labels[j].clamp(min=0)
            p = probs[own].gather(1, lab[:, None]).squeeze(1).double()
            s = torch.zeros(ids.numel(), dtype=torch.float64).index_add_(0, j, p)
            cnt = torch.bincount(j, minlength=ids.numel()).clamp(min=1)
            scores = s / cnt
        keep = labels != IGNORE_INDEX
        return ScenePrediction(
            grid=self.scene.grid.copy(),
            semantic=sem.numpy(),
            instance=inst.numpy(),
            instance_ids=ids[keep].numpy(),
            instance_labels=labels[keep].numpy(),
            instance_scores=scores[keep].numpy(),
            gt_semantic=self.scene.gt_semantic.copy(),
            gt_instance=self.scene.gt_instance.copy(),
            num_unpredicted=int(unknown.sum()),
        )
