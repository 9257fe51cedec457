"""Fixtures of the sparse engine tests."""

import pytest

import insconv.sparse.conv as conv_module

PLAN_MODES = {
    # the shipped thresholds (small test maps mostly take the per-offset path)
    "default": {},
    # every pattern grouped into dense GEMMs (rows with a unique pattern too)
    "grouped": {"MIN_PLAN_PAIRS": 0, "MIN_GROUP_ROWS": 1},
    # grouped and per-offset rows mixed in one map
    "mixed": {"MIN_PLAN_PAIRS": 0, "MIN_GROUP_ROWS": 3},
    # per-offset gather-GEMM-scatter only
    "per_offset": {"MIN_PLAN_PAIRS": 1 << 62},
    # many chunks per group and reductions split into many blocks (CPU)
    "tiny_chunks": {
        "MIN_PLAN_PAIRS": 0, "MIN_GROUP_ROWS": 2, "CPU_CHUNK_BYTES": 256, "CUDA_CHUNK_BYTES": 256,
        "CPU_MAX_REDUCTION": 8, "CPU_MAX_REDUCTION_FEW_ROWS": 4, "CPU_HALF_MAX_REDUCTION": 16,
        "WORKSPACE_MAX_BYTES": 0,
    },
}


@pytest.fixture(params=sorted(PLAN_MODES))
def plan_mode(request, monkeypatch):
    """Runs a test under every execution-plan configuration of the conv."""
    for name, value in PLAN_MODES[request.param].items():
        monkeypatch.setattr(conv_module, name, value)
    return request.param
