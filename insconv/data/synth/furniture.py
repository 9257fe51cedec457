"""Sweet Home 3D furniture as labelled, metric, Z-up meshes, and the catalog of them.

Each item (:mod:`insconv.data.synth.catalog`) is loaded with trimesh, rotated by its
``modelRotation``, scaled to the catalog width x height x depth (cm, in the model's Y-up frame)
and converted to our local frame:

    x = width, y = depth with the model's front facing -y, z = height (up),
    centred at x = y = 0, bottom at z = 0, metres.

Processed meshes are cached as ``.npz`` files (one per item) under ``cache_dir``.
"""

from __future__ import annotations

import fnmatch
import hashlib
import io
import os
import posixpath
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from insconv.data.labels import SCANNET20_CLASSES, class_index
from insconv.data.synth.catalog import (
    DEFAULT_CATALOG_DIR,
    CatalogItem,
    MappingRule,
    default_catalog_paths,
    load_mapping,
    map_item,
    read_catalog,
)

DEFAULT_CACHE_DIR = "~/.cache/insconv/furniture"
PROCESS_VERSION = 1  # bump when the mesh processing changes: invalidates cached npz files

# Sweet Home 3D (x right, y up, z towards the viewer = model front) -> ours (x, y, z up):
# (x, y, z) -> (x, -z, y); a proper rotation, the model front ends up facing -y.
_YUP_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Fallback colour per catalog category, for model parts without material colour.
CATEGORY_PALETTE: dict[str, tuple[int, int, int]] = {
    "bathroom": (225, 228, 232),
    "bedroom": (176, 142, 108),
    "kitchen": (200, 196, 186),
    "living room": (150, 112, 84),
    "office": (120, 124, 130),
    "doors and windows": (196, 170, 130),
    "miscellaneous": (160, 150, 140),
}
_DEFAULT_COLOR = (150, 150, 150)


# ----------------------------------------------------------------------------- meshes


