"""EquiLayerNorm: multivector norm and the scalar channels' layer norm in one launch.

``y = x / sqrt(clamp(mean_c <x_c, x_c>, eps))`` per item (the C·16 values of one row), where
``<·,·>`` sums the 8 components without e0 (``INNER_PRODUCT_INDICES``); scalars ``s (..., S)`` get
``F.layer_norm`` without affine parameters (eps 1e-5), rows handled by the same programs.

One pass per row group: each program loads a (BLOCK_M rows, C·16) register tile, reduces it in fp32
and writes the scaled tile, so x is read once and y written once. The backward recomputes the
statistics from x (nothing but the inputs is saved):

    r = clamp(q, eps)^(-1/2),  q = (1/C) Σ_ip x²
    dx = r·dy − [q ≥ eps] · (r³ / C) · (Σ_all dy·x) · x · ip_mask
    ds = rstd · (dy − mean(dy) − ŝ · mean(dy·ŝ)),  ŝ = (s − mean) · rstd

Bytes-moved floor (fp32): forward 8·M·(16C + S) bytes, backward 12·M·(16C + S) (reads x, dy, writes
dx). hPGA shape 4096 rows × (16·16 + 32): 9.4 MB fwd; large 65536 rows × 16·64: 537 MB fwd.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from hpga_fast.pga import tables
from hpga_fast.pga.layers import NORM_EPS

from ._common import cdiv, empty, next_pow2
from ._launch import launch

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

# Bit i set <=> component i enters the invariant inner product (derived, not typed in).
_IP_MASK = sum(1 << i for i in tables.INNER_PRODUCT_INDICES)
_SCALAR_LN_EPS = 1e-5  # F.layer_norm's default, which the reference uses
_MAX_ROW = 1 << 16  # widest row (C·16 values) held in one register tile


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


@triton.jit
def _ip_weight(cols, IP_MASK: tl.constexpr):
    """1.0 where column ``cols`` (of a flattened (C, 16) row) is an inner-product component."""
    comp = cols % 16
    return ((IP_MASK >> comp) & 1).to(tl.float32)


# ---------------------------------------------------------------------------------------------
# Forward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _ln_fwd_kernel(
    x_ptr, y_ptr, s_ptr, so_ptr,
    M, CK, S,
    stride_xm, stride_ym, stride_sm, stride_som,
    inv_c, eps, s_eps,
    IP_MASK: tl.constexpr, HAS_S: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_CK: tl.constexpr, BLOCK_S: tl.constexpr,
):
    pid = tl.program_id(0)
    rows = pid * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows64 = rows.to(tl.int64)
    cols = tl.arange(0, BLOCK_CK)
    mask = row_ok[:, None] & (cols < CK)[None, :]
    x = tl.load(x_ptr + rows64[:, None] * stride_xm + cols[None, :], mask=mask, other=0.0)
    xf = x.to(tl.float32)
    w = _ip_weight(cols, IP_MASK)
    q = tl.sum(xf * xf * w[None, :], axis=1) * inv_c
    r = 1.0 / tl.sqrt(tl.maximum(q, eps))
    y = xf * r[:, None]
    tl.store(y_ptr + rows64[:, None] * stride_ym + cols[None, :], y.to(y_ptr.dtype.element_ty),
             mask=mask)
    if HAS_S:
        sc = tl.arange(0, BLOCK_S)
        smask = row_ok[:, None] & (sc < S)[None, :]
        s = tl.load(s_ptr + rows64[:, None] * stride_sm + sc[None, :], mask=smask,
                    other=0.0).to(tl.float32)
        mean = tl.sum(s, axis=1) / S
        d = tl.where(smask, s - mean[:, None], 0.0)
        var = tl.sum(d * d, axis=1) / S
        rstd = 1.0 / tl.sqrt(var + s_eps)
        so = d * rstd[:, None]
        tl.store(so_ptr + rows64[:, None] * stride_som + sc[None, :],
                 so.to(so_ptr.dtype.element_ty), mask=smask)


# ---------------------------------------------------------------------------------------------
# Backward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _ln_bwd_kernel(
    x_ptr, dy_ptr, dx_ptr, s_ptr, dso_ptr, ds_ptr, ax_ptr, as_ptr, gr_ptr,
    M, CK, S, N_ITEMS,
    stride_xm, stride_dym, stride_dyk, stride_dxm,
    stride_sm, stride_dsom, stride_dsok, stride_dsm,
    stride_axm, stride_axk, stride_asm, stride_ask,
    inv_c, eps, s_eps, inv_nc,
    IP_MASK: tl.constexpr, HAS_DY: tl.constexpr, HAS_S: tl.constexpr,
    ADD_X: tl.constexpr, ADD_S: tl.constexpr, ADD_R: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_CK: tl.constexpr, BLOCK_S: tl.constexpr,
):
    """dx (and ds) of the layer norm; ADD_X / ADD_S add a second gradient of the same input
    (the skip branch of a pre-norm block) before the store, instead of a separate add kernel.
    ADD_R adds the gradient of the reference multivector (the mean of x over N_ITEMS rows and
    the C channels): gr (M / N_ITEMS, 16) contiguous, times inv_nc = 1 / (N_ITEMS · C)."""
    pid = tl.program_id(0)
    rows = pid * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows64 = rows.to(tl.int64)
    if HAS_DY:
        cols = tl.arange(0, BLOCK_CK)
        mask = row_ok[:, None] & (cols < CK)[None, :]
        xf = tl.load(x_ptr + rows64[:, None] * stride_xm + cols[None, :], mask=mask,
                     other=0.0).to(tl.float32)
        dy = tl.load(dy_ptr + rows64[:, None] * stride_dym + cols[None, :] * stride_dyk,
                     mask=mask, other=0.0).to(tl.float32)
        w = _ip_weight(cols, IP_MASK)
        q = tl.sum(xf * xf * w[None, :], axis=1) * inv_c
        r = 1.0 / tl.sqrt(tl.maximum(q, eps))
        dot = tl.sum(dy * xf, axis=1)
        # d r / d q = -r³/2 where the clamp is inactive, d q / d x = 2 x w / C
        coef = tl.where(q >= eps, r * r * r * dot * inv_c, 0.0)
        dx = dy * r[:, None] - (coef[:, None] * w[None, :]) * xf
        if ADD_X:
            dx += tl.load(ax_ptr + rows64[:, None] * stride_axm + cols[None, :] * stride_axk,
                          mask=mask, other=0.0).to(tl.float32)
        if ADD_R:
            gref = tl.load(gr_ptr + (rows64 // N_ITEMS)[:, None] * 16 + (cols % 16)[None, :],
                           mask=mask, other=0.0)
            dx += gref * inv_nc
        tl.store(dx_ptr + rows64[:, None] * stride_dxm + cols[None, :],
                 dx.to(dx_ptr.dtype.element_ty), mask=mask)
    if HAS_S:
        sc = tl.arange(0, BLOCK_S)
        smask = row_ok[:, None] & (sc < S)[None, :]
        s = tl.load(s_ptr + rows64[:, None] * stride_sm + sc[None, :], mask=smask,
                    other=0.0).to(tl.float32)
        g = tl.load(dso_ptr + rows64[:, None] * stride_dsom + sc[None, :] * stride_dsok,
                    mask=smask, other=0.0).to(tl.float32)
        mean = tl.sum(s, axis=1) / S
        d = tl.where(smask, s - mean[:, None], 0.0)
        var = tl.sum(d * d, axis=1) / S
        rstd = 1.0 / tl.sqrt(var + s_eps)
        sh = d * rstd[:, None]
        mg = tl.sum(g, axis=1) / S
        mgs = tl.sum(g * sh, axis=1) / S
        ds = rstd[:, None] * (g - mg[:, None] - sh * mgs[:, None])
        if ADD_S:
            ds += tl.load(as_ptr + rows64[:, None] * stride_asm + sc[None, :] * stride_ask,
                          mask=smask, other=0.0).to(tl.float32)
        tl.store(ds_ptr + rows64[:, None] * stride_dsm + sc[None, :],
                 ds.to(ds_ptr.dtype.element_ty), mask=smask)


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _empty(shape, like):
    return empty(shape, like.device, like.dtype)


def _rows_2d(t: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """(M, n) view of t with unit column stride (copies only if the layout needs it)."""
    t2 = t.reshape(m, n)
    if n > 1 and t2.stride(1) != 1:
        t2 = t2.contiguous()
    return t2


def _tiles(ck: int, s: int):
    block_ck = next_pow2(max(ck, 1))
    block_s = next_pow2(max(s, 1))
    width = max(block_ck, block_s)
    # ~4K fp32 values per program: enough bytes in flight per SM, few registers per thread.
    block_m = max(1, min(64, 4096 // width))
    num_warps = 4 if block_m * width <= 4096 else 8 if block_m * width <= 16384 else 16
    return block_m, block_ck, block_s, num_warps


def _launch_fwd(x2, s2, c, eps):
    m, ck = x2.shape
    ns = 0 if s2 is None else s2.shape[1]
    y = _empty((m, ck), x2)
    so = None if s2 is None else _empty((m, ns), s2)
    if m == 0:
        return y, so
    bm, bck, bs, nw = _tiles(ck, ns)
    s_ = s2 if s2 is not None else x2
    so_ = so if so is not None else y
    launch(_ln_fwd_kernel, (cdiv(m, bm),),
        x2, y, s_, so_, m, ck, ns,
        x2.stride(0), y.stride(0), s_.stride(0), so_.stride(0),
        1.0 / c, eps, _SCALAR_LN_EPS,
        IP_MASK=_IP_MASK, HAS_S=s2 is not None,
        BLOCK_M=bm, BLOCK_CK=bck, BLOCK_S=bs, num_warps=nw,
    )
    return y, so


def _launch_bwd(x2, dy, s2, dso, c, eps, need_x, need_s, add_x=None, add_s=None,
                gref=None, n_items=1):
    """(dx, ds) of the norm, plus ``add_x`` (m, C·16) / ``add_s`` (m, S) when given: gradients of
    the same inputs from elsewhere (any 2-D strides); plus ``gref`` (m / n_items, 16), the gradient
    of the mean of x over each group of n_items rows and the C channels."""
    m, ck = x2.shape
    ns = 0 if s2 is None else s2.shape[1]
    has_dy = need_x and dy is not None
    has_s = need_s and dso is not None and s2 is not None
    dx = _empty((m, ck), x2) if has_dy else None
    ds = _empty((m, ns), s2) if has_s else None
    # a gradient that arrives on the skip branch only is the whole gradient
    add_x = add_x if need_x else None
    add_s = add_s if need_s and s2 is not None else None
    gref = gref.float().contiguous() if need_x and gref is not None else None
    if not has_dy:
        dx, add_x = add_x, None
        if gref is not None:
            # no norm gradient to fuse it into (rare): the mean's backward in torch
            g = (gref / (n_items * c)).repeat_interleave(n_items, 0).repeat(1, c).to(x2.dtype)
            dx = g if dx is None else dx + g
            gref = None
    if not has_s:
        ds, add_s = add_s, None
    if m == 0 or not (has_dy or has_s):
        return dx, ds
    bm, bck, bs, nw = _tiles(ck, ns)
    dy_ = dy if has_dy else x2
    dx_ = dx if has_dy else x2
    s_ = s2 if has_s else x2
    dso_ = dso if has_s else x2
    ds_ = ds if has_s else x2
    ax_ = add_x if add_x is not None else x2
    as_ = add_s if add_s is not None else x2
    gr_ = gref if gref is not None else x2
    launch(_ln_bwd_kernel, (cdiv(m, bm),),
        x2, dy_, dx_, s_, dso_, ds_, ax_, as_, gr_, m, ck, ns, n_items,
        x2.stride(0), dy_.stride(0), dy_.stride(1), dx_.stride(0),
        s_.stride(0), dso_.stride(0), dso_.stride(1), ds_.stride(0),
        ax_.stride(0), ax_.stride(1), as_.stride(0), as_.stride(1),
        1.0 / c, eps, _SCALAR_LN_EPS, 1.0 / (n_items * c),
        IP_MASK=_IP_MASK, HAS_DY=has_dy, HAS_S=has_s,
        ADD_X=add_x is not None, ADD_S=add_s is not None, ADD_R=gref is not None,
        BLOCK_M=bm, BLOCK_CK=bck, BLOCK_S=bs, num_warps=nw,
    )
    return dx, ds


# ---------------------------------------------------------------------------------------------
# autograd.Function
# ---------------------------------------------------------------------------------------------


def _forward(ctx, x2, s2, c, eps):
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(x2, s2)
    ctx.c, ctx.eps = c, eps
    return _launch_fwd(x2, s2, c, eps)


class _EquiLayerNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x2, s2, c, eps):
        return _forward(ctx, x2, s2, c, eps)

    @staticmethod
    def backward(ctx, dy, dso):
        x2, s2 = ctx.saved_tensors
        need_x, need_s = ctx.needs_input_grad[:2]
        dx, ds = _launch_bwd(x2, dy, s2, dso, ctx.c, ctx.eps, need_x, need_s)
        return dx, ds, None, None


class _EquiLayerNormSkip(torch.autograd.Function):
    """The norm and its inputs (as views: the skip branch of a pre-norm block), and with
    ``n_items`` > 0 the reference multivector (mean of x over each n_items rows and the C
    channels). The gradients arriving on the skip branch and on the reference are added inside
    the norm's backward kernel."""

    @staticmethod
    def forward(ctx, x2, s2, c, eps, n_items):
        y, so = _forward(ctx, x2, s2, c, eps)
        ctx.n_items = n_items
        xk, sk = x2.view_as(x2), (None if s2 is None else s2.view_as(s2))
        if not n_items:
            return y, so, xk, sk, None
        ref = x2.unflatten(1, (c, 16)).unflatten(0, (-1, n_items)).mean(dim=(1, 2))
        return y, so, xk, sk, ref

    @staticmethod
    def backward(ctx, dy, dso, dx_skip, ds_skip, gref):
        x2, s2 = ctx.saved_tensors
        need_x, need_s = ctx.needs_input_grad[:2]
        dx, ds = _launch_bwd(x2, dy, s2, dso, ctx.c, ctx.eps, need_x, need_s, dx_skip, ds_skip,
                             gref, max(ctx.n_items, 1))  # fmt: skip
        return dx, ds, None, None, None


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def _rows_of(x, s):
    """Validated (M, C·16) / (M, S) row views of x and s."""
    if not isinstance(x, torch.Tensor) or x.ndim < 2 or x.shape[-1] != 16:
        raise ValueError(f"x must have shape (..., C, 16), got {tuple(getattr(x, 'shape', ()))}")
    lead, c = x.shape[:-2], x.shape[-2]
    if c * 16 > _MAX_ROW:
        raise ValueError(f"equi_layer_norm holds a row in registers: C·16 ≤ {_MAX_ROW}, got C={c}")
    m = 1
    for d in lead:
        m *= d
    x2 = _rows_2d(x, m, c * 16)
    s2 = None
    if s is not None:
        if tuple(s.shape[:-1]) != tuple(lead):
            raise ValueError(f"s must have shape {tuple(lead)} + (S,), got {tuple(s.shape)}")
        if s.shape[-1] > _MAX_ROW:
            raise ValueError(f"S ≤ {_MAX_ROW} required, got {s.shape[-1]}")
        s2 = _rows_2d(s, m, s.shape[-1])
    if c == 0:
        raise ValueError("x needs at least one channel")
    return x2, s2, c


