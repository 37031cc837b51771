"""Equivariant join ``reference[..., 14] · dual(dual(x) ∧ dual(y))``: 81 unrolled terms, fused.

The two input duals and the output dual are folded into one bilinear term list (``join_terms()``,
generated into ``_bilinear_generated.py``), so a row costs 81 FMAs plus the scale. ``reference``
contributes only its e123 component: the launcher takes ``reference[..., 14]`` broadcast to the
rows as a 1-D view (a stride-0 or strided view when possible, else a copy of one float per row,
1/48 of the row traffic).

Backward, per row, with J = the unscaled join and r the scale:
``gx = r · Jx(g)``, ``gy = r · Jy(g)`` (``Jx(g)[j] = Σ s·g[o]·y[k]``), and the scale's gradient
``Σ_o g[o] J[o] = Σ_j x[j] · Jx(g)[j]`` (bilinearity), so it costs 16 extra FMAs instead of
recomputing the 81-term forward. It is written per row (a partial) and reduced over the broadcast
dims of ``reference`` by a torch sum: no atomics.

Bytes-moved floor (fp32, R rows): forward 3·64·R + 4·R (x, y, z, scale), backward 5·64·R + 8·R.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._bilinear_generated import join_bwd_x, join_bwd_y, join_fwd, load16, store16
from ._common import bucket, cdiv, empty, tune_bench
from ._launch import launch
from ._mv_rows import as_rows, check_mv, float_dtype, needs_i64, reduce_to, row_configs

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

# Row load/store strategy, as in geometric_product.LOAD_TILE (compare both on the GPU).
LOAD_TILE = True
REF_COMPONENT = 14  # e123

_CONFIGS = row_configs()

# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@triton.autotune(configs=_CONFIGS, key=["N_BUCKET", "TILE"], do_bench=tune_bench)
@triton.jit
def _join_fwd_kernel(
    x_ptr, y_ptr, r_ptr, z_ptr, n_rows, N_BUCKET,
    sxr, sxc, syr, syc, sr,
    TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """z = r · join(x, y) on BLOCK rows; r is one scale per row (stride sr)."""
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
    r = tl.load(r_ptr + rows * sr, mask=mask, other=0.0).to(tl.float32)
    (z0, z1, z2, z3, z4, z5, z6, z7, z8, z9, z10, z11, z12, z13, z14, z15) = join_fwd(
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
        y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
    )  # fmt: skip
    store16(
        z_ptr, rows, mask, 16, 1,
        r * z0, r * z1, r * z2, r * z3, r * z4, r * z5, r * z6, r * z7,
        r * z8, r * z9, r * z10, r * z11, r * z12, r * z13, r * z14, r * z15,
        BLOCK, TILE,
    )  # fmt: skip


@triton.autotune(
    configs=_CONFIGS,
    key=["N_BUCKET", "NEED_X", "NEED_Y", "NEED_R", "TILE"],
    do_bench=tune_bench,
)
@triton.jit
def _join_bwd_kernel(
    x_ptr, y_ptr, r_ptr, g_ptr, gx_ptr, gy_ptr, gr_ptr, n_rows, N_BUCKET,
    sxr, sxc, syr, syc, sr, sgr, sgc,
    NEED_X: tl.constexpr, NEED_Y: tl.constexpr, NEED_R: tl.constexpr,
    NEED_JX: tl.constexpr, LOAD_X: tl.constexpr,
    TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """gx, gy (rows, 16) and the per-row scale gradient gr (rows,) of z = r · join(x, y)."""
    pid = tl.program_id(0)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    mask = rows < n_rows
    (g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15) = load16(
        g_ptr, rows, mask, sgr, sgc, BLOCK, TILE
    )
    r = tl.load(r_ptr + rows * sr, mask=mask, other=0.0).to(tl.float32)
    if LOAD_X:
        (x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15) = load16(
            x_ptr, rows, mask, sxr, sxc, BLOCK, TILE
        )
    if NEED_JX:
        (y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15) = load16(
            y_ptr, rows, mask, syr, syc, BLOCK, TILE
        )
        (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15) = join_bwd_x(
            y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, y13, y14, y15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
        if NEED_X:
            store16(
                gx_ptr, rows, mask, 16, 1,
                r * a0, r * a1, r * a2, r * a3, r * a4, r * a5, r * a6, r * a7,
                r * a8, r * a9, r * a10, r * a11, r * a12, r * a13, r * a14, r * a15,
                BLOCK, TILE,
            )  # fmt: skip
        if NEED_R:
            gr = (
                x0 * a0 + x1 * a1 + x2 * a2 + x3 * a3 + x4 * a4 + x5 * a5 + x6 * a6 + x7 * a7
                + x8 * a8 + x9 * a9 + x10 * a10 + x11 * a11 + x12 * a12 + x13 * a13
                + x14 * a14 + x15 * a15
            )
            tl.store(gr_ptr + rows, gr, mask=mask)
    if NEED_Y:
        (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15) = join_bwd_y(
            x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
        store16(
            gy_ptr, rows, mask, 16, 1,
            r * b0, r * b1, r * b2, r * b3, r * b4, r * b5, r * b6, r * b7,
            r * b8, r * b9, r * b10, r * b11, r * b12, r * b13, r * b14, r * b15,
            BLOCK, TILE,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _grid(meta, n_rows):
    return (cdiv(n_rows, meta["BLOCK"]),)


def scale_rows(reference: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """``reference[..., 14]`` broadcast to ``batch`` as a 1-D view (copied only when needed)."""
    r = reference[..., REF_COMPONENT]
    if tuple(r.shape) != tuple(batch):
        r = r.expand(batch)
    try:
        return r.view(-1)
    except RuntimeError:
        return r.reshape(-1)


def join_forward(x2, y2, r1, tile: bool | None = None):
    """``z (rows, 16)`` = r1[:, None] · join(x2, y2) for (rows, 16) views and a (rows,) view."""
    n = x2.shape[0]
    z = empty((n, 16), x2.device, x2.dtype)
    if n == 0:
        return z
    tile = LOAD_TILE if tile is None else tile
    i64 = needs_i64(n, x2.stride(0), y2.stride(0), r1.stride(0))
    launch(_join_fwd_kernel, lambda m: _grid(m, n),
        x2, y2, r1, z, n, bucket(n),
        x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1), r1.stride(0),
        TILE=tile, I64=i64,
    )  # fmt: skip
    return z


def join_backward(x2, y2, r1, g2, need_x=True, need_y=True, need_r=True, tile=None):
    """``(gx (rows, 16), gy (rows, 16), gr (rows,) float32)``; None where not needed."""
    n = x2.shape[0]
    gx = empty((n, 16), x2.device, x2.dtype) if need_x else None
    gy = empty((n, 16), y2.device, y2.dtype) if need_y else None
    gr = empty((n,), x2.device, torch.float32) if need_r else None
    if n == 0 or not (need_x or need_y or need_r):
        return gx, gy, gr
    tile = LOAD_TILE if tile is None else tile
    i64 = needs_i64(n, x2.stride(0), y2.stride(0), r1.stride(0), g2.stride(0))
    launch(_join_bwd_kernel, lambda m: _grid(m, n),
        x2, y2, r1, g2,
        gx if need_x else g2, gy if need_y else g2, gr if need_r else r1,
        n, bucket(n),
        x2.stride(0), x2.stride(1), y2.stride(0), y2.stride(1), r1.stride(0),
        g2.stride(0), g2.stride(1),
        NEED_X=need_x, NEED_Y=need_y, NEED_R=need_r,
        NEED_JX=need_x or need_r, LOAD_X=need_y or need_r,
        TILE=tile, I64=i64,
    )  # fmt: skip
    return gx, gy, gr


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------


class JoinFunction(torch.autograd.Function):
    """``r · join(x, y)`` with broadcasting; saves only the inputs."""

    @staticmethod
    def forward(ctx, x, y, reference):
        check_mv(x, "x")
        check_mv(y, "y")
        check_mv(reference, "reference")
        shape = torch.broadcast_shapes(x.shape, y.shape, (*reference.shape[:-1], 1))
        dtype = float_dtype(x, y)
        r1 = scale_rows(reference, shape[:-1])
        ctx.tile = LOAD_TILE  # fixed at forward time, so the backward matches it
        z = join_forward(as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape), r1, ctx.tile)
        ctx.save_for_backward(x, y, reference)
        ctx.shape, ctx.dtype = shape, dtype
        return z.view(shape)

    @staticmethod
    def backward(ctx, g):
        x, y, reference = ctx.saved_tensors
        need_x, need_y, need_r = ctx.needs_input_grad[:3]
        shape, dtype = ctx.shape, ctx.dtype
        gx, gy, gr = join_backward(
            as_rows(x.to(dtype), shape), as_rows(y.to(dtype), shape),
            scale_rows(reference, shape[:-1]), as_rows(g.to(dtype), shape),
            need_x, need_y, need_r, ctx.tile,
        )  # fmt: skip
        gx = reduce_to(gx.view(shape), x.shape, x.dtype) if need_x else None
        gy = reduce_to(gy.view(shape), y.shape, y.dtype) if need_y else None
        gref = None
        if need_r:
            # per-row partials reduced over the dims along which reference was broadcast
            g14 = gr.view(shape[:-1]).sum_to_size(reference.shape[:-1])
            gref = torch.zeros_like(reference)
            gref[..., REF_COMPONENT] = g14.to(reference.dtype)
        return gx, gy, gref


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def join(x: torch.Tensor, y: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Equivariant join ``reference[..., 14] · dual(dual(x) ∧ dual(y))`` (81-term fused kernel).

    Parameters
    ----------
    x, y : (..., 16)
        Leading dims broadcast against each other; float32/bfloat16/float16, any strides.
    reference : (..., 16)
        Broadcastable to the rows (e.g. (B, 1, 16) against x (B, C, 16)); only its e123
        component (index 14) is read.

    Returns
    -------
    (broadcast(...), 16)
        Differentiable in x, y and reference.
    """
    return JoinFunction.apply(x, y, reference)
