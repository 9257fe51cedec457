"""Sweet Home 3D furniture catalogs (``.sh3f``) as labelled, metric, Z-up meshes.

A catalog is a zip with ``PluginFurnitureCatalog.properties`` (Java properties, ISO-8859-1,
``\\uXXXX`` escapes, one ``key#N=value`` per field of item N) and the OBJ/MTL/texture files.
Each item is loaded with trimesh, rotated by its ``modelRotation``, scaled to the catalog
width x height x depth (cm, in the model's Y-up frame) and converted to our local frame:

    x = width, y = depth with the model's front facing -y, z = height (up),
    centred at x = y = 0, bottom at z = 0, metres.

Processed meshes are cached as ``.npz`` files (one per item) under ``cache_dir``. Items map
to ScanNet-20 classes through ``resources/sh3d_to_scannet20.tsv`` (first matching row wins).
"""

from __future__ import annotations

import colorsys
import fnmatch
import glob
import hashlib
import io
import math
import os
import posixpath
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from insconv.data.labels import SCANNET20_CLASSES, class_index

PROPERTIES_NAME = "PluginFurnitureCatalog.properties"
DEFAULT_CATALOG_DIR = "/usr/share/sweethome3d/furniture"
DEFAULT_CACHE_DIR = "~/.cache/insconv/furniture"
MAPPING_PATH = Path(__file__).with_name("resources") / "sh3d_to_scannet20.tsv"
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


# ----------------------------------------------------------------------------- properties


def parse_properties(data: bytes | str, source: str = "<properties>") -> dict[str, str]:
    """Parse Java ``.properties`` text (bytes are decoded as ISO-8859-1).

    Handles ``#``/``!`` comments, ``=``/``:``/whitespace separators, backslash line
    continuation and the escapes ``\\uXXXX \\t \\n \\r \\f``. Later keys override earlier ones.
    Raises ValueError naming ``source`` and the line for a malformed ``\\u`` escape.
    """
    text = data.decode("latin-1") if isinstance(data, bytes) else data
    raw_lines = text.splitlines()
    out: dict[str, str] = {}
    i = 0
    while i < len(raw_lines):
        lineno = i + 1
        line = raw_lines[i].lstrip(" \t\f")
        i += 1
        if not line or line[0] in "#!":
            continue
        # join continuation lines: an odd number of trailing backslashes continues the line
        while _continues(line) and i < len(raw_lines):
            line = line[:-1] + raw_lines[i].lstrip(" \t\f")
            i += 1
        if _continues(line):
            line = line[:-1]
        key_end, val_start = _split_key(line)
        key = _unescape(line[:key_end], source, lineno)
        out[key] = _unescape(line[val_start:], source, lineno)
    return out


def _continues(line: str) -> bool:
    n = len(line) - len(line.rstrip("\\"))
    return n % 2 == 1


def _split_key(line: str) -> tuple[int, int]:
    j = 0
    while j < len(line):
        c = line[j]
        if c == "\\":
            j += 2
            continue
        if c in "=: \t\f":
            break
        j += 1
    key_end = j
    while j < len(line) and line[j] in " \t\f":
        j += 1
    if j < len(line) and line[j] in "=:":
        j += 1
        while j < len(line) and line[j] in " \t\f":
            j += 1
    return key_end, j


_ESCAPES = {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}


def _unescape(s: str, source: str, lineno: int) -> str:
    if "\\" not in s:
        return s
    out = []
    j = 0
    while j < len(s):
        c = s[j]
        if c != "\\":
            out.append(c)
            j += 1
            continue
        if j + 1 >= len(s):
            j += 1
            continue
        n = s[j + 1]
        if n == "u":
            hexs = s[j + 2 : j + 6]
            if len(hexs) != 4 or any(h not in "0123456789abcdefABCDEF" for h in hexs):
                raise ValueError(f"{source}: line {lineno}: malformed \\u escape {s[j:j + 6]!r}")
            out.append(chr(int(hexs, 16)))
            j += 6
        else:
            out.append(_ESCAPES.get(n, n))
            j += 2
    return "".join(out)


# ----------------------------------------------------------------------------- catalog items


