"""Test helper: Sweet Home 3D ``.sh3f`` catalogs written from OBJ / MTL text."""

from __future__ import annotations

import os
import posixpath
import zipfile
from collections.abc import Sequence
from pathlib import Path

from insconv.data.synth.catalog import PROPERTIES_NAME


def write_catalog(path: str | os.PathLike, items: Sequence[dict], extra_files: dict[str, bytes] | None = None) -> Path:
    """Write a ``.sh3f`` catalog.

    Each item is a dict with ``obj`` (OBJ text, Y-up, front towards +z), optional ``mtl``
    (MTL text, referenced as ``model.mtl``), and properties fields without the ``#N``
    suffix: name, category, width / depth / height / elevation (cm), modelRotation,
    doorOrWindow, ... Values are written verbatim (so tests can write corrupt entries);
    ``model`` defaults to ``/models/<N>/model.obj``. ``extra_files`` adds raw archive entries.
    """
    path = Path(path)
    lines = ["# written by the insconv tests", "id=insconv#test", ""]
    with zipfile.ZipFile(path, "w") as zf:
        for n, it in enumerate(items, 1):
            it = dict(it)
            obj = it.pop("obj", None)
            mtl = it.pop("mtl", None)
            model = it.pop("model", f"/models/{n}/model.obj")
            it.setdefault("id", f"insconv#item{n}")
            for k, v in it.items():
                lines.append(f"{k}#{n}={v}")
            lines.append(f"model#{n}={model}")
            lines.append("")
            if obj is not None:
                text = obj if mtl is None or "mtllib" in obj else "mtllib model.mtl\n" + obj
                zf.writestr(model.lstrip("/"), text)
            if mtl is not None:
                zf.writestr(posixpath.join(posixpath.dirname(model.lstrip("/")), "model.mtl"), mtl)
        for name, data in (extra_files or {}).items():
            zf.writestr(name, data)
        zf.writestr(PROPERTIES_NAME, "\n".join(lines).encode("latin-1"))
    return path
