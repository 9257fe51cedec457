"""Instance clustering of voxels from semantic predictions and instance embeddings.

Voxels of thing classes are nodes of a graph whose edges join spatial neighbours (6- or
26-connectivity, never across the batch column) that carry the same semantic label and whose
embeddings are closer than ``embed_threshold`` (Euclidean). Connected components of that graph
with at least ``min_size`` voxels are the instances. The same function serves offline
evaluation (whole scene) and the online pipeline (``mask`` = the voxels updated this frame:
only masked voxels are nodes, so unmasked voxels neither join nor bridge instances).

Instance ids are ``1..K`` in the order of each instance's lowest voxel row; row ``k - 1`` of the
per-instance outputs describes instance ``k``. Everything is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX
from insconv.online._keys import as_tensor
from insconv.sparse.coords import CoordIndex, check_coords, pack_keys

EDGE_QUERY_ROWS = 1 << 14
"""Neighbour queries per lookup when building the graph: a frame's few hundred updated voxels
query all half-offsets at once (one lookup instead of 13), a whole scene one offset at a time."""
STUFF_CLASSES = (0, 1)  # ScanNet-20 wall, floor


def _half_offsets(connectivity: int) -> list[tuple[int, int, int]]:
    """One offset of each +/- pair of the 6- or 26-neighbourhood (edges are symmetric)."""
    if connectivity == 6:
        return [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
    offs = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) > (0, 0, 0):
                    offs.append((dx, dy, dz))
    return offs


@dataclass(frozen=True)
class Clusters:
    """Result of :func:`cluster_instances` for ``N`` voxels and ``K`` instances.

    - ``instance_ids`` int64 ``[N]``: 0 = no instance, else ``1..K``.
    - ``labels`` int64 ``[K]``: semantic class of each instance (one class per instance).
    - ``means`` float32 ``[K, D]``: mean embedding of each instance.
    - ``sizes`` int64 ``[K]``: voxel count of each instance.
    - ``scores`` float32 ``[K]``: confidence, the mean probability of the instance's class
      over its voxels (1.0 when only hard labels were given).
    """

    instance_ids: Tensor
    labels: Tensor
    means: Tensor
    sizes: Tensor
    scores: Tensor

    @property
    def num_instances(self) -> int:
        return int(self.labels.numel())


def _semantic(semantic, n: int) -> tuple[Tensor, Tensor | None]:
    """Split ``semantic`` into hard labels ``[N]`` and optional probabilities ``[N, C]``."""
    s = as_tensor(semantic, "semantic")
    if s.dtype.is_floating_point:
        if s.dim() != 2 or s.shape[0] != n:
            raise ValueError(
                f"semantic probabilities must have shape [N={n}, C], got {list(s.shape)}"
            )
        if s.shape[1] == 0:
            raise ValueError("semantic probabilities must have at least one class column")
        probs = s.to(torch.float32)
        if not bool(torch.isfinite(probs).all()):
            raise ValueError("semantic probabilities contain non-finite values")
        return probs.argmax(dim=1), probs
    if s.dtype == torch.bool or s.dtype.is_complex:
        raise ValueError(f"semantic must be int labels [N] or float probabilities [N, C], got {s.dtype}")
    if s.dim() != 1 or s.shape[0] != n:
        raise ValueError(f"semantic labels must have shape [N={n}], got {list(s.shape)}")
    labels = s.to(torch.int64)
    bad = (labels < 0) & (labels != IGNORE_INDEX)
    if bool(bad.any()):
        raise ValueError(f"semantic labels must be >= 0 or {IGNORE_INDEX} (ignore), got {int(labels[bad][0])}")
    return labels, None


def _mask(mask, n: int, device: torch.device) -> Tensor:
    """Normalise ``mask`` (None, bool ``[N]`` or int row indices) to a bool ``[N]`` tensor."""
    if mask is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    m = as_tensor(mask, "mask").to(device)
    if m.dtype == torch.bool:
        if m.shape != (n,):
            raise ValueError(f"bool mask must have shape [N={n}], got {list(m.shape)}")
        return m
    if m.dtype.is_floating_point or m.dtype.is_complex or m.dim() != 1:
        raise ValueError("mask must be a bool [N] tensor or a 1-D integer tensor of row indices")
    m = m.to(torch.int64)
    if m.numel() and (int(m.min()) < 0 or int(m.max()) >= n):
        raise ValueError(f"mask row indices must lie in [0, {n}), got [{int(m.min())}, {int(m.max())}]")
    out = torch.zeros(n, dtype=torch.bool, device=device)
    out[m] = True
    return out


def _check_settings(embed_threshold: float, min_size: int, connectivity: int) -> None:
    """Raise ``ValueError`` naming the first clustering setting out of range."""
    if connectivity not in (6, 26):
        raise ValueError(f"connectivity must be 6 or 26, got {connectivity}")
    if not float(embed_threshold) > 0:
        raise ValueError(f"embed_threshold must be > 0, got {embed_threshold}")
    if int(min_size) < 1:
        raise ValueError(f"min_size must be >= 1, got {min_size}")


def cluster_instances(
    coords,
    semantic,
    embeddings,
    *,
    mask=None,
    embed_threshold: float = 0.5,
    min_size: int = 50,
    connectivity: int = 26,
    stuff_classes: tuple[int, ...] | list[int] = STUFF_CLASSES,
) -> Clusters:
    """Cluster thing-class voxels into instances.

    Args:
        coords: int ``[N, 4]`` unique voxel coordinates ``(batch, x, y, z)``.
        semantic: int labels ``[N]`` (ignore = -100) or float probabilities ``[N, C]``
            (labels = argmax, scores from the probabilities).
        embeddings: float ``[N, D]`` instance embeddings.
        mask: optional bool ``[N]`` or int row indices: only these voxels are clustered.
        embed_threshold: neighbours join when ``||e_a - e_b|| < embed_threshold``.
        min_size: components with fewer voxels are dropped (id 0).
        connectivity: 6 (faces) or 26 (faces, edges, corners).
        stuff_classes: classes never clustered (ScanNet-20 wall and floor by default).

    Returns:
        :class:`Clusters` with ``instance_ids [N]`` and per-instance ``labels``, ``means``,
        ``sizes``, ``scores``.
    """
    _check_settings(embed_threshold, min_size, connectivity)
    c = check_coords(as_tensor(coords, "coords"))
    n = c.shape[0]
    device = c.device
    labels, probs = _semantic(semantic, n)
    labels = labels.to(device)
    e = as_tensor(embeddings, "embeddings")
    if not e.dtype.is_floating_point or e.dim() != 2 or e.shape[0] != n:
        raise ValueError(f"embeddings must be a float [N={n}, D] tensor, got {e.dtype} {list(e.shape)}")
    e = e.to(device=device, dtype=torch.float32)
    if not bool(torch.isfinite(e).all()):
        raise ValueError("embeddings contain non-finite values")
    d = e.shape[1]
    keys = pack_keys(c)
    if n > 1 and torch.unique(keys).numel() != n:
        raise ValueError("coords contain duplicate rows; clustering needs unique voxels")

    sel = _mask(mask, n, device) & (labels != IGNORE_INDEX)
    for s in stuff_classes:
        sel &= labels != int(s)
    rows = torch.nonzero(sel).squeeze(1)
    m = rows.numel()
    ids = torch.zeros(n, dtype=torch.int64, device=device)

    def _empty() -> Clusters:
        return Clusters(
            ids,
            torch.zeros(0, dtype=torch.int64, device=device),
            torch.zeros(0, d, dtype=torch.float32, device=device),
            torch.zeros(0, dtype=torch.int64, device=device),
            torch.zeros(0, dtype=torch.float32, device=device),
        )

    if m == 0:
        return _empty()
    sc, sl, se = c[rows], labels[rows], e[rows]
    index = CoordIndex(sc)
    thr2 = float(embed_threshold) ** 2
    local = torch.arange(m, device=device)
    shifts = torch.tensor([(0, *o) for o in _half_offsets(connectivity)], dtype=torch.int32, device=device)
    src, dst = [], []
    for group in shifts.split(max(1, EDGE_QUERY_ROWS // m)):  # few voxels: all offsets in one lookup
        nb = index.lookup((sc[:, None, :] + group[None]).view(-1, 4))  # [m * G], voxel-major
        a = local.repeat_interleave(group.shape[0])
        ok = nb >= 0
        a, b = a[ok], nb[ok]
        ok = sl[a] == sl[b]
        a, b = a[ok], b[ok]
        ok = ((se[a] - se[b]) ** 2).sum(dim=1) < thr2
        src.append(a[ok])
        dst.append(b[ok])
    a = torch.cat(src).cpu().numpy()
    b = torch.cat(dst).cpu().numpy()
    graph = coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(m, m)).tocsr()
    _, comp = connected_components(graph, directed=False)
    comp = torch.as_tensor(comp.astype(np.int64), device=device)

    ncomp = int(comp.max()) + 1
    size = torch.bincount(comp, minlength=ncomp)
    first = torch.full((ncomp,), m, dtype=torch.int64, device=device)
    first = first.scatter_reduce(0, comp, local, reduce="amin")
    keep = size >= int(min_size)
    if not bool(keep.any()):
        return _empty()
    kept = torch.nonzero(keep).squeeze(1)
    kept = kept[torch.argsort(first[kept])]  # order instances by their lowest voxel row
    remap = torch.zeros(ncomp, dtype=torch.int64, device=device)
    remap[kept] = torch.arange(1, kept.numel() + 1, device=device)
    local_ids = remap[comp]
    ids[rows] = local_ids

    k = kept.numel()
    inst = local_ids[local_ids > 0] - 1
    vox = local[local_ids > 0]
    sizes = size[kept]
    means = torch.zeros(k, d, dtype=torch.float32, device=device).index_add_(0, inst, se[vox])
    means /= sizes.unsqueeze(1).to(torch.float32)
    inst_labels = sl[first[kept]]
    if probs is None:
        scores = torch.ones(k, dtype=torch.float32, device=device)
    else:
        p = probs.to(device)[rows[vox], sl[vox]]
        scores = torch.zeros(k, dtype=torch.float32, device=device).index_add_(0, inst, p)
        scores /= sizes.to(torch.float32)
    return Clusters(ids, inst_labels, means, sizes, scores)


class InstanceClusterer:
    """Configured :func:`cluster_instances` (plain-primitive constructor for ``_target_``)."""

    def __init__(
        self,
        embed_threshold: float = 0.5,
        min_size: int = 50,
        connectivity: int = 26,
        stuff_classes: tuple[int, ...] | list[int] = STUFF_CLASSES,
    ) -> None:
        _check_settings(embed_threshold, min_size, connectivity)
        self.embed_threshold = float(embed_threshold)
        self.min_size = int(min_size)
        self.connectivity = int(connectivity)
        self.stuff_classes = tuple(int(s) for s in stuff_classes)

    def __call__(self, coords, semantic, embeddings, mask=None) -> Clusters:
        """See :func:`cluster_instances`."""
        return cluster_instances(
            coords,
            semantic,
            embeddings,
            mask=mask,
            embed_threshold=self.embed_threshold,
            min_size=self.min_size,
            connectivity=self.connectivity,
            stuff_classes=self.stuff_classes,
        )
