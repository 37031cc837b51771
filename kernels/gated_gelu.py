"""Scalar-gated GELU on multivectors plus exact GELU on the scalar channels, one launch.

``y = x · σ(u)``, ``u = c·(g + 0.044715 g³)``, ``c = 2√(2/π)``, ``g = x[..., 0]`` (the tanh-approx
GELU(g)/g as a gate on every component); ``s_out = s · Φ(s)`` (exact erf GELU).

Programs ``[0, n_x)`` take (BLOCK_R multivectors × 16) tiles of x — 16 contiguous values per
row, so the loads are fully coalesced and the gate is a row reduction in registers; programs
``[n_x, n_x + n_s)`` take flat BLOCK_S chunks of s. Backward recomputes the gate from x:

    dx_k = dy_k · σ(u) + [k = 0] · (Σ_j dy_j x_j) · σ(u)(1 − σ(u)) · c · (1 + 3·0.044715 g²)
    ds   = dy · (Φ(s) + s · φ(s))

Bytes-moved floor (fp32): forward 8·M·(16C + S), backward 12·M·(16C + S) bytes. hPGA shape
4096 rows × (16·16 + 32): 9.4 MB fwd; large 65536 rows × 16·64: 537 MB fwd.
"""

from __future__ import annotations

import math

import torch
import triton
import triton.language as tl

from hpga_fast.pga.layers import GELU_C

from ._common import cdiv, empty
from ._launch import launch

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

_CUBIC = 0.044715  # the tanh-GELU cubic coefficient (the reference's literal)
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_BLOCK_R = 128  # multivectors per program (2048 values)
_BLOCK_S = 1024  # scalars per program


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


@triton.jit
def _gate(g, C: tl.constexpr, CUBIC: tl.constexpr):
    return tl.sigmoid(C * (g + CUBIC * g * g * g))


# ---------------------------------------------------------------------------------------------
# Forward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _gelu_fwd_kernel(
    x_ptr,
    y_ptr,
    s_ptr,
    so_ptr,
    R,
    NS,
    n_x_blocks,
    stride_xr,
    stride_yr,
    C: tl.constexpr,
    CUBIC: tl.constexpr,
    INV_SQRT2: tl.constexpr,
    HAS_S: tl.constexpr,
    BLOCK_R: tl.constexpr,
    BLOCK_S: tl.constexpr,
):
    pid = tl.program_id(0)
    if pid < n_x_blocks:
        rows = pid * BLOCK_R + tl.arange(0, BLOCK_R)
        rows64 = rows.to(tl.int64)
        comp = tl.arange(0, 16)
        mask = (rows < R)[:, None]
        x = tl.load(x_ptr + rows64[:, None] * stride_xr + comp[None, :], mask=mask, other=0.0)
        xf = x.to(tl.float32)
        g = tl.sum(tl.where(comp[None, :] == 0, xf, 0.0), axis=1)
        y = xf * _gate(g, C, CUBIC)[:, None]
        tl.store(
            y_ptr + rows64[:, None] * stride_yr + comp[None, :],
            y.to(y_ptr.dtype.element_ty),
            mask=mask,
        )
    elif HAS_S:
        offs = (pid - n_x_blocks).to(tl.int64) * BLOCK_S + tl.arange(0, BLOCK_S)
        smask = offs < NS
        s = tl.load(s_ptr + offs, mask=smask, other=0.0).to(tl.float32)
        so = 0.5 * s * (1.0 + tl.math.erf(s * INV_SQRT2))
        tl.store(so_ptr + offs, so.to(so_ptr.dtype.element_ty), mask=smask)


# ---------------------------------------------------------------------------------------------
# Backward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _gelu_bwd_kernel(
    x_ptr,
    dy_ptr,
    dx_ptr,
    s_ptr,
    dso_ptr,
    ds_ptr,
    R,
    NS,
    n_x_blocks,
    stride_xr,
    stride_dyr,
    stride_dyk,
    stride_dxr,
    C: tl.constexpr,
    CUBIC: tl.constexpr,
    INV_SQRT2: tl.constexpr,
    INV_SQRT_2PI: tl.constexpr,
    HAS_S: tl.constexpr,
    BLOCK_R: tl.constexpr,
    BLOCK_S: tl.constexpr,
):
    pid = tl.program_id(0)
    if pid < n_x_blocks:
        rows = pid * BLOCK_R + tl.arange(0, BLOCK_R)
        rows64 = rows.to(tl.int64)
        comp = tl.arange(0, 16)
        mask = (rows < R)[:, None]
        xf = tl.load(x_ptr + rows64[:, None] * stride_xr + comp[None, :], mask=mask, other=0.0).to(
            tl.float32
        )
        dy = tl.load(
            dy_ptr + rows64[:, None] * stride_dyr + comp[None, :] * stride_dyk, mask=mask, other=0.0
        ).to(tl.float32)
        is0 = comp[None, :] == 0
        g = tl.sum(tl.where(is0, xf, 0.0), axis=1)
        sig = _gate(g, C, CUBIC)
        dot = tl.sum(dy * xf, axis=1)
        dg = dot * sig * (1.0 - sig) * C * (1.0 + 3.0 * CUBIC * g * g)
        dx = dy * sig[:, None] + tl.where(is0, dg[:, None], 0.0)
        tl.store(
            dx_ptr + rows64[:, None] * stride_dxr + comp[None, :],
            dx.to(dx_ptr.dtype.element_ty),
            mask=mask,
        )
    elif HAS_S:
        offs = (pid - n_x_blocks).to(tl.int64) * BLOCK_S + tl.arange(0, BLOCK_S)
        smask = offs < NS
        s = tl.load(s_ptr + offs, mask=smask, other=0.0).to(tl.float32)
        # Names differ from the multivector branch: Triton merges both branches' variables and
        # rejects one name with two block shapes.
        gs = tl.load(dso_ptr + offs, mask=smask, other=0.0).to(tl.float32)
        cdf = 0.5 * (1.0 + tl.math.erf(s * INV_SQRT2))
        pdf = INV_SQRT_2PI * tl.exp(-0.5 * s * s)
        tl.store(ds_ptr + offs, (gs * (cdf + s * pdf)).to(ds_ptr.dtype.element_ty), mask=smask)


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _empty(shape, like):
    return empty(shape, like.device, like.dtype)


