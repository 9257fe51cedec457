"""Fusion of per-frame instances into a global instance set (INS-Conv Sec. 3.4).

Each global instance ``g`` stores its voxels (int64 keys, each voxel owned by at most one
instance), a mean embedding ``u_g``, a semantic label histogram over its voxels (each voxel
counted once, with its latest label) and its size ``N_g``. A frame brings current instances
``j = 1..K`` (voxel keys, per-voxel instance ids, mean embeddings ``u_j`` and per-voxel labels).

Similarity (paper, Sec. 3.4)::

    S(g, j) = (1 + O(g, j) / (2 N)) * exp(-||u_g - u_j||^2)

with ``O(g, j)`` the number of voxels of ``j`` currently owned by ``g`` and ``N`` the size of the
current instance ``j`` (``overlap_norm="current"``, the paper's definition) or of ``g``
(``overlap_norm="global"``).

Optional contact gate (``contact_radius = r``, not in the paper): ``j`` may only match a ``g``
that owns a voxel within ``r`` voxels (Chebyshev distance) of a voxel of ``j``; ``None`` (the
default) lets every ``g`` compete (the paper's rule). Under the paper's rule ``S > alpha`` holds
for any two instances whose mean embeddings are closer than ``sqrt(-ln alpha) = 0.66``, wherever
they are, so a network whose embeddings do not separate two look-alike objects of a room fuses
them although the per-frame clustering kept them apart by connectivity.
Optional adjacency merge (``merge_adjacent``, needs the contact gate; not in the paper): the
gate stops look-alike objects from fusing across a room but also leaves the pieces of one
object apart when a piece first appears beside, not over, its instance; with it, a global
instance near (within ``contact_radius`` of) a current instance is merged into that instance's
target when both carry the same majority label and ``exp(-||u_g - u_t||^2) > alpha``: the
spatial + embedding + label rule of the per-frame clustering, applied between instances.
The class defaults are the paper's rule; the shipped online config (conf/online/default.yaml)
turns on the gate (radius 1), the adjacency merge and ``release_unassigned=False``
(docs/ONLINE.md gives the measurements).
Voxel keys are those of :func:`insconv.sparse.coords.pack_keys` (neighbours by key arithmetic).

Rules of one :meth:`InstanceFusion.update`, in order:

1. Matching: pairs ``(g, j)`` with ``S > alpha`` are visited by decreasing ``S`` (ties: lower
   ``g``, then lower ``j``). An unassigned ``j`` takes a free ``g``. If ``g`` was already taken by
   ``j*`` this frame, ``j`` *joins* ``g`` when ``exp(-||u_j - u_j*||^2) > alpha`` (two pieces of
   one object seen this frame: current-instance merge); otherwise the pair is skipped and ``j``
   tries its next pair. A ``j`` left unassigned becomes a new global instance (when it overlaps
   an old instance this is a *split*: its voxels leave that instance).
2. Ownership: every voxel of a current instance is owned by that instance's target; the voxel's
   label in its instance histogram is replaced by its new label. Voxels given with instance id
   0 leave their instance when ``release_unassigned`` (the latest prediction says they are
   not part of one), otherwise they keep their owner (and get their new label).
3. Means: a target ``t`` fed by current instances ``J_t`` becomes the count-weighted mean
   ``(W u_t + sum_j n_j u_j) / (W + sum_j n_j)`` with ``W`` = the voxels of ``t`` not re-observed
   in ``J_t`` (voxels that leave an instance are assumed to carry its mean, so the means of
   instances that only lose voxels do not change).
4. Global merge: an instance that is no target this frame and whose voxels (counted before the
   frame) were taken by one target ``t`` in a fraction ``> merge_ratio`` is merged into ``t``:
   its remaining voxels, histogram and (size-weighted) mean move to ``t``. With
   ``merge_adjacent``, so is an instance that is no target, lies within ``contact_radius`` of a
   current instance with target ``t``, has ``t``'s majority label and a mean embedding with
   ``exp(-||u_g - u_t||^2) > alpha`` (ties: the nearest ``t`` in embedding, then the lower id).
5. Instances left with fewer than ``min_instance_size`` voxels are removed (their voxels freed).

Global ids are positive, increasing and never reused.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX
from insconv.incremental.growth import GrowBuffer, KeyRows
from insconv.online._keys import as_tensor, check_keys, query_keys
from insconv.sparse.coords import SPATIAL_BITS

PAPER_FUSION = {"contact_radius": None, "merge_adjacent": False, "release_unassigned": True}
"""Arguments that make :class:`InstanceFusion` follow the paper's rule (its class defaults),
whatever a configuration sets."""


def _at(values: GrowBuffer, rows: Tensor, fill: int) -> Tensor:
    """``values`` at ``rows [N]`` (int64), ``fill`` where a row is -1 (absent key)."""
    if values.n == 0:
        return torch.full_like(rows, fill)
    return torch.where(rows >= 0, values.data[rows.clamp(min=0)], fill)


@dataclass(frozen=True)
class FusionStep:
    """What one update did for ``K`` current instances.

    - ``assignment`` int64 ``[K]``: global id of current instance ``j`` (row ``j - 1``); 0 for an
      empty current instance or one whose target was removed.
    - ``created`` bool ``[K]``: the current instance started a new global instance.
    - ``merged``: ``{absorbed global id: id it was merged into}``.
    - ``removed``: global ids deleted for falling below ``min_instance_size``.
    """

    assignment: Tensor
    created: Tensor
    merged: dict[int, int] = field(default_factory=dict)
    removed: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class GlobalInstances:
    """Snapshot of the ``G`` live global instances (sorted by id).

    ``ids`` int64 ``[G]``; ``labels`` int64 ``[G]`` majority label (-100 when no voxel has a
    label); ``means`` float32 ``[G, D]``; ``sizes`` int64 ``[G]``; ``hists`` int64 ``[G, C]``;
    ``scores`` float32 ``[G]`` label purity = majority count / labelled voxels (0 when none).
    """

    ids: Tensor
    labels: Tensor
    means: Tensor
    sizes: Tensor
    hists: Tensor
    scores: Tensor


class InstanceFusion:
    """Global instance set across frames; see the module docstring for the rules.

    Args:
        alpha: match threshold on ``S`` (paper: 0.65); also the join threshold between two
            current instances that match the same global instance.
        num_classes: number of semantic classes ``C`` of the label histograms.
        overlap_norm: ``"current"`` (paper) or ``"global"``: whose size normalises ``O``.
        merge_ratio: in ``[0.5, 1)``; fraction of an instance's voxels taken by one target
            above which the instance is merged into it.
        release_unassigned: voxels updated with instance id 0 leave their instance.
        min_instance_size: instances smaller than this after an update are removed.
        contact_radius: voxels (Chebyshev) within which a global instance must own a voxel to
            be matched; None: no spatial gate (the paper).
        merge_adjacent: merge global instances near a current instance into its target (same
            label, close mean embedding); needs ``contact_radius``.
    """

    def __init__(
        self,
        alpha: float = 0.65,
        num_classes: int = 20,
        overlap_norm: str = "current",
        merge_ratio: float = 0.5,
        release_unassigned: bool = True,
        min_instance_size: int = 1,
        contact_radius: int | None = None,
        merge_adjacent: bool = False,
    ) -> None:
        if not 0.0 <= float(alpha):
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        if int(num_classes) < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if overlap_norm not in ("current", "global"):
            raise ValueError(f"overlap_norm must be 'current' or 'global', got {overlap_norm!r}")
        if not 0.5 <= float(merge_ratio) < 1.0:
            raise ValueError(f"merge_ratio must lie in [0.5, 1), got {merge_ratio}")
        if int(min_instance_size) < 1:
            raise ValueError(f"min_instance_size must be >= 1, got {min_instance_size}")
        if contact_radius is not None and int(contact_radius) < 0:
            raise ValueError(f"contact_radius must be >= 0 or None, got {contact_radius}")
        self.alpha = float(alpha)
        self.num_classes = int(num_classes)
        self.overlap_norm = overlap_norm
        self.merge_ratio = float(merge_ratio)
        self.release_unassigned = bool(release_unassigned)
        self.min_instance_size = int(min_instance_size)
        self.contact_radius = None if contact_radius is None else int(contact_radius)
        if merge_adjacent and self.contact_radius is None:
            raise ValueError("merge_adjacent needs a contact_radius (the distance that makes instances adjacent)")
        self.merge_adjacent = bool(merge_adjacent)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every instance and voxel."""
        self._dim: int | None = None
        self._next_id = 1
        self._rows = KeyRows()  # every voxel ever owned, in insertion order; owner 0 = none now
        self._owner = GrowBuffer((), torch.int64, "cpu")
        self._label = GrowBuffer((), torch.int64, "cpu")
        self._alloc(1)

    def nbytes(self) -> int:
        """Bytes of the state: key table, per-voxel owner / label buffers (allocated capacity)
        and the per-instance slots."""
        slots = sum(t.numel() * t.element_size() for t in (self._means, self._hist, self._size, self._alive))
        return self._rows.nbytes + self._owner.nbytes + self._label.nbytes + slots

    def _alloc(self, cap: int) -> None:
        d = self._dim or 0
        self._means = torch.zeros(cap, d, dtype=torch.float32)
        self._hist = torch.zeros(cap, self.num_classes, dtype=torch.int64)
        self._size = torch.zeros(cap, dtype=torch.int64)
        self._alive = torch.zeros(cap, dtype=torch.bool)

    def _grow(self, needed: int) -> None:
        cap = self._size.numel()
        if needed <= cap:
            return
        new_cap = max(needed, 2 * cap)
        old = (self._means, self._hist, self._size, self._alive)
        self._alloc(new_cap)
        self._means[:cap], self._hist[:cap], self._size[:cap], self._alive[:cap] = old

    def __len__(self) -> int:
        return int(self._alive.sum())

    @property
    def num_voxels(self) -> int:
        """Number of voxels owned by some instance."""
        return int((self._owner.data > 0).sum())

    # ---------------------------------------------------------------- queries
    def instance_of(self, keys) -> Tensor:
        """Global id (int64 ``[N]``, 0 = none) owning each voxel key ``[N]``."""
        k = query_keys(keys)
        return _at(self._owner, self._rows.find(k), 0)

    def _majority(self) -> Tensor:
        """Majority label per slot ``[cap]`` (lowest class on ties, -100 without labels)."""
        maj = self._hist.argmax(dim=1)
        return torch.where(self._hist.sum(dim=1) > 0, maj, torch.full_like(maj, IGNORE_INDEX))

    def instances(self) -> GlobalInstances:
        """Snapshot of the live instances, sorted by id."""
        ids = torch.nonzero(self._alive).squeeze(1)
        hists = self._hist[ids]
        labelled = hists.sum(dim=1)
        top = hists.max(dim=1).values if ids.numel() else labelled
        scores = torch.where(labelled > 0, top.float() / labelled.clamp(min=1).float(), 0.0)
        return GlobalInstances(
            ids, self._majority()[ids], self._means[ids].clone(), self._size[ids].clone(),
            hists.clone(), scores.to(torch.float32),
        )

    def voxels(self) -> tuple[Tensor, Tensor]:
        """All owned voxels: ``(keys [M] sorted, global ids [M])``."""
        keys, rows = self._rows.sorted()
        owner = self._owner.data[rows]
        owned = owner > 0
        return keys[owned], owner[owned]

    def force_majority_labels(self, keys, labels) -> Tensor:
        """Per-voxel labels ``[N]``: the owning instance's majority label where the voxel is
        owned (and that instance has labelled voxels), ``labels [N]`` elsewhere."""
        k = query_keys(keys)
        lab = as_tensor(labels, "labels").cpu()
        if lab.dtype.is_floating_point or lab.shape != k.shape or k.dim() != 1:
            raise ValueError(
                f"keys [N] and integer labels [N] must match, got {list(k.shape)} and "
                f"{list(lab.shape)} ({lab.dtype})"
            )
        owner = self.instance_of(k)
        maj = self._majority()[owner]
        use = (owner > 0) & (maj != IGNORE_INDEX)
        return torch.where(use, maj, lab.to(torch.int64))

    # ----------------------------------------------------------------- update
    def _check_update(self, keys, instance_ids, means, voxel_labels):
        k = check_keys(keys)
        n = k.numel()
        ids = as_tensor(instance_ids, "instance_ids").cpu()
        if ids.dtype.is_floating_point or ids.dtype == torch.bool or ids.shape != (n,):
            raise ValueError(
                f"instance_ids must be integer [N={n}], got {ids.dtype} {list(ids.shape)}"
            )
        ids = ids.to(torch.int64)
        u = as_tensor(means, "means").cpu()
        if not u.dtype.is_floating_point or u.dim() != 2:
            raise ValueError(f"means must be a float [K, D] tensor, got {u.dtype} {list(u.shape)}")
        u = u.to(torch.float32)
        if not bool(torch.isfinite(u).all()):
            raise ValueError("means contain non-finite values")
        kk = u.shape[0]
        if n and (int(ids.min()) < 0 or int(ids.max()) > kk):
            raise ValueError(
                f"instance_ids must lie in [0, K={kk}] (K = rows of means), got "
                f"[{int(ids.min())}, {int(ids.max())}]"
            )
        if self._dim is not None and u.shape[1] != self._dim and kk:
            raise ValueError(f"means must have D={self._dim} columns as before, got {u.shape[1]}")
        lab = as_tensor(voxel_labels, "voxel_labels").cpu()
        if lab.dtype.is_floating_point or lab.dtype == torch.bool or lab.shape != (n,):
            raise ValueError(
                f"voxel_labels must be integer [N={n}], got {lab.dtype} {list(lab.shape)}"
            )
        lab = lab.to(torch.int64)
        bad = ((lab < 0) | (lab >= self.num_classes)) & (lab != IGNORE_INDEX)
        if bool(bad.any()):
            raise ValueError(
                f"voxel_labels must lie in [0, {self.num_classes}) or be {IGNORE_INDEX}, "
                f"got {int(lab[bad][0])}"
            )
        return k, ids, u, lab

    def _contact(self, keys: Tensor, ids: Tensor, kk: int, cap: int) -> Tensor:
        """bool ``[cap, K]``: global slot ``g`` owns a voxel within ``contact_radius`` of a
        voxel of current instance ``j``."""
        r = self.contact_radius
        steps = torch.arange(-r, r + 1, dtype=torch.int64)
        delta = ((steps[:, None, None] << 2 * SPATIAL_BITS) + (steps[None, :, None] << SPATIAL_BITS)
                 + steps[None, None, :]).view(-1)
        member = ids > 0
        near = (keys[member][:, None] + delta[None, :]).view(-1)
        j = (ids[member] - 1).repeat_interleave(delta.numel())
        rows = self._rows.find(near)
        found = rows >= 0
        out = torch.zeros(cap, kk, dtype=torch.bool)
        out[self._owner.data[rows[found]], j[found]] = True
        out[0] = False  # voxels owned by no instance
        return out

    def _absorb(self, g: int, t: int) -> None:
        """Move instance ``g``'s voxels count, histogram and (size-weighted) mean into ``t``
        (the voxel table is remapped by the caller)."""
        r = float(self._size[g])
        if r > 0:
            s = float(self._size[t])
            self._means[t] = (s * self._means[t] + r * self._means[g]) / (s + r)
            self._hist[t] += self._hist[g]
            self._size[t] += self._size[g]
        self._hist[g] = 0
        self._size[g] = 0
        self._alive[g] = False

    def _adjacent_merges(self, contact: Tensor, tgt: Tensor, exclude: set[int]) -> dict[int, int]:
        """``{g: t}``: live instances ``g`` (not in ``exclude``) near a current instance with
        target ``t`` that share ``t``'s majority label and whose mean embedding is close to it."""
        g_idx, j_idx = torch.nonzero(contact, as_tuple=True)
        t_idx = tgt[1:][j_idx]
        ok = (t_idx > 0) & (g_idx != t_idx) & self._alive[g_idx]
        g_idx, t_idx = g_idx[ok], t_idx[ok]
        if g_idx.numel() == 0:
            return {}
        label = self._majority()
        d2 = ((self._means[g_idx] - self._means[t_idx]) ** 2).sum(dim=1)
        ok = (label[g_idx] == label[t_idx]) & (label[g_idx] >= 0) & (torch.exp(-d2) > self.alpha)
        out: dict[int, int] = {}
        for _, g, t in sorted(zip(d2[ok].tolist(), g_idx[ok].tolist(), t_idx[ok].tolist())):
            if g not in exclude and g not in out:
                out[g] = t
        return out

    def update(self, keys, instance_ids, means, voxel_labels) -> FusionStep:
        """Fuse one frame's instances (the five steps of the module docstring).

        Args:
            keys: int64 ``[N]`` unique keys of the voxels clustered this frame (all of them,
                including those with instance id 0).
            instance_ids: int ``[N]`` current instance per voxel, 0 = none, else ``1..K``.
            means: float ``[K, D]`` mean embedding of current instance ``j`` in row ``j - 1``.
            voxel_labels: int ``[N]`` semantic label per voxel (0..C-1, or -100).

        Returns:
            :class:`FusionStep`.
        """
        keys, ids, u, lab = self._check_update(keys, instance_ids, means, voxel_labels)
        kk = u.shape[0]
        if self._dim is None and kk:
            self._dim = int(u.shape[1])
            self._means = torch.zeros(self._size.numel(), self._dim, dtype=torch.float32)

        # voxels' previous owners and labels
        pos = self._rows.find(keys)
        found = pos >= 0
        old_owner = _at(self._owner, pos, 0)
        old_label = torch.where(old_owner > 0, _at(self._label, pos, IGNORE_INDEX), IGNORE_INDEX)
        n_j = torch.bincount(ids, minlength=kk + 1)[1:]
        contact = None
        if self.contact_radius is not None and kk and len(self._rows):
            contact = self._contact(keys, ids, kk, self._size.numel())  # [cap, K], owners before the frame

        tgt, is_new = self._match(ids, u, n_j, found & (ids > 0) & (old_owner > 0), old_owner, contact)
        size_before = self._size.clone()  # _match only grows the tables (new slots hold 0)
        new_owner = tgt[ids]
        if not self.release_unassigned:
            new_owner = torch.where(ids == 0, old_owner, new_owner)
        self._move_voxels(old_owner, old_label, new_owner, lab)
        self._update_means(tgt, u, n_j)
        merged = self._merge(old_owner, new_owner, tgt, size_before, contact)
        removed = self._remove_small()
        self._write_voxels(keys, pos, new_owner, lab, merged, removed)

        assignment = tgt[1:].clone()
        if removed and kk:
            assignment[~self._alive[assignment]] = 0
        return FusionStep(assignment, is_new, merged, removed)

    def _match(self, ids: Tensor, u: Tensor, n_j: Tensor, pair: Tensor, old_owner: Tensor,
               contact: Tensor | None) -> tuple[Tensor, Tensor]:
        """Step 1: the target of every current instance (a matched global id or a new one).

        ``pair`` bool ``[N]``: voxels of a current instance owned before. Returns ``tgt`` int64
        ``[K + 1]`` (``tgt[j]`` for current instance ``j``, ``tgt[0] = 0``) and ``is_new`` bool
        ``[K]``; grows the tables for the new ids and marks them alive."""
        kk = u.shape[0]
        cap = self._size.numel()
        target = [0] * kk
        created = [False] * kk
        alive_ids = torch.nonzero(self._alive).squeeze(1)
        if kk and alive_ids.numel():
            overlap = torch.zeros(cap, kk, dtype=torch.float32)
            overlap.index_put_(
                (old_owner[pair], ids[pair] - 1), torch.ones(int(pair.sum())), accumulate=True
            )
            overlap = overlap[alive_ids]
            d2 = ((self._means[alive_ids].unsqueeze(1) - u.unsqueeze(0)) ** 2).sum(dim=2)
            if self.overlap_norm == "current":
                norm = n_j.clamp(min=1).to(torch.float32).unsqueeze(0)
            else:
                norm = self._size[alive_ids].clamp(min=1).to(torch.float32).unsqueeze(1)
            sim = (1.0 + overlap / (2.0 * norm)) * torch.exp(-d2)
            sim[:, n_j == 0] = -1.0
            if contact is not None:
                sim[~contact[alive_ids]] = -1.0
            rows, cols = torch.nonzero(sim > self.alpha, as_tuple=True)
            cand = sorted(
                zip((-sim[rows, cols]).tolist(), alive_ids[rows].tolist(), cols.tolist())
            )
            primary: dict[int, int] = {}
            for _, g, j in cand:
                if target[j]:
                    continue
                if g not in primary:
                    primary[g] = j
                    target[j] = g
                else:
                    js = primary[g]
                    if float(torch.exp(-((u[j] - u[js]) ** 2).sum())) > self.alpha:
                        target[j] = g
        for j in range(kk):
            if not target[j] and int(n_j[j]) > 0:
                target[j] = self._next_id
                created[j] = True
                self._next_id += 1
        self._grow(self._next_id)
        tgt = torch.tensor([0, *target], dtype=torch.int64)
        is_new = torch.tensor(created, dtype=torch.bool)
        if is_new.any():
            self._alive[tgt[1:][is_new]] = True
        return tgt, is_new

    def _move_voxels(self, old_owner: Tensor, old_label: Tensor, new_owner: Tensor, lab: Tensor) -> None:
        """Step 2: sizes and label histograms follow the voxels from their old to their new owner."""
        had = old_owner > 0
        self._size.index_put_((old_owner[had],), torch.full((int(had.sum()),), -1), accumulate=True)
        v = had & (old_label != IGNORE_INDEX)
        self._hist.index_put_(
            (old_owner[v], old_label[v]), torch.full((int(v.sum()),), -1), accumulate=True
        )
        has = new_owner > 0
        self._size.index_put_((new_owner[has],), torch.ones(int(has.sum()), dtype=torch.int64), accumulate=True)
        v = has & (lab != IGNORE_INDEX)
        self._hist.index_put_(
            (new_owner[v], lab[v]), torch.ones(int(v.sum()), dtype=torch.int64), accumulate=True
        )

    def _update_means(self, tgt: Tensor, u: Tensor, n_j: Tensor) -> None:
        """Step 3: each target's mean becomes the count-weighted mean of its old mean (over the
        voxels it kept) and the means of the current instances it took."""
        if u.shape[0] == 0:
            return
        cap = self._size.numel()
        valid = n_j > 0
        tj, nj = tgt[1:][valid], n_j[valid].to(torch.float32)
        sum_n = torch.zeros(cap, dtype=torch.float32).index_add_(0, tj, nj)
        sum_u = torch.zeros(cap, u.shape[1], dtype=torch.float32).index_add_(
            0, tj, u[valid] * nj.unsqueeze(1)
        )
        ts = torch.unique(tj)
        w = (self._size[ts].to(torch.float32) - sum_n[ts]).clamp(min=0).unsqueeze(1)
        self._means[ts] = (w * self._means[ts] + sum_u[ts]) / (w + sum_n[ts].unsqueeze(1))

    def _merge(self, old_owner: Tensor, new_owner: Tensor, tgt: Tensor, size_before: Tensor,
               contact: Tensor | None) -> dict[int, int]:
        """Step 4: ``{g: t}``, the instances absorbed into a target this frame (most of their
        voxels moved to it, or adjacent and alike when ``merge_adjacent``); absorbs them."""
        cap = self._size.numel()
        target = tgt[1:].tolist()
        merged: dict[int, int] = {}
        moved = (old_owner > 0) & (new_owner > 0) & (old_owner != new_owner)
        if moved.any():
            targets = set(target)
            code = old_owner[moved] * cap + new_owner[moved]
            codes, counts = torch.unique(code, return_counts=True)
            best: dict[int, tuple[int, int]] = {}
            for c, cnt in zip(codes.tolist(), counts.tolist()):
                g, t = divmod(c, cap)
                if g in targets or t not in targets:
                    continue
                if g not in best or cnt > best[g][0]:  # codes ascend: ties keep the lower t
                    best[g] = (cnt, t)
            for g in sorted(best):
                cnt, t = best[g]
                if cnt > self.merge_ratio * int(size_before[g]):
                    merged[g] = t
        if self.merge_adjacent and contact is not None:
            for g, t in self._adjacent_merges(contact, tgt, set(target) | set(merged)).items():
                merged.setdefault(g, t)
        for g in sorted(merged):
            self._absorb(g, merged[g])
        return merged

    def _remove_small(self) -> list[int]:
        """Step 5: the ids of the live instances left with fewer than ``min_instance_size``
        voxels, removed."""
        small = torch.nonzero(self._alive & (self._size < self.min_instance_size)).squeeze(1)
        if small.numel():
            self._alive[small] = False
            self._hist[small] = 0
            self._size[small] = 0
        return small.tolist()

    def _write_voxels(self, keys: Tensor, pos: Tensor, new_owner: Tensor, lab: Tensor,
                      merged: dict[int, int], removed: list[int]) -> None:
        """The voxel table after the frame: the clustered voxels' owners and labels (voxels left
        without an owner stay with owner 0), then every owner renamed by the merges (``g -> t``)
        and the removals (``-> 0``)."""
        found = pos >= 0
        self._owner.data[pos[found]] = new_owner[found]
        self._label.data[pos[found]] = lab[found]
        ins = ~found & (new_owner > 0)
        if bool(ins.any()):
            self._rows.add(keys[ins])
            self._owner.append(new_owner[ins])
            self._label.append(lab[ins])
        if merged or removed:
            remap = torch.arange(self._size.numel(), dtype=torch.int64)
            for g in sorted(merged):
                remap[g] = merged[g]
            remap[torch.tensor(removed, dtype=torch.int64)] = 0
            self._owner.data[:] = remap[self._owner.data]
