"""Invariant inner product ``Σ_{i without e0} x[i]·y[i]``: (..., 16) × (..., 16) -> (..., 1).

One coalesced [BLOCK, 16] tile per operand, a constexpr bit mask of the 8 e0-free components
(derived from ``tables.INNER_PRODUCT_INDICES``), a row sum. The 8 components touch every 32-byte
sector of a row, so reading all 16 costs no extra DRAM traffic.

Bytes-moved floor (fp32, R rows): forward 2·64·R + 4·R, backward 4·64·R + 4·R.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from hpga_fast.pga import tables

from ._common import bucket, cdiv, empty, tune_bench
from ._launch import launch
from ._mv_rows import as_rows, check_mv, float_dtype, needs_i64, reduce_to, row_configs

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

# bit i set <=> component i enters the inner product
INNER_MASK = sum(1 << i for i in tables.INNER_PRODUCT_INDICES)

_CONFIGS = row_configs()

# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@triton.autotune(configs=_CONFIGS, key=["N_BUCKET"], do_bench=tune_bench)
@triton.jit
def _inner_fwd_kernel(
    x_ptr, y_ptr, o_ptr, n_rows, N_BUCKET, sxr, sxc, syr, syc,
    MASK: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    pid = tl.program_id(0)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    cols = tl.arange(0, 16)
    rmask = rows < n_rows
    m = ((MASK >> cols) & 1) == 1
    x = tl.load(x_ptr + rows[:, None] * sxr + cols[None, :] * sxc, mask=rmask[:, None], other=0.0)
    y = tl.load(y_ptr + rows[:, None] * syr + cols[None, :] * syc, mask=rmask[:, None], other=0.0)
    p = tl.where(m[None, :], x.to(tl.float32) * y.to(tl.float32), 0.0)
    tl.store(o_ptr + rows, tl.sum(p, axis=1).to(o_ptr.dtype.element_ty), mask=rmask)


@triton.autotune(configs=_CONFIGS, key=["N_BUCKET", "NEED_X", "NEED_Y"], do_bench=tune_bench)
@triton.jit
def _inner_bwd_kernel(
    x_ptr, y_ptr, g_ptr, gx_ptr, gy_ptr, n_rows, N_BUCKET, sxr, sxc, syr, syc, sg,
    MASK: tl.constexpr, NEED_X: tl.constexpr, NEED_Y: tl.constexpr,
    I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    pid = tl.program_id(0)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    cols = tl.arange(0, 16)
    rmask = rows < n_rows
    m = ((MASK >> cols) & 1) == 1
    g = tl.load(g_ptr + rows * sg, mask=rmask, other=0.0).to(tl.float32)
    out_offs = rows[:, None] * 16 + cols[None, :]
    if NEED_X:
        y = tl.load(
            y_ptr + rows[:, None] * syr + cols[None, :] * syc, mask=rmask[:, None], other=0.0
        )
        gx = tl.where(m[None, :], g[:, None] * y.to(tl.float32), 0.0)
        tl.store(gx_ptr + out_offs, gx.to(gx_ptr.dtype.element_ty), mask=rmask[:, None])
    if NEED_Y:
        x = tl.load(
            x_ptr + rows[:, None] * sxr + cols[None, :] * sxc, mask=rmask[:, None], other=0.0
        )
        gy = tl.where(m[None, :], g[:, None] * x.to(tl.float32), 0.0)
        tl.store(gy_ptr + out_offs, gy.to(gy_ptr.dtype.element_ty), mask=rmask[:, None])


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _grid(meta, n_rows):
    return (cdiv(n_rows, meta["BLOCK"]),)


def inner_forward(x2: torch.Tensor, y2: torch.Tensor) -> torch.Tensor:
    """``(rows,)`` inner products of two (rows, 16) views."""
    n = x2.shape[0]
    out = empty((n,), x2.device, x2.dtype)
    if n == 0:
        return out
    launch(_inner_fwd_kernel, lambda m: _grid(m, n),
        x2, y2, out, n, bucket(n), x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1),
        MASK=INNER_MASK, I64=needs_i64(n, x2.stride(0), y2.stride(0)),
    )  # fmt: skip
    return out


def inner_backward(x2, y2, g1, need_x=True, need_y=True):
    """``(gx, gy)`` (rows, 16) from the (rows,) upstream gradient ``g1``."""
    n = x2.shape[0]
    gx = empty((n, 16), x2.device, x2.dtype) if need_x else None
    gy = empty((n, 16), y2.device, y2.dtype) if need_y else None
    if n == 0 or not (need_x or need_y):
        return gx, gy
    launch(_inner_bwd_kernel, lambda m: _grid(m, n),
        x2, y2, g1, gx if need_x else x2, gy if need_y else y2, n, bucket(n),
        x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1), g1.stride(0),
        MASK=INNER_MASK, NEED_X=need_x, NEED_Y=need_y,
        I64=needs_i64(n, x2.stride(0), y2.stride(0), g1.stride(0)),
    )  # fmt: skip
    return gx, gy


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------


class InnerProductFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y):
        check_mv(x, "x")
        check_mv(y, "y")
        shape = torch.broadcast_shapes(x.shape, y.shape)
        dtype = float_dtype(x, y)
        out = inner_forward(as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape))
        ctx.save_for_backward(x, y)
        ctx.shape, ctx.dtype = shape, dtype
        return out.view(*shape[:-1], 1)

    @staticmethod
    def backward(ctx, g):
        x, y = ctx.saved_tensors
        need_x, need_y = ctx.needs_input_grad[:2]
        shape, dtype = ctx.shape, ctx.dtype
        g1 = g.to(dtype).expand(*shape[:-1], 1).reshape(-1)
        gx, gy = inner_backward(
            as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape), g1, need_x, need_y
        )
        gx = reduce_to(gx.view(shape), x.shape, x.dtype) if need_x else None
        gy = reduce_to(gy.view(shape), y.shape, y.dtype) if need_y else None
        return gx, gy


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def inner_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Invariant inner product over the 8 components without e0.

    Parameters
    ----------
    x, y : (..., 16)
        Leading dims broadcast against each other; float32/bfloat16/float16, any strides.

    Returns
    -------
    (broadcast(...), 1)
        Differentiable in x and y.
    """
    return InnerProductFunction.apply(x, y)
