"""PLY files (ASCII and binary, either endianness) read and written with numpy, and the
mesh arrays of a PLY (vertices, triangulated faces, colours, vertex normals)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insconv.data.labels import colorize, instance_colors
from insconv.data.scene import Scene

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


@dataclass
class PlyData:
    """Parsed PLY: `elements[name][prop]` -> array [N] (scalars) or [N,K] (uniform lists; else
    an object array of 1-D arrays); `format` ('ascii' | 'binary_little_endian' | ...)."""

    elements: dict[str, dict[str, np.ndarray]]
    format: str
    comments: list[str]


def _parse_header(path: Path, data: bytes) -> tuple[str, list, list[str], int]:
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: corrupt PLY header (no 'end_header')")
    body = end + len(b"end_header")
    if data[body : body + 2] == b"\r\n":
        body += 2
    elif data[body : body + 1] in (b"\n", b"\r"):
        body += 1
    fmt, elements, comments = None, [], []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise ValueError(f"{path}: PLY header field 'format' invalid: {raw.strip()!r}")
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(raw.strip()[len(tok[0]) + 1 :])
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise ValueError(f"{path}: PLY header field 'element' invalid: {raw.strip()!r}")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY header 'property' before any 'element'")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise ValueError(f"{path}: PLY header: unknown list type for property '{tok[4]}'")
                elements[-1][2].append(("list", tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            elif len(tok) == 3:
                if tok[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: PLY header: unknown type {tok[1]!r} for property '{tok[2]}'")
                elements[-1][2].append(("scalar", tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise ValueError(f"{path}: PLY header field 'property' invalid: {raw.strip()!r}")
        else:
            raise ValueError(f"{path}: PLY header: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, comments, body


def read_ply(path: str | Path) -> PlyData:
    """Read an ASCII or binary (little / big endian) PLY file with numpy."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    data = path.read_bytes()
    fmt, elements, comments, off = _parse_header(path, data)
    out: dict[str, dict[str, np.ndarray]] = {}
    if fmt == "ascii":
        lines = data[off:].decode("ascii", errors="replace").split("\n")
        li = 0
        for name, count, props in elements:
            rows = [ln.split() for ln in lines[li : li + count]]
            li += count
            if len(rows) < count or any(not r for r in rows):
                raise ValueError(f"{path}: element '{name}' truncated (expected {count} rows)")
            out[name] = _parse_ascii_rows(path, name, props, rows)
        return PlyData(out, fmt, comments)
    endian = "<" if fmt == "binary_little_endian" else ">"
    for name, count, props in elements:
        out[name], off = _parse_binary(path, data, off, name, count, props, endian)
    return PlyData(out, fmt, comments)


def _parse_ascii_rows(path: Path, name: str, props: list, rows: list[list[str]]) -> dict[str, np.ndarray]:
    res: dict[str, list] = {p[1]: [] for p in props}
    try:
        for r in rows:
            i = 0
            for p in props:
                if p[0] == "scalar":
                    res[p[1]].append(r[i])
                    i += 1
                else:
                    k = int(r[i])
                    values = r[i + 1 : i + 1 + k]
                    if len(values) != k:
                        raise ValueError(f"list '{p[1]}' announces {k} values, the row has {len(values)}")
                    res[p[1]].append(values)
                    i += 1 + k
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}: element '{name}' has a malformed row ({e})") from None
    out = {}
    for p in props:
        try:
            if p[0] == "scalar":
                out[p[1]] = np.asarray(res[p[1]], dtype=np.float64).astype(p[2])
            else:
                out[p[1]] = _lists_to_array([np.asarray(v, dtype=np.float64).astype(p[3]) for v in res[p[1]]])
        except ValueError:
            raise ValueError(f"{path}: element '{name}' property '{p[1]}' is not numeric") from None
    return out


def _lists_to_array(lists: list[np.ndarray]) -> np.ndarray:
    if lists and all(len(v) == len(lists[0]) for v in lists):
        return np.stack(lists)
    arr = np.empty(len(lists), dtype=object)
    arr[:] = lists
    return arr


