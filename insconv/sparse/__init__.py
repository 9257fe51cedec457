"""Pure-PyTorch sparse convolution engine (CPU and CUDA, deterministic)."""

from insconv.sparse.conv import sparse_conv
from insconv.sparse.coords import CoordIndex, check_coords, pack_keys, unpack_keys
from insconv.sparse.kernel_map import KernelMap, downsample, kernel_offsets, submanifold_map
from insconv.sparse.nn import (
    SparseBatchNorm,
    SparseDownConv3d,
    SparseLeakyReLU,
    SparseLinear,
    SparseReLU,
    SparseUpConv3d,
    SubMConv3d,
    data_parallel_world,
)
from insconv.sparse.tensor import KernelMapCache, SparseTensor, add, cat, same_sites
from insconv.sparse.voxelize import devoxelize, voxel_majority, voxelize

__all__ = [
    "CoordIndex", "KernelMap", "KernelMapCache", "SparseBatchNorm", "SparseDownConv3d",
    "SparseLeakyReLU", "SparseLinear", "SparseReLU", "SparseTensor", "SparseUpConv3d",
    "SubMConv3d", "add", "cat", "check_coords", "data_parallel_world", "devoxelize", "downsample", "kernel_offsets",
    "pack_keys", "same_sites", "sparse_conv", "submanifold_map", "unpack_keys", "voxel_majority",
    "voxelize",
]
