"""Gather-GEMM-scatter sparse convolution with autograd.

For every kernel offset ``k`` with pairs ``(i, o)``: ``out[o] += feats[i] @ weight[k]``.
Offsets are visited in a fixed order and an output row appears at most once per offset,
so the result is bitwise reproducible for any thread count and on CUDA.
"""

from __future__ import annotations

import torch
from torch import Tensor

from insconv.sparse.kernel_map import KernelMap


def _check(feats: Tensor, weight: Tensor, kmap: KernelMap) -> None:
    if weight.dim() != 3 or weight.shape[0] != kmap.kernel_volume:
        raise ValueError(
            f"weight must have shape [K={kmap.kernel_volume}, C_in, C_out], got {list(weight.shape)}"
        )
    if feats.dim() != 2 or feats.shape[1] != weight.shape[1]:
        raise ValueError(f"feats [N, C_in={weight.shape[1]}] expected, got {list(feats.shape)}")
    if feats.shape[0] != kmap.n_in:
        raise ValueError(f"feats has {feats.shape[0]} rows but the kernel map expects {kmap.n_in} inputs")
    if feats.device != weight.device or feats.device != kmap.in_idx.device:
        raise ValueError(
            f"feats ({feats.device}), weight ({weight.device}) and kernel map ({kmap.in_idx.device}) "
            "must be on one device"
        )


def gather_gemm_scatter(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """``out [n_out, C_out] = sum_k scatter(gather(feats, in_k) @ weight[k], out_k)`` (no autograd).

    bf16 inputs accumulate into a float32 buffer; the result has the dtype of ``feats``.
    """
    acc_dtype = torch.float32 if feats.dtype in (torch.bfloat16, torch.float16) else feats.dtype
    w = weight.to(feats.dtype)
    out = torch.zeros(kmap.n_out, weight.shape[2], dtype=acc_dtype, device=feats.device)
    if kmap.identity is not None and kmap.counts[kmap.identity]:
        out += (feats @ w[kmap.identity]).to(acc_dtype)
    for k, s, e in kmap.offset_slices():
        if k == kmap.identity:
            continue
        part = feats.index_select(0, kmap.in_idx[s:e]) @ w[k]
        out.index_add_(0, kmap.out_idx[s:e], part.to(acc_dtype))
    return out.to(feats.dtype)


def weight_gradient(feats: Tensor, grad_out: Tensor, kmap: KernelMap, kernel_volume: int) -> Tensor:
    """``dW[k] = feats[in_k]^T @ grad_out[out_k]``: ``[K, C_in, C_out]``."""
    gw = feats.new_zeros(kernel_volume, feats.shape[1], grad_out.shape[1])
    for k, s, e in kmap.offset_slices():
        if k == kmap.identity:
            torch.mm(feats.t(), grad_out, out=gw[k])
        else:
            a = feats.index_select(0, kmap.in_idx[s:e])
            b = grad_out.index_select(0, kmap.out_idx[s:e])
            torch.mm(a.t(), b, out=gw[k])
    return gw


class _SparseConvFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return gather_gemm_scatter(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = gather_gemm_scatter(grad_out, weight.transpose(1, 2), kmap.transpose())
        if ctx.needs_input_grad[1]:
            grad_weight = weight_gradient(feats.to(grad_out.dtype), grad_out, kmap, kmap.kernel_volume)
            grad_weight = grad_weight.to(weight.dtype)
        return grad_feats, grad_weight, None


def sparse_conv(feats: Tensor, weight: Tensor, kmap: KernelMap, bias: Tensor | None = None) -> Tensor:
    """Sparse convolution ``[n_in, C_in] -> [n_out, C_out]`` over ``kmap`` with autograd.

    weight: ``[K, C_in, C_out]`` where offset ``k`` follows :func:`kernel_offsets` order.
    An empty input or map gives a zero-row (or all-bias) output; it never raises for emptiness.
    """
    _check(feats, weight, kmap)
    if torch.is_autocast_enabled(feats.device.type):
        dtype = torch.get_autocast_dtype(feats.device.type)
        feats, weight = feats.to(dtype), weight.to(dtype)
        with torch.autocast(feats.device.type, enabled=False):
            out = _SparseConvFn.apply(feats, weight, kmap)
    else:
        out = _SparseConvFn.apply(feats, weight.to(feats.dtype), kmap)
    if bias is not None:
        out = out + bias.to(out.dtype)
    return out