def _parse_binary(
    path: Path, data: bytes, off: int, name: str, count: int, props: list, e: str
) -> tuple[dict[str, np.ndarray], int]:
    if not any(p[0] == "list" for p in props):
        dt = np.dtype([(p[1], e + p[2]) for p in props])
        need = dt.itemsize * count
        if off + need > len(data):
            raise ValueError(f"{path}: element '{name}' truncated (need {need} bytes, {len(data) - off} left)")
        arr = np.frombuffer(data, dt, count, off)
        return {p[1]: arr[p[1]].astype(p[2]) for p in props}, off + need
    # fast path: every list in this element has the length of its first row
    fields, pos, guess = [], off, {}
    for p in props:
        if p[0] == "scalar":
            fields.append((p[1], e + p[2]))
            pos += np.dtype(p[2]).itemsize
        else:
            if count == 0 or pos + np.dtype(p[2]).itemsize > len(data):
                break
            k = int(np.frombuffer(data, e + p[2], 1, pos)[0])
            guess[p[1]] = k
            fields += [(p[1] + "#n", e + p[2]), (p[1], e + p[3], (k,))]
            pos += np.dtype(p[2]).itemsize + k * np.dtype(p[3]).itemsize
    else:
        dt = np.dtype(fields)
        need = dt.itemsize * count
        if off + need <= len(data):
            arr = np.frombuffer(data, dt, count, off)
            if all((arr[n + "#n"] == k).all() for n, k in guess.items()):
                res = {}
                for p in props:
                    res[p[1]] = arr[p[1]].astype(p[2] if p[0] == "scalar" else p[3])
                return res, off + need
    # general path (mixed polygon sizes): row by row
    res = {p[1]: [] for p in props}
    for _ in range(count):
        for p in props:
            if p[0] == "scalar":
                size = np.dtype(p[2]).itemsize
                if off + size > len(data):
                    raise ValueError(f"{path}: element '{name}' truncated at property '{p[1]}'")
                res[p[1]].append(np.frombuffer(data, e + p[2], 1, off)[0])
                off += size
            else:
                cs, isz = np.dtype(p[2]).itemsize, np.dtype(p[3]).itemsize
                if off + cs > len(data):
                    raise ValueError(f"{path}: element '{name}' truncated at property '{p[1]}'")
                k = int(np.frombuffer(data, e + p[2], 1, off)[0])
                off += cs
                if k < 0 or off + k * isz > len(data):
                    raise ValueError(f"{path}: element '{name}' truncated at property '{p[1]}'")
                res[p[1]].append(np.frombuffer(data, e + p[3], k, off).astype(p[3]))
                off += k * isz
    out = {}
    for p in props:
        out[p[1]] = np.asarray(res[p[1]], dtype=p[2]) if p[0] == "scalar" else _lists_to_array(res[p[1]])
    return out, off


def write_ply(
    path: str | Path,
    vertex: dict[str, np.ndarray],
    faces: np.ndarray | None = None,
    binary: bool = True,
    comments: Iterable[str] = (),
) -> None:
    """Write a PLY: `vertex` maps property name -> [V] array (order kept; dtype gives the PLY type),
    `faces` int [F,3] as `list uchar int vertex_indices`. Binary little endian unless binary=False."""
    path = Path(path)
    n = None
    cols = []
    for k, v in vertex.items():
        v = np.asarray(v)
        if v.ndim != 1 or (n is not None and len(v) != n):
            raise ValueError(f"write_ply {path}: vertex property '{k}' must be [V] like the others")
        n = len(v)
        code = v.dtype.str[1:]
        if code not in _NP_TO_PLY:
            raise ValueError(f"write_ply {path}: vertex property '{k}' has unsupported dtype {v.dtype}")
        cols.append((k, v, code))
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    head += [f"comment {c}" for c in comments]
    head.append(f"element vertex {n or 0}")
    head += [f"property {_NP_TO_PLY[code]} {k}" for k, _, code in cols]
    if faces is not None:
        faces = np.asarray(faces)
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    head.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            vt = np.empty(n or 0, dtype=[(k, "<" + code) for k, _, code in cols])
            for k, v, _ in cols:
                vt[k] = v
            f.write(vt.tobytes())
            if faces is not None:
                ft = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
                ft["n"] = 3
                ft["i"] = faces
                f.write(ft.tobytes())
        else:
            for i in range(n or 0):
                f.write((" ".join(str(v[i]) for _, v, _ in cols) + "\n").encode())
            if faces is not None:
                for a, b, c in faces:
                    f.write(f"3 {a} {b} {c}\n".encode())