def equi_layer_norm(x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS):
    """E(3)-equivariant layer norm (``hpga_fast.pga.layers.equi_layer_norm``).

    Parameters
    ----------
    x : (..., C, 16), fp32 / bf16 / fp16
    s : (..., S) or None, same leading dims as x (its own dtype)
    eps : lower clamp of the mean squared norm (GATr: 0.01)

    Returns
    -------
    x_normed : (..., C, 16) in x.dtype; s_normed : (..., S) or None (plain layer norm, no affine)
    """
    x2, s2, c = _rows_of(x, s)
    y, so = _EquiLayerNorm.apply(x2, s2, c, float(eps))
    return y.reshape(x.shape), None if so is None else so.reshape(s.shape)


def equi_layer_norm_with_skip(
    x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS,
    reference: bool = False,
):  # fmt: skip
    """:func:`equi_layer_norm` plus the inputs themselves, for a pre-norm block's skip branch
    (``hpga_fast.pga.layers.equi_layer_norm_with_skip``).

    The gradient that reaches the returned ``x`` / ``s`` is added to the norm's gradient inside
    its backward kernel, instead of by autograd's separate accumulation kernel. With
    ``reference=True`` the join's reference multivector (mean of x over items and channels) comes
    back too, and its gradient is added in the same kernel.

    Parameters
    ----------
    x : (..., C, 16); with ``reference``: (..., N, C, 16)
    s : (..., S) or None
    reference : also return ``x.mean(dim=(-3, -2))[..., None, :]``

    Returns
    -------
    x_normed : (..., C, 16); s_normed : (..., S) or None; x : (..., C, 16); s : (..., S) or None;
    with ``reference``: reference (..., 1, 16)
    """
    x2, s2, c = _rows_of(x, s)
    n_items = 0
    if reference:
        if x.ndim < 3:
            raise ValueError(
                f"reference=True needs x of shape (..., N, C, 16), got {tuple(x.shape)}"
            )
        n_items = x.shape[-3]
    y, so, xk, sk, ref = _EquiLayerNormSkip.apply(x2, s2, c, float(eps), n_items)
    if reference and not n_items:
        ref = x.mean(dim=(-3, -2))  # no items: torch's mean of nothing (NaN), as the reference
    out = (
        y.reshape(x.shape),
        None if s is None else so.reshape(s.shape),
        xk.reshape(x.shape),
        None if s is None else sk.reshape(s.shape),
    )
    if not reference:
        return out
    return (*out, ref.reshape(*x.shape[:-3], 1, 16))
