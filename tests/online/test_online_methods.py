"""One input-selection object per online method: what each tells the pipeline, and its checks
(the selections at work: test_online_pipeline.py)."""

import numpy as np
import pytest

from insconv.online.methods import (
    INCREMENTAL_METHODS,
    METHODS,
    ChangeSet,
    Frustum,
    TouchedBlocks,
    WholeScene,
    build_selection,
)
from insconv.online.pipeline import PipelineConfig

KW = dict(uncertainty=True, theta=0.4, surround_pixel_margin=0.25, surround_depth_margin=0.5, context_radius=2,
          block_size=16)  # fmt: skip
# method: (class, incremental, accumulates, instance_majority, instances_per_frame, approximate, coarse_lag)
TRAITS = {
    "full": (WholeScene, False, False, True, True, False, False),
    "frustum": (Frustum, False, True, True, False, True, False),
    "blocks": (TouchedBlocks, False, False, False, False, True, False),
    "ins": (ChangeSet, True, True, True, False, True, True),
    "ins_np": (ChangeSet, True, True, True, False, True, True),
    "exact": (ChangeSet, True, True, True, False, True, False),
}


@pytest.mark.parametrize("method", METHODS)
def test_each_method_is_one_selection_with_its_traits(method):
    sel = build_selection(method, **KW)
    cls, *traits = TRAITS[method]
    assert type(sel) is cls
    got = [sel.incremental, sel.accumulates, sel.instance_majority, sel.instances_per_frame, sel.approximate,
           sel.coarse_lag]  # fmt: skip
    assert got == traits
    assert sel.incremental == (method in INCREMENTAL_METHODS) == PipelineConfig(method=method).incremental
    if isinstance(sel, ChangeSet):  # exact stays equal to a full forward: no context ring
        assert sel.context_radius == (0 if method == "exact" else 2)


def test_unknown_method_and_bad_block_size_are_refused():
    with pytest.raises(ValueError, match="method must be one of"):
        build_selection("nope", **KW)
    with pytest.raises(ValueError, match="block_size must be >= 1"):
        PipelineConfig(method="blocks", block_size=0)
    with pytest.raises(ValueError, match="mode must be one of"):
        ChangeSet("full", False, 0.4, 0.25, 0.5, 0)


def test_touched_blocks_cover_the_tsdf_blocks():
    sel = TouchedBlocks(block_size=4)
    # one 8-voxel TSDF block at the origin spans 2 x 2 x 2 blocks of 4; one at (1, 0, 0) the next two in x
    got = sel._touched(np.array([[0, 0, 0]]), resolution=8)
    assert {tuple(b) for b in got} == {(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)}
    got = sel._touched(np.array([[1, 0, 0], [-1, 0, 0]]), resolution=8)
    assert sorted({int(b[0]) for b in got}) == [-2, -1, 2, 3]
    big = TouchedBlocks(block_size=16)._touched(np.array([[0, 0, 0], [1, 0, 0]]), resolution=8)
    assert big.tolist() == [[0, 0, 0]]  # both TSDF blocks lie in one block of 16


def test_block_keys_follow_new_rows_and_reset():
    sel = TouchedBlocks(block_size=4)
    sel.on_apply(np.array([[0, 0, 0], [5, 0, 0], [1, 1, 1]]), np.array([True, True, False]))
    assert sel._block_keys.n == 2 and sel.nbytes() > 0
    sel.reset()
    assert sel._block_keys.n == 0
