"""Sweet Home 3D furniture catalogs (``.sh3f``): what a catalog lists and which ScanNet-20 class
each item is.

A catalog is a zip with ``PluginFurnitureCatalog.properties`` (Java properties, ISO-8859-1,
``\\uXXXX`` escapes, one ``key#N=value`` per field of item N) and the OBJ/MTL/texture files.
Items map to ScanNet-20 classes through ``resources/sh3d_to_scannet20.tsv`` (first matching row
wins). The meshes themselves: :mod:`insconv.data.synth.furniture`.
"""

from __future__ import annotations

import fnmatch
import glob
import math
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insconv.data.labels import class_index

PROPERTIES_NAME = "PluginFurnitureCatalog.properties"
DEFAULT_CATALOG_DIR = "/usr/share/sweethome3d/furniture"
MAPPING_PATH = Path(__file__).with_name("resources") / "sh3d_to_scannet20.tsv"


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
