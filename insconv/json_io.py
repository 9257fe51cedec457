"""Result files as JSON: numpy / torch values become plain numbers and lists, NaN and inf
become ``null`` (strict JSON, readable by any parser)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def json_safe(x: Any) -> Any:
    """``x`` with mappings (keys as strings), sequences, numpy arrays / scalars and tensors
    converted to JSON types; non-finite floats become None."""
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, str):  # numpy arrays and scalars, tensors
        return json_safe(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``json_safe(data)`` (indented, trailing newline); parent folders are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(data), indent=2) + "\n")
    return path