@dataclass(frozen=True)
class CatalogItem:
    """One catalog entry. Sizes are metres in our frame (width = x, depth = y, height = z)."""

    catalog: str  # path of the .sh3f file
    index: int  # N of the `key#N` fields
    id: str
    name: str
    category: str
    model: str  # path of the OBJ inside the zip (no leading '/')
    width: float
    depth: float
    height: float
    elevation: float = 0.0  # default height of the bottom above the floor, metres
    model_rotation: tuple[float, ...] | None = None  # 9 floats, row-major 3x3, Y-up frame
    door_or_window: bool = False
    creator: str = ""
    tags: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        """Stable identifier ``<catalog stem>#<index>``."""
        return f"{Path(self.catalog).stem}#{self.index}"

    @property
    def size(self) -> np.ndarray:
        """float64 [3] (width, depth, height), metres."""
        return np.array([self.width, self.depth, self.height])


def _field(props: dict[str, str], name: str, idx: int, source: str, required: bool = True):
    key = f"{name}#{idx}"
    v = props.get(key)
    if v is None and required:
        raise ValueError(f"{source}: item #{idx}: missing field '{key}'")
    return v


def _positive_cm(props, name, idx, source) -> float:
    v = _field(props, name, idx, source)
    try:
        x = float(v)
    except ValueError:
        raise ValueError(f"{source}: item #{idx}: field '{name}#{idx}' = {v!r} is not a number") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{source}: item #{idx}: field '{name}#{idx}' = {v!r} must be a positive size in cm")
    return x / 100.0


def _parse_rotation(v: str, idx: int, source: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(t) for t in v.split())
    except ValueError:
        vals = ()
    if len(vals) != 9 or not all(math.isfinite(t) for t in vals):
        raise ValueError(
            f"{source}: item #{idx}: field 'modelRotation#{idx}' = {v!r} must be 9 numbers (row-major 3x3)"
        )
    m = np.array(vals).reshape(3, 3)
    if abs(abs(np.linalg.det(m)) - 1.0) > 1e-2:
        raise ValueError(f"{source}: item #{idx}: field 'modelRotation#{idx}' = {v!r} is not a rotation")
    return vals


def read_catalog(path: str | os.PathLike) -> list[CatalogItem]:
    """Read the items of one ``.sh3f`` catalog (properties only; models load lazily).

    Raises ValueError naming the file (and item index / field) for an unreadable zip, a
    missing properties file, a corrupt entry, or a catalog without items.
    """
    path = str(path)
    try:
        with zipfile.ZipFile(path) as zf:
            try:
                data = zf.read(PROPERTIES_NAME)
            except KeyError:
                raise ValueError(f"{path}: not a furniture catalog: no {PROPERTIES_NAME}") from None
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError) as e:
        raise ValueError(f"{path}: cannot read furniture catalog: {e}") from None
    source = f"{path}:{PROPERTIES_NAME}"
    props = parse_properties(data, source)
    indices: set[int] = set()
    for k in props:
        base, sep, num = k.rpartition("#")
        if sep and base and num.isdigit():
            indices.add(int(num))
    items = []
    for idx in sorted(indices):
        name = _field(props, "name", idx, source)
        model = _field(props, "model", idx, source).strip().lstrip("/")
        if not model:
            raise ValueError(f"{source}: item #{idx}: field 'model#{idx}' is empty")
        if model not in names:
            raise ValueError(f"{source}: item #{idx}: field 'model#{idx}' = {model!r} is not in the archive")
        elev_s = _field(props, "elevation", idx, source, required=False)
        try:
            elevation = float(elev_s) / 100.0 if elev_s not in (None, "") else 0.0
        except ValueError:
            raise ValueError(f"{source}: item #{idx}: field 'elevation#{idx}' = {elev_s!r} is not a number") from None
        if not math.isfinite(elevation):
            raise ValueError(f"{source}: item #{idx}: field 'elevation#{idx}' = {elev_s!r} is not finite")
        rot_s = _field(props, "modelRotation", idx, source, required=False)
        dow = (_field(props, "doorOrWindow", idx, source, required=False) or "false").strip().lower()
        if dow not in ("true", "false"):
            raise ValueError(f"{source}: item #{idx}: field 'doorOrWindow#{idx}' = {dow!r} must be true/false")
        tags = tuple(t.strip() for t in (props.get(f"tags#{idx}") or "").split(",") if t.strip())
        items.append(
            CatalogItem(
                catalog=path,
                index=idx,
                id=props.get(f"id#{idx}", f"{Path(path).stem}#{idx}"),
                name=name.strip(),
                category=_field(props, "category", idx, source).strip(),
                model=model,
                width=_positive_cm(props, "width", idx, source),
                depth=_positive_cm(props, "depth", idx, source),
                height=_positive_cm(props, "height", idx, source),
                elevation=elevation,
                model_rotation=_parse_rotation(rot_s, idx, source) if rot_s else None,
                door_or_window=dow == "true",
                creator=props.get(f"creator#{idx}", ""),
                tags=tags,
            )
        )
    if not items:
        raise ValueError(f"{source}: empty furniture catalog: no items (no 'name#N' / 'model#N' fields)")
    return items