def ply_mesh(path: Path, ply: PlyData) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices float32 [V,3], faces int64 [F,3], colours uint8 [V,3] or None) from a PLY."""
    v = ply.elements.get("vertex")
    if v is None:
        raise ValueError(f"{path}: PLY has no element 'vertex'")
    for k in ("x", "y", "z"):
        if k not in v:
            raise ValueError(f"{path}: element 'vertex' has no property '{k}'")
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    if not np.isfinite(xyz).all():
        raise ValueError(f"{path}: element 'vertex' properties 'x','y','z' contain non-finite values")
    colors = None
    if all(k in v for k in ("red", "green", "blue")):
        colors = np.stack([v["red"], v["green"], v["blue"]], axis=1)
        if colors.dtype != np.uint8:
            colors = np.clip(colors, 0, 255).astype(np.uint8)
    f = ply.elements.get("face", {})
    idx = f.get("vertex_indices", f.get("vertex_index"))
    if idx is None:
        faces = np.zeros((0, 3), np.int64)
    elif idx.dtype == object:
        tri = []  # fan-triangulate polygons
        for poly in idx:
            tri += [(poly[0], poly[j], poly[j + 1]) for j in range(1, len(poly) - 1)]
        faces = np.asarray(tri, np.int64).reshape(-1, 3)
    elif idx.shape[1] == 3:
        faces = idx.astype(np.int64)
    else:
        k = idx.shape[1]
        faces = np.concatenate([idx[:, [0, j, j + 1]] for j in range(1, k - 1)]).astype(np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(xyz)):
        raise ValueError(f"{path}: element 'face' property 'vertex_indices' indexes outside 0..{len(xyz) - 1}")
    return xyz, faces, colors


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals float32 [V,3] (isolated vertices get (0,0,1))."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for j in range(3):
        np.add.at(n, faces[:, j], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------
# inspection
# --------------------------------------------------------------------------------------------


def scene_colors(scene: Scene, mode: str) -> np.ndarray:
    """RGB uint8 [N,3] of a scene by `mode`: 'rgb', 'semantic' (ScanNet palette) or 'instance'."""
    if mode == "rgb":
        return scene.colors
    if mode == "semantic":
        return colorize(scene.semantic)
    if mode == "instance":
        return instance_colors(scene.instance)
    raise ValueError(f"scene_colors: argument 'mode' must be 'rgb', 'semantic' or 'instance', got {mode!r}")


def write_scene_ply(path: str | Path, scene: Scene, mode: str = "rgb") -> Path:
    """Write a scene's points as a coloured binary PLY (x,y,z,red,green,blue[,nx,ny,nz],label,instance)."""
    c = scene_colors(scene, mode)
    props: dict[str, np.ndarray] = {"x": scene.coords[:, 0], "y": scene.coords[:, 1], "z": scene.coords[:, 2],
                                    "red": c[:, 0], "green": c[:, 1], "blue": c[:, 2]}  # fmt: skip
    if scene.normals is not None:
        props.update(nx=scene.normals[:, 0], ny=scene.normals[:, 1], nz=scene.normals[:, 2])
    props["label"] = scene.semantic.astype(np.int32)
    props["instance"] = scene.instance.astype(np.int32)
    write_ply(path, props, None, comments=[f"insconv scene {scene.name} coloured by {mode}"])
    return Path(path)
