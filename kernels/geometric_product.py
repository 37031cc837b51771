"""Geometric product of multivectors: the 192 non-zero terms, unrolled, fused forward and backward.

GATr computes ``einsum("ijk,...j,...k->...i", table, x, y)`` on a dense 16×16×16 table (4096
multiply-adds and a 16×-wide intermediate per row); here each row's 16 + 16 components are loaded
once, the 192 terms of ``product_terms("gp")`` run unrolled in registers (generated into
``_bilinear_generated.py``), and 16 components are stored. The backward recomputes from x, y and
the upstream gradient (``gx[j] = Σ s·g[o]·y[k]``, ``gy[k] = Σ s·g[o]·x[j]``) in ONE kernel that
writes both gradients; nothing but the inputs is saved.

The outer product (``outer_product.py``) runs the same kernels with ``KIND = 1``.

Bytes-moved floor (fp32, R rows): forward 3·64·R (read x, y; write z), backward 5·64·R (read
x, y, g; write gx, gy). At 4096 × 16 × 64 rows (R = 4.19 M) that is 0.81 GB + 1.34 GB, i.e.
0.27 ms + 0.45 ms at 2.97 TB/s; the arithmetic (192 / 384 FMA per row) is ~3 % of an H100's FP32
rate at that bandwidth, so both kernels are memory bound.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._bilinear_generated import (
    gp_bwd_x,
    gp_bwd_y,
    gp_fwd,
    load16,
    outer_bwd_x,
    outer_bwd_y,
    outer_fwd,
    store16,
)
from ._common import bucket, cdiv, empty, tune_bench
from ._launch import launch
from ._mv_rows import as_rows, check_mv, float_dtype, needs_i64, reduce_to, row_configs

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

# How a row's 16 components are read and written.
#   True:  one coalesced [BLOCK, 16] tile (128-bit vector accesses), split into 16 column
#          vectors by an in-register reshape/split tree (tl.split / tl.join).
#   False: 16 strided loads (stride 64 B); each warp access touches 32 lines that the following 15
#          loads hit in L1, so DRAM traffic is the same but L1 transactions are 16×.
# Both are correct; which one is faster is a property of the compiler's layouts: compare them on
# the GPU (`hpga_fast/profile/cases/geometric_product.py` times both).
LOAD_TILE = True

KIND_GP = 0
KIND_OUTER = 1

_CONFIGS = row_configs()

# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@triton.autotune(configs=_CONFIGS, key=["N_BUCKET", "KIND", "TILE"], do_bench=tune_bench)
@triton.jit
def _bilinear_fwd_kernel(
    x_ptr, y_ptr, z_ptr, n_rows, N_BUCKET,
    sxr, sxc, syr, syc,
    KIND: tl.constexpr, TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """z = x ∘ y (∘ = gp for KIND 0, outer for KIND 1) on BLOCK rows; z contiguous (rows, 16)."""
    pid = tl.program_id(0)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    mask = rows < n_rows
    (x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15) = load16(
        x_ptr, rows, mask, sxr, sxc, BLOCK, TILE
    )
    (y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15) = load16(
        y_ptr, rows, mask, syr, syc, BLOCK, TILE
    )
    if KIND == 0:
        (z0, z1, z2, z3, z4, z5, z6, z7, z8, z9, z10, z11, z12, z13, z14, z15) = gp_fwd(
            x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
            y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
        )  # fmt: skip
    else:
        (z0, z1, z2, z3, z4, z5, z6, z7, z8, z9, z10, z11, z12, z13, z14, z15) = outer_fwd(
            x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
            y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
        )  # fmt: skip
    store16(
        z_ptr, rows, mask, 16, 1,
        z0, z1, z2, z3, z4, z5, z6, z7, z8, z9, z10, z11, z12, z13, z14, z15,
        BLOCK, TILE,
    )  # fmt: skip


@triton.autotune(
    configs=_CONFIGS,
    key=["N_BUCKET", "KIND", "NEED_X", "NEED_Y", "TILE"],
    do_bench=tune_bench,
)
@triton.jit
def _bilinear_bwd_kernel(
    x_ptr, y_ptr, g_ptr, gx_ptr, gy_ptr, n_rows, N_BUCKET,
    sxr, sxc, syr, syc, sgr, sgc,
    KIND: tl.constexpr, NEED_X: tl.constexpr, NEED_Y: tl.constexpr,
    TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """Both input gradients of z = x ∘ y from the upstream g, recomputed from x and y."""
    pid = tl.program_id(0)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    mask = rows < n_rows
    (g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15) = load16(
        g_ptr, rows, mask, sgr, sgc, BLOCK, TILE
    )
    if NEED_X:
        (y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15) = load16(
            y_ptr, rows, mask, syr, syc, BLOCK, TILE
        )
        if KIND == 0:
            (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15) = gp_bwd_x(
                y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
                g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
            )  # fmt: skip
        else:
            (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15) = outer_bwd_x(
                y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
                g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
            )  # fmt: skip
        store16(
            gx_ptr, rows, mask, 16, 1,
            a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15,
            BLOCK, TILE,
        )  # fmt: skip
    if NEED_Y:
        (x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15) = load16(
            x_ptr, rows, mask, sxr, sxc, BLOCK, TILE
        )
        if KIND == 0:
            (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15) = gp_bwd_y(
                x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
                g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
            )  # fmt: skip
        else:
            (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15) = outer_bwd_y(
                x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
                g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
            )  # fmt: skip
        store16(
            gy_ptr, rows, mask, 16, 1,
            b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15,
            BLOCK, TILE,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Launchers (2-D row views in, contiguous (rows, 16) buffers out)
# ---------------------------------------------------------------------------------------------


def _grid(meta, n_rows):
    return (cdiv(n_rows, meta["BLOCK"]),)


def bilinear_forward(x2: torch.Tensor, y2: torch.Tensor, kind: int, tile: bool | None = None):
    """``z (rows, 16)`` of the product ``kind`` on two ``(rows, 16)`` views (any strides)."""
    n = x2.shape[0]
    z = empty((n, 16), x2.device, x2.dtype)
    if n == 0:
        return z
    tile = LOAD_TILE if tile is None else tile
    i64 = needs_i64(n, x2.stride(0), y2.stride(0))
    launch(_bilinear_fwd_kernel, lambda m: _grid(m, n),
        x2, y2, z, n, bucket(n),
        x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1),
        KIND=kind, TILE=tile, I64=i64,
    )  # fmt: skip
    return z


def bilinear_backward(
    x2: torch.Tensor, y2: torch.Tensor, g2: torch.Tensor, kind: int,
    need_x: bool = True, need_y: bool = True, tile: bool | None = None,
):  # fmt: skip
    """``(gx, gy)`` (rows, 16) each (None where not needed) of the product ``kind``."""
    n = x2.shape[0]
    gx = empty((n, 16), x2.device, x2.dtype) if need_x else None
    gy = empty((n, 16), y2.device, y2.dtype) if need_y else None
    if n == 0 or not (need_x or need_y):
        return gx, gy
    tile = LOAD_TILE if tile is None else tile
    i64 = needs_i64(n, x2.stride(0), y2.stride(0), g2.stride(0))
    launch(_bilinear_bwd_kernel, lambda m: _grid(m, n),
        x2, y2, g2, gx if need_x else g2, gy if need_y else g2, n, bucket(n),
        x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1), g2.stride(0), g2.stride(1),
        KIND=kind, NEED_X=need_x, NEED_Y=need_y, TILE=tile, I64=i64,
    )  # fmt: skip
    return gx, gy


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------


class BilinearProductFunction(torch.autograd.Function):
    """``x ∘ y`` with broadcasting over leading dims; saves only the (unbroadcast) inputs."""

    @staticmethod
    def forward(ctx, x, y, kind: int):
        check_mv(x, "x")
        check_mv(y, "y")
        shape = torch.broadcast_shapes(x.shape, y.shape)
        dtype = float_dtype(x, y)
        # the load strategy is fixed at forward time so that the backward (run later) matches it
        ctx.tile = LOAD_TILE
        z = bilinear_forward(
            as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape), kind, ctx.tile
        )
        ctx.save_for_backward(x, y)
        ctx.kind, ctx.shape, ctx.dtype = kind, shape, dtype
        return z.view(shape)

    @staticmethod
    def backward(ctx, g):
        x, y = ctx.saved_tensors
        need_x, need_y = ctx.needs_input_grad[:2]
        shape, dtype = ctx.shape, ctx.dtype
        gx, gy = bilinear_backward(
            as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape),
            as_rows(g.to(dtype), shape), ctx.kind, need_x, need_y, ctx.tile,
        )  # fmt: skip
        gx = reduce_to(gx.view(shape), x.shape, x.dtype) if need_x else None
        gy = reduce_to(gy.view(shape), y.shape, y.dtype) if need_y else None
        return gx, gy, None


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def geometric_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Geometric product ``x y`` of PGA multivectors (192-term fused Triton kernel).

    Parameters
    ----------
    x, y : (..., 16)
        Multivectors whose leading dims broadcast against each other; float32, bfloat16 or
        float16 (math in float32). Any strides.

    Returns
    -------
    (broadcast(...), 16)
        In the promoted input dtype. Differentiable in x and y (hand-written backward).
    """
    return BilinearProductFunction.apply(x, y, KIND_GP)
