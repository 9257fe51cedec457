"""Export and read back predictions in the ScanNet benchmark submission format.

Semantic (``<out>/<scene>.txt``): one NYU40 label id per line, one line per mesh vertex.

Instance (``<out>/<scene>.txt`` + ``<out>/<mask_dir>/<scene>_<k:03d>.txt``): the scene file
lists one predicted instance per line as ``<mask path relative to out> <NYU40 label id>
<confidence>``; each mask file holds one ``0``/``1`` per vertex.

Predictions are given per mesh vertex with ScanNet-20 class indices (0..19); the writers map
them to NYU40 ids with :data:`SCANNET20_TO_NYU40` and the readers map them back.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from insconv.data.labels import IGNORE_INDEX

SCANNET20_TO_NYU40 = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
_NYU40_TO_SCANNET20 = np.full(41, IGNORE_INDEX, dtype=np.int64)
_NYU40_TO_SCANNET20[list(SCANNET20_TO_NYU40)] = np.arange(len(SCANNET20_TO_NYU40))


def _check_scene(scene: str) -> str:
    if not isinstance(scene, str) or not scene or any(c in scene for c in "/\\ \t\n") or scene in (".", ".."):
        raise ValueError(f"scene must be a non-empty name without separators or spaces, got {scene!r}")
    return scene


def _int_array(x, name: str, ndim: int = 1) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x)
    if a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {list(a.shape)}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def scannet20_to_nyu40(labels) -> np.ndarray:
    """Map ScanNet-20 indices ``[V]`` (0..19) to NYU40 ids; any other value raises."""
    a = _int_array(labels, "labels")
    bad = (a < 0) | (a >= len(SCANNET20_TO_NYU40))
    if bad.any():
        raise ValueError(
            f"labels must be ScanNet-20 indices in [0, 20), got {int(a[bad][0])} "
            f"(at index {int(np.flatnonzero(bad)[0])})"
        )
    return np.asarray(SCANNET20_TO_NYU40, dtype=np.int64)[a]


def nyu40_to_scannet20(ids) -> np.ndarray:
    """Map NYU40 ids ``[V]`` to ScanNet-20 indices; ids outside the 20 classes give -100."""
    a = _int_array(ids, "ids")
    out = np.full(a.shape, IGNORE_INDEX, dtype=np.int64)
    ok = (a >= 0) & (a <= 40)
    out[ok] = _NYU40_TO_SCANNET20[a[ok]]
    return out


def write_semantic_submission(out_dir, scene: str, labels) -> Path:
    """Write ``<out_dir>/<scene>.txt`` from per-vertex ScanNet-20 labels ``[V]``; returns it."""
    _check_scene(scene)
    ids = scannet20_to_nyu40(labels)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{scene}.txt"
    path.write_text("".join(f"{i}\n" for i in ids.tolist()))
    return path


def _read_ints(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"{what} file not found: {path}")
    tokens = path.read_text().split()
    try:
        return np.asarray([int(t) for t in tokens], dtype=np.int64)
    except ValueError as err:
        raise ValueError(f"{what} file {path} must hold one integer per line: {err}") from None


def read_semantic_submission(path, num_vertices: int | None = None, nyu40: bool = False) -> np.ndarray:
    """Read a semantic submission file: ScanNet-20 labels ``[V]`` (or raw NYU40 ids).

    Raises ``ValueError`` for a missing file, a non-integer line or (with ``num_vertices``) a
    wrong line count.
    """
    path = Path(path)
    ids = _read_ints(path, "semantic submission")
    if num_vertices is not None and ids.size != int(num_vertices):
        raise ValueError(f"{path}: expected {num_vertices} vertex labels, got {ids.size}")
    return ids if nyu40 else nyu40_to_scannet20(ids)


def write_instance_submission(
    out_dir, scene: str, masks, labels, scores, mask_dir: str = "pred_mask"
) -> Path:
    """Write an instance submission for one scene; returns the path of ``<scene>.txt``.
    Masks are listed by decreasing confidence (ties in the given order): the official script
    visits them in file order, and with this order its AP equals :mod:`insconv.metrics.instance_ap`'s.

    Args:
        out_dir: output folder (created).
        scene: scene name, e.g. ``scene0707_00``.
        masks: bool/0-1 ``[K, V]`` one row per predicted instance over the mesh vertices.
        labels: ScanNet-20 class index per instance ``[K]``.
        scores: finite confidence per instance ``[K]``.
        mask_dir: sub-folder of ``out_dir`` for the mask files.
    """
    _check_scene(scene)
    if not mask_dir or Path(mask_dir).is_absolute() or ".." in Path(mask_dir).parts:
        raise ValueError(f"mask_dir must be a relative folder name inside out_dir, got {mask_dir!r}")
    m = np.asarray(masks.detach().cpu().numpy() if hasattr(masks, "detach") else masks)
    if m.ndim != 2:
        raise ValueError(f"masks must have shape [K, V], got {list(m.shape)}")
    if m.dtype != np.bool_:
        if m.size and not np.isin(m, (0, 1)).all():
            raise ValueError("masks must be boolean or hold only 0 and 1")
        m = m.astype(bool)
    k = m.shape[0]
    nyu = scannet20_to_nyu40(labels)
    s = np.asarray(scores.detach().cpu().numpy() if hasattr(scores, "detach") else scores, dtype=np.float64)
    if nyu.shape != (k,) or s.shape != (k,):
        raise ValueError(
            f"masks [K={k}, V], labels [K] and scores [K] must match, got labels "
            f"{list(nyu.shape)} and scores {list(s.shape)}"
        )
    if not np.isfinite(s).all():
        raise ValueError("scores must be finite")
    order = np.argsort(-s, kind="stable")
    m, nyu, s = m[order], nyu[order], s[order]
    out = Path(out_dir)
    (out / mask_dir).mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(k):
        rel = f"{mask_dir}/{scene}_{i:03d}.txt"
        (out / rel).write_text("".join("1\n" if v else "0\n" for v in m[i].tolist()))
        lines.append(f"{rel} {int(nyu[i])} {float(s[i])!r}\n")
    path = out / f"{scene}.txt"
    path.write_text("".join(lines))
    return path


def read_instance_submission(
    path, num_vertices: int | None = None, nyu40: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read an instance submission ``<scene>.txt`` and its mask files.

    Returns ``(masks bool [K, V], labels int64 [K] (ScanNet-20, or NYU40 with nyu40=True),
    scores float64 [K])``. Mask paths are relative to the scene file's folder. Raises
    ``ValueError`` for a malformed line, a missing mask file, a mask value other than 0/1 or
    masks of different (or, with ``num_vertices``, wrong) lengths.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"instance submission file not found: {path}")
    masks, labels, scores = [], [], []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 3:
            raise ValueError(f"{path}:{n}: expected '<mask file> <label id> <confidence>', got {line!r}")
        try:
            label, score = int(parts[1]), float(parts[2])
        except ValueError:
            raise ValueError(f"{path}:{n}: label id must be an int and confidence a float, got {line!r}") from None
        if not math.isfinite(score):
            raise ValueError(f"{path}:{n}: confidence must be finite, got {parts[2]}")
        mask = _read_ints(path.parent / parts[0], f"{path}:{n} mask")
        if mask.size and not np.isin(mask, (0, 1)).all():
            raise ValueError(f"{path}:{n}: mask file {parts[0]} must hold only 0 and 1")
        if masks and mask.size != masks[0].size:
            raise ValueError(f"{path}:{n}: mask {parts[0]} has {mask.size} vertices, expected {masks[0].size}")
        if num_vertices is not None and mask.size != int(num_vertices):
            raise ValueError(f"{path}:{n}: mask {parts[0]} has {mask.size} vertices, expected {num_vertices}")
        masks.append(mask.astype(bool))
        labels.append(label)
        scores.append(score)
    v = masks[0].size if masks else int(num_vertices or 0)
    m = np.stack(masks) if masks else np.zeros((0, v), dtype=bool)
    lab = np.asarray(labels, dtype=np.int64)
    return m, (lab if nyu40 else nyu40_to_scannet20(lab)), np.asarray(scores, dtype=np.float64)


def masks_from_instance_ids(instance_ids) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex instance ids ``[V]`` (0 = none) -> ``(masks bool [K, V], ids [K])``, ids sorted."""
    a = _int_array(instance_ids, "instance_ids")
    if a.size and a.min() < 0:
        raise ValueError("instance_ids must be >= 0 (0 = no instance)")
    ids = np.unique(a[a > 0])
    return a[None, :] == ids[:, None], ids
