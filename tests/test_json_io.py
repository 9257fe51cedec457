"""Result JSON files: numpy / torch values, non-finite floats, nested containers."""

import json
import math

import numpy as np
import torch

from insconv.json_io import json_safe, write_json


def test_json_safe_converts_arrays_scalars_and_non_finite():
    data = {1: np.float32(0.5), "a": np.arange(3, dtype=np.int64), "t": torch.tensor(2.5), "nan": math.nan,
            "inf": [float("inf"), np.float64(-np.inf)], "flag": np.bool_(True), "m": torch.ones(2, 2),
            "nested": ({"x": np.int32(7)},), "s": "text"}  # fmt: skip
    out = json_safe(data)
    assert out == {"1": 0.5, "a": [0, 1, 2], "t": 2.5, "nan": None, "inf": [None, None], "flag": True,
                   "m": [[1.0, 1.0], [1.0, 1.0]], "nested": [{"x": 7}], "s": "text"}  # fmt: skip
    assert type(out["a"][0]) is int and type(out["flag"]) is bool


def test_write_json_is_strict_json(tmp_path):
    path = write_json(tmp_path / "sub" / "r.json", {"miou": np.float64(math.nan), "ap": torch.tensor([0.25])})
    text = path.read_text()
    assert "NaN" not in text and text.endswith("\n")
    assert (json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c))) ==
            {"miou": None, "ap": [0.25]})