@dataclass
class FurnitureMesh:
    """A processed model in the local frame (see module docstring).

    vertices float32 [V,3] metres; faces int64 [F,3]; face_colors uint8 [F,3] RGB.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray
    key: str = ""

    @property
    def extent(self) -> np.ndarray:
        """float64 [3] axis-aligned size (x, y, z) of the vertices, metres."""
        return (self.vertices.max(0) - self.vertices.min(0)).astype(np.float64)


def _zip_resolver(zf: zipfile.ZipFile, base: str):
    """A trimesh resolver reading MTL / textures relative to the OBJ inside an open zip."""
    from trimesh.resolvers import Resolver  # heavy import, on first use

    class _ZipResolver(Resolver):
        def __init__(self, zf: zipfile.ZipFile, base: str):
            self.zf, self.base = zf, base
            self._lower: dict[str, str] | None = None

        def get(self, name: str) -> bytes:
            p = posixpath.normpath(posixpath.join(self.base, str(name).replace("\\", "/").lstrip("/")))
            try:
                return self.zf.read(p)
            except KeyError:
                if self._lower is None:
                    self._lower = {n.lower(): n for n in self.zf.namelist()}
                if p.lower() in self._lower:
                    return self.zf.read(self._lower[p.lower()])
                # some exporters reference textures by file name only
                tail = posixpath.basename(p).lower()
                for low, real in self._lower.items():
                    if low.startswith(self.base.lower()) and posixpath.basename(low) == tail:
                        return self.zf.read(real)
                raise

        def get_base(self) -> str:
            return self.base

        def namespaced(self, namespace: str):
            return _ZipResolver(self.zf, posixpath.join(self.base, namespace))

        def keys(self):
            return self.zf.namelist()

        def write(self, name, data):  # pragma: no cover - the loader only reads
            raise NotImplementedError

    return _ZipResolver(zf, base)


def _texture_colors(mat, uv: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    img = getattr(mat, "image", None)
    if img is None or uv is None or len(uv) == 0 or uv.shape[0] <= faces.max(initial=-1):
        return None
    arr = np.asarray(img.convert("RGB"), dtype=np.float32)
    h, w = arr.shape[:2]
    fuv = uv[faces]  # [F,3,2]
    samples = np.concatenate([fuv, fuv.mean(1, keepdims=True)], axis=1)  # vertices + centroid
    u = np.mod(samples[..., 0], 1.0)
    v = np.mod(samples[..., 1], 1.0)
    px = np.clip((u * w).astype(np.int64), 0, w - 1)
    py = np.clip(((1.0 - v) * h).astype(np.int64), 0, h - 1)
    return arr[py, px].mean(1)  # [F,3]


def _part_colors(geom, fallback: tuple[int, int, int]) -> np.ndarray:
    """float32 [F,3] colours 0..255 of one trimesh part: texture samples, else Kd, else fallback."""
    faces = np.asarray(geom.faces)
    visual = geom.visual
    mat = getattr(visual, "material", None)
    if mat is not None:
        uv = getattr(visual, "uv", None)
        tex = _texture_colors(mat, None if uv is None else np.asarray(uv), faces)
        if tex is not None:
            return tex
        kd = getattr(mat, "diffuse", None)
        if kd is None and hasattr(mat, "main_color"):
            kd = mat.main_color
        if kd is not None:
            return np.broadcast_to(np.asarray(kd, np.float32)[:3], (len(faces), 3)).copy()
    return np.broadcast_to(np.asarray(fallback, np.float32), (len(faces), 3)).copy()


def process_model(item: CatalogItem, zf: zipfile.ZipFile | None = None) -> FurnitureMesh:
    """Load an item's OBJ from its catalog and normalise it (rotation, Z-up, size, floor).

    Raises ValueError naming the catalog, item and model for a missing / unreadable model.
    """
    import trimesh  # heavy import, only needed when a model is (re)processed

    where = f"{item.catalog}: item #{item.index} ({item.name!r}), model {item.model!r}"
    own = zf is None
    if own:
        try:
            zf = zipfile.ZipFile(item.catalog)
        except (zipfile.BadZipFile, OSError) as e:
            raise ValueError(f"{where}: cannot open catalog: {e}") from None
    try:
        try:
            data = zf.read(item.model)
        except KeyError:
            raise ValueError(f"{where}: model file is not in the archive") from None
        try:
            scene = trimesh.load(
                io.BytesIO(data),
                file_type="obj",
                resolver=_zip_resolver(zf, posixpath.dirname(item.model)),
                force="scene",
                process=False,
            )
            parts = scene.dump()
        except Exception as e:  # trimesh raises many kinds of errors for corrupt OBJ
            raise ValueError(f"{where}: cannot parse OBJ: {type(e).__name__}: {e}") from None
    finally:
        if own:
            zf.close()
    fallback = CATEGORY_PALETTE.get(item.category.lower(), _DEFAULT_COLOR)
    verts, faces, cols = [], [], []
    off = 0
    for g in parts:
        if not hasattr(g, "faces") or len(g.faces) == 0:
            continue
        v = np.asarray(g.vertices, dtype=np.float64)
        f = np.asarray(g.faces, dtype=np.int64)
        c = _part_colors(g, fallback)
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        verts.append(v)
        faces.append(f[keep] + off)
        cols.append(c[keep])
        off += len(v)
    if not faces or sum(len(f) for f in faces) == 0:
        raise ValueError(f"{where}: model has no triangles")
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    c = np.concatenate(cols)
    if not np.isfinite(v).all():
        raise ValueError(f"{where}: model has non-finite vertex coordinates")
    # drop vertices that no face uses (they would distort the bounding box)
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    if item.model_rotation is not None:
        v = v @ np.asarray(item.model_rotation, dtype=np.float64).reshape(3, 3).T
    lo, hi = v.min(0), v.max(0)
    ext = hi - lo
    # Y-up model frame: x = width, y = height, z = depth; flat axes stay flat
    target = np.array([item.width, item.height, item.depth])
    scale = np.where(ext > 1e-9, target / np.maximum(ext, 1e-12), 1.0)
    v = (v - (lo + hi) / 2.0) * scale
    v = v @ _YUP_TO_ZUP.T
    v[:, 2] -= v[:, 2].min()
    return FurnitureMesh(
        vertices=v.astype(np.float32),
        faces=f.astype(np.int64),
        face_colors=np.clip(np.rint(c), 0, 255).astype(np.uint8),
        key=item.key,
    )


def _cache_name(item: CatalogItem) -> str:
    try:
        st = os.stat(item.catalog)
        stamp = f"{st.st_size}"
    except OSError:
        stamp = "?"
    h = hashlib.sha1(
        repr(
            (
                PROCESS_VERSION,
                Path(item.catalog).name,
                stamp,
                item.index,
                item.model,
                round(item.width, 6),
                round(item.depth, 6),
                round(item.height, 6),
                item.model_rotation,
            )
        ).encode()
    ).hexdigest()[:12]
    stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(item.catalog).stem)
    return f"{stem}_{item.index:04d}_{h}.npz"


# ----------------------------------------------------------------------------- catalog


@dataclass
class FurnitureCatalog:
    """Items of one or more catalogs with their ScanNet-20 class, and a cached mesh loader.

    ``items`` holds every catalog entry; ``labels[i]`` is the ScanNet-20 index of ``items[i]``
    or None (excluded by the mapping). ``mesh(item)`` returns the processed model, from
    memory, from ``cache_dir`` (npz) or freshly processed (then written to the cache).
    """

    items: list[CatalogItem]
    labels: list[int | None]
    rules: list[MappingRule | None]
    cache_dir: Path | None = None
    _memory: dict[str, FurnitureMesh] = field(default_factory=dict, repr=False)
    _zips: dict[str, zipfile.ZipFile] = field(default_factory=dict, repr=False)

    @classmethod
    def load(
        cls,
        paths: Iterable[str | os.PathLike] | None = None,
        cache_dir: str | os.PathLike | None = DEFAULT_CACHE_DIR,
        mapping: str | os.PathLike | Sequence[MappingRule] | None = None,
    ) -> FurnitureCatalog:
        """Read catalogs (default: ``default_catalog_paths()``) and map their items.

        ``cache_dir=None`` disables the on-disk mesh cache. Raises ValueError if no catalog
        is found or a catalog is corrupt (see ``read_catalog``).
        """
        paths = default_catalog_paths() if paths is None else [str(p) for p in paths]
        if not paths:
            raise ValueError(
                f"no furniture catalogs: no *.sh3f under {os.environ.get('INSCONV_SH3D_DIR', DEFAULT_CATALOG_DIR)} "
                "(install the Debian package sweethome3d-furniture or set INSCONV_SH3D_DIR)"
            )
        rules = mapping if isinstance(mapping, (list, tuple)) else load_mapping(mapping)
        items: list[CatalogItem] = []
        for p in paths:
            items.extend(read_catalog(p))
        matched = [map_item(it, rules) for it in items]
        labels = [None if r is None else r.label for r in matched]
        cdir = None if cache_dir is None else Path(os.path.expanduser(str(cache_dir)))
        return cls(items=items, labels=labels, rules=matched, cache_dir=cdir)

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self):  # picklable for worker processes: drop open zips and meshes
        state = dict(self.__dict__)
        state["_memory"] = {}
        state["_zips"] = {}
        return state

    def label_of(self, item: CatalogItem) -> int | None:
        """ScanNet-20 index of an item of this catalog (None = excluded)."""
        return self.labels[self._index()[item.key]]

    def _index(self) -> dict[str, int]:
        idx = self.__dict__.get("_key_index")
        if idx is None or len(idx) != len(self.items):
            idx = {it.key: i for i, it in enumerate(self.items)}
            self.__dict__["_key_index"] = idx
        return idx

    def select(
        self,
        label: int | str | None = None,
        names: str | None = None,
        exclude_names: str | None = None,
        category: str | None = None,
        door_or_window: bool | None = None,
    ) -> list[CatalogItem]:
        """Non-excluded items filtered by class, name globs (``|``-separated), category, flag."""
        lab = class_index(label) if isinstance(label, str) else label
        inc = tuple(p.strip().lower() for p in names.split("|")) if names else None
        exc = tuple(p.strip().lower() for p in exclude_names.split("|")) if exclude_names else ()
        out = []
        for it, lb in zip(self.items, self.labels):
            if lb is None or (lab is not None and lb != lab):
                continue
            n = it.name.lower()
            if inc is not None and not any(fnmatch.fnmatchcase(n, p) for p in inc):
                continue
            if any(fnmatch.fnmatchcase(n, p) for p in exc):
                continue
            if category is not None and it.category.lower() != category.lower():
                continue
            if door_or_window is not None and it.door_or_window != door_or_window:
                continue
            out.append(it)
        return out

    def class_histogram(self) -> dict[str, int]:
        """Number of items per ScanNet-20 class name (plus 'exclude')."""
        hist: dict[str, int] = {}
        for lb in self.labels:
            k = "exclude" if lb is None else SCANNET20_CLASSES[lb]
            hist[k] = hist.get(k, 0) + 1
        return hist

    def _zip(self, path: str) -> zipfile.ZipFile:
        zf = self._zips.get(path)
        if zf is None:
            try:
                zf = zipfile.ZipFile(path)
            except (zipfile.BadZipFile, OSError) as e:
                raise ValueError(f"{path}: cannot open furniture catalog: {e}") from None
            self._zips[path] = zf
        return zf

    def mesh(self, item: CatalogItem) -> FurnitureMesh:
        """The processed mesh of ``item`` (memory -> npz cache -> OBJ)."""
        m = self._memory.get(item.key)
        if m is not None:
            return m
        cache_file = None if self.cache_dir is None else self.cache_dir / _cache_name(item)
        if cache_file is not None and cache_file.is_file():
            m = _read_cached(cache_file, item.key)
        if m is None:
            m = process_model(item, self._zip(item.catalog))
            if cache_file is not None:
                _write_cached(cache_file, m)
        self._memory[item.key] = m
        return m

    def close(self) -> None:
        """Close the open catalog zips (the object stays usable; they reopen on demand)."""
        for zf in self._zips.values():
            zf.close()
        self._zips.clear()


def _read_cached(path: Path, key: str) -> FurnitureMesh | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            v, f, c = z["vertices"], z["faces"], z["face_colors"]
    except Exception:  # a truncated / corrupt cache file is rebuilt, not fatal
        return None
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or c.shape != f.shape:
        return None
    return FurnitureMesh(
        vertices=v.astype(np.float32), faces=f.astype(np.int64), face_colors=c.astype(np.uint8), key=key
    )


def _write_cached(path: Path, m: FurnitureMesh) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, vertices=m.vertices, faces=m.faces.astype(np.int32), face_colors=m.face_colors)
    os.replace(tmp, path)