def default_catalog_paths() -> list[str]:
    """The ``.sh3f`` files of the Debian package ``sweethome3d-furniture`` (``$INSCONV_SH3D_DIR`` overrides)."""
    root = os.environ.get("INSCONV_SH3D_DIR", DEFAULT_CATALOG_DIR)
    return sorted(glob.glob(os.path.join(root, "*.sh3f")))


# ----------------------------------------------------------------------------- class mapping


@dataclass(frozen=True)
class MappingRule:
    """One row of the mapping table; ``label`` is a ScanNet-20 index or None (= exclude)."""

    category: str
    patterns: tuple[str, ...]
    label: int | None
    rule: str
    line: int

    def matches(self, category: str, name: str) -> bool:
        if self.category != "*" and self.category.lower() != category.strip().lower():
            return False
        n = name.strip().lower()
        return any(fnmatch.fnmatchcase(n, p) for p in self.patterns)


def load_mapping(path: str | os.PathLike | None = None) -> list[MappingRule]:
    """Read a category/name -> ScanNet-20 table (TSV: category, name_pattern, scannet20, rule)."""
    path = Path(path) if path is not None else MAPPING_PATH
    rules: list[MappingRule] = []
    header_seen = False
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cols = line.split("\t")
        if not header_seen:
            if [c.strip() for c in cols] != ["category", "name_pattern", "scannet20", "rule"]:
                raise ValueError(f"{path}: line {lineno}: expected header 'category\\tname_pattern\\tscannet20\\trule'")
            header_seen = True
            continue
        if len(cols) != 4 or not all(c.strip() for c in cols):
            raise ValueError(f"{path}: line {lineno}: expected 4 non-empty tab-separated columns, got {len(cols)}")
        cat, pat, cls, rule = (c.strip() for c in cols)
        if cls == "exclude":
            label = None
        else:
            try:
                label = class_index(cls)
            except ValueError as e:
                raise ValueError(f"{path}: line {lineno}: column 'scannet20': {e}") from None
        pats = tuple(p.strip().lower() for p in pat.split("|") if p.strip())
        rules.append(MappingRule(cat, pats, label, rule, lineno))
    if not rules:
        raise ValueError(f"{path}: empty mapping table")
    return rules


def map_item(item: CatalogItem, rules: Sequence[MappingRule]) -> MappingRule | None:
    """The first rule matching ``item`` (None if no rule matches: the item is excluded)."""
    for r in rules:
        if r.matches(item.category, item.name):
            return r
    return None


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


# ----------------------------------------------------------------------------- colour helpers


def jitter_colors(colors: np.ndarray, rng: np.random.Generator, hue: float = 0.04,
                  sat: tuple[float, float] = (0.8, 1.2), val: tuple[float, float] = (0.8, 1.15)) -> np.ndarray:
    """Per-instance material variation: one random HSV shift applied to uint8 [N,3] colours."""
    dh = rng.uniform(-hue, hue)
    ds = rng.uniform(*sat)
    dv = rng.uniform(*val)
    rgb = colors.astype(np.float32) / 255.0
    h, s, v = _rgb_to_hsv(rgb)
    h = np.mod(h + dh, 1.0)
    s = np.clip(s * ds, 0.0, 1.0)
    v = np.clip(v * dv, 0.0, 1.0)
    return np.clip(np.rint(_hsv_to_rgb(h, s, v) * 255.0), 0, 255).astype(np.uint8)


def _rgb_to_hsv(rgb: np.ndarray):
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mx = rgb.max(-1)
    mn = rgb.min(-1)
    d = mx - mn
    s = np.where(mx > 0, d / np.maximum(mx, 1e-12), 0.0)
    dd = np.maximum(d, 1e-12)
    h = np.where(mx == r, ((g - b) / dd) % 6.0, np.where(mx == g, (b - r) / dd + 2.0, (r - g) / dd + 4.0))
    h = np.where(d > 0, h / 6.0, 0.0)
    return h, s, mx


def _hsv_to_rgb(h, s, v):
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [np.stack(x, -1) for x in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0
    )  # [6, N, 3]
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), 0)[0]


def hsv_color(h: float, s: float, v: float) -> tuple[int, int, int]:
    """uint8 RGB triple from HSV in [0,1]."""
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))