def _launch_fwd(x2, s1):
    r = x2.shape[0]
    ns = 0 if s1 is None else s1.numel()
    y = _empty((r, 16), x2)
    so = None if s1 is None else _empty((ns,), s1)
    nbx = cdiv(r, _BLOCK_R)
    nbs = cdiv(ns, _BLOCK_S)
    if nbx + nbs == 0:
        return y, so
    launch(_gelu_fwd_kernel, (nbx + nbs,),
        x2,
        y,
        s1 if s1 is not None else x2,
        so if so is not None else y,
        r,
        ns,
        nbx,
        x2.stride(0),
        y.stride(0),
        C=GELU_C,
        CUBIC=_CUBIC,
        INV_SQRT2=_INV_SQRT2,
        HAS_S=s1 is not None,
        BLOCK_R=_BLOCK_R,
        BLOCK_S=_BLOCK_S,
        num_warps=4,
    )
    return y, so


def _launch_bwd(x2, dy, s1, dso, need_x, need_s):
    r = x2.shape[0]
    has_dy = need_x and dy is not None
    has_s = need_s and dso is not None and s1 is not None
    ns = s1.numel() if has_s else 0
    dx = _empty((r, 16), x2) if has_dy else None
    ds = _empty((ns,), s1) if has_s else None
    nbx = cdiv(r, _BLOCK_R) if has_dy else 0
    nbs = cdiv(ns, _BLOCK_S)
    if nbx + nbs == 0:
        return dx, ds
    if has_s:
        dso = dso.reshape(-1)
        if dso.stride(0) != 1:
            dso = dso.contiguous()
    dy_ = dy if has_dy else x2
    launch(_gelu_bwd_kernel, (nbx + nbs,),
        x2,
        dy_,
        dx if has_dy else x2,
        s1 if has_s else x2,
        dso if has_s else x2,
        ds if has_s else x2,
        r,
        ns,
        nbx,
        x2.stride(0),
        dy_.stride(0),
        dy_.stride(1),
        dx.stride(0) if has_dy else 0,
        C=GELU_C,
        CUBIC=_CUBIC,
        INV_SQRT2=_INV_SQRT2,
        INV_SQRT_2PI=_INV_SQRT_2PI,
        HAS_S=has_s,
        BLOCK_R=_BLOCK_R,
        BLOCK_S=_BLOCK_S,
        num_warps=4,
    )
    return dx, ds


# ---------------------------------------------------------------------------------------------
# autograd.Function
# ---------------------------------------------------------------------------------------------


class _GatedGelu(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x2, s1):
        ctx.set_materialize_grads(False)
        y, so = _launch_fwd(x2, s1)
        ctx.save_for_backward(x2, s1)
        return y, so

    @staticmethod
    def backward(ctx, dy, dso):
        x2, s1 = ctx.saved_tensors
        need_x, need_s = ctx.needs_input_grad[:2]
        dx, ds = _launch_bwd(x2, dy, s1, dso, need_x, need_s)
        return dx, ds


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def gated_gelu(x: torch.Tensor, s: torch.Tensor | None = None):
    """Scalar-gated GELU (``hpga_fast.pga.layers.gated_gelu``).

    Parameters
    ----------
    x : (..., C, 16) (any leading shape; fp32 / bf16 / fp16)
    s : (..., S) or None (any shape; exact GELU elementwise)

    Returns
    -------
    y : x's shape and dtype, ``x · σ(2√(2/π)(g + 0.044715 g³))`` with g = x[..., 0];
    s_gelu : s's shape or None
    """
    if not isinstance(x, torch.Tensor) or x.ndim < 1 or x.shape[-1] != 16:
        raise ValueError(f"x must have shape (..., 16), got {tuple(getattr(x, 'shape', ()))}")
    x2 = x.reshape(-1, 16)
    if x2.stride(1) != 1:
        x2 = x2.contiguous()
    s1 = None
    if s is not None:
        s1 = s.reshape(-1)
        if s1.numel() and s1.stride(0) != 1:
            s1 = s1.contiguous()
    y, so = _GatedGelu.apply(x2, s1)
    return y.reshape(x.shape), None if so is None else so.reshape(s.shape)
