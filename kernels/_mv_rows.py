"""Host-side helpers shared by the row-wise multivector kernels (gp, outer, join, inner, bilinear).

The kernels see every operand as a 2-D ``(rows, 16)`` view with a row stride and a component
stride, so contiguous tensors, strided views and stride-0 broadcasts pass without a copy; only a
broadcast that cannot be expressed with one row stride (e.g. ``(B, 1, 16)`` against
``(B, C, 16)``) is materialised.
"""

from __future__ import annotations

import torch
import triton

from ._config import SINGLE_CONFIG


def check_mv(t: torch.Tensor, name: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < 1 or t.shape[-1] != 16:
        raise ValueError(f"{name} must have shape (..., 16), got {tuple(t.shape)}")


def as_rows(t: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """``t`` broadcast to ``shape (..., 16)`` as a ``(rows, 16)`` view; copies only when needed."""
    if tuple(t.shape) != tuple(shape):
        t = t.expand(shape)
    try:
        return t.view(-1, 16)
    except RuntimeError:
        return t.reshape(-1, 16)


def reduce_to(g: torch.Tensor, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
    """Gradient of a broadcast input: sum ``g`` over the broadcast dims, cast to the input dtype."""
    if tuple(g.shape) != tuple(shape):
        g = g.sum_to_size(shape)
    return g.to(dtype)


def needs_i64(n_rows: int, *row_strides: int) -> bool:
    """Whether row offsets can overflow int32 (then the kernels index in int64)."""
    return n_rows * max([16, *[abs(s) for s in row_strides]]) >= 2**31 - 1


def row_configs(blocks=(128, 256, 512, 1024), warps=(4, 8)) -> list[triton.Config]:
    """Autotune configs of the row kernels (one config under the interpreter: fast CPU tests)."""
    configs = [triton.Config({"BLOCK": b}, num_warps=w) for b in blocks for w in warps]
    return configs[:1] if SINGLE_CONFIG else configs


def float_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dt = tensors[0].dtype
    for t in tensors[1:]:
        dt = torch.promote_types(dt, t.dtype)
    if dt not in (torch.float32, torch.bfloat16, torch.float16):
        raise TypeError(f"the Triton kernels take float32/bfloat16/float16 inputs, got {dt}")
    return dt
