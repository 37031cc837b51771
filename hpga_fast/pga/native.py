"""The ``native`` backend: the P-GATr primitives with C kernels for the bilinear products, the
equi-linear layers, the attention features, the layer norm and the gated GELU (the CPU default
wherever a C compiler is found).

On the CPU the ``dense`` backend's time went mostly to forms that suit a GPU's BLAS more than a
CPU's: the products' 256-wide outer product and its backward's batched mat-vecs, and the
component-major copies of the per-component GEMMs (copies ≈ 25 %, products ≈ 35 % of a 4-block
P-GATr's fwd+bwd on 2 cores). The kernels of :mod:`hpga_fast.pga.native_src` read the
``(..., C, 16)`` layout where it is, one multivector a 16-wide row; the geometric product's
fwd+bwd on 8,192 pairs took 0.15 ms against the dense form's 6.6 ms (2 threads, 2026-12-22).
The dense forms of the norm and the GELU spent most of their time in broadcast multiplies of
autograd's backward (≈ 1.4 ms per norm fwd+bwd at 512 × 16 channels, 2 threads); one C pass
each way replaces them. The scalar channels' layer norm and GELU, and attention itself
(torch's ``scaled_dot_product_attention``), stay torch's.

Float32 and float64 run the kernels; another dtype or a non-CPU tensor runs the dense forms of
the same math. ``tests/test_native.py`` holds outputs and every input's and weight's gradient
to the float64 reference.
"""

from __future__ import annotations

import math
import sys

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from hpga_fast.pga import dense as _D
from hpga_fast.pga import native_lib, native_src
from hpga_fast.pga.functional import _check_mv
from hpga_fast.pga.layers import (
    NORM_EPS,
    check_packed_qkv,
    check_residual,
    compose_block,
    reference_multivector,
    with_skip,
)

__all__ = [
    "equi_layer_norm",
    "equi_layer_norm_with_skip",
    "equi_linear",
    "equi_linear_mixed",
    "gated_gelu",
    "geometric_attention",
    "geometric_bilinear",
    "geometric_product",
    "inner_product",
    "join",
    "outer_product",
    "packed_geometric_attention",
    "pgatr_block",
    "reference_multivector",
]

# the dense backend's torch forms, used as they are
inner_product = _D.inner_product
geometric_attention = _D.geometric_attention

_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def _runs(*ts: torch.Tensor | None) -> bool:
    """Whether the kernels take these tensors (CPU, float32 or float64, one dtype)."""
    t0 = ts[0]
    return all(t is None or (t.device.type == "cpu" and t.dtype == t0.dtype) for t in ts) and (
        t0.dtype in _SUFFIX
    )


def _fn(name: str, t: torch.Tensor):
    return getattr(native_lib.library(), f"{name}_{_SUFFIX[t.dtype]}")


def _threads() -> int:
    return torch.get_num_threads()


def _p(t: torch.Tensor | None):
    return None if t is None else t.data_ptr()


# --------------------------------------------------------------------------- bilinear products
class _Product(torch.autograd.Function):
    """One bilinear product on two contiguous ``(n, 16)`` operands of one shape."""

    @staticmethod
    def forward(ctx, x, y, kind: str):
        x, y = x.contiguous(), y.contiguous()
        out = torch.empty_like(x)
        _fn(f"{kind}_fwd", x)(_p(x), _p(y), _p(out), x.numel() // 16, _threads())
        ctx.kind = kind
        ctx.save_for_backward(x, y)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, y = ctx.saved_tensors
        g = g.contiguous()
        gx, gy = torch.empty_like(x), torch.empty_like(y)
        _fn(f"{ctx.kind}_bwd", x)(_p(x), _p(y), _p(g), _p(gx), _p(gy), x.numel() // 16,
                                  _threads())  # fmt: skip
        return gx, gy, None


def _bilinear(kind: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    _check_mv(x, "x")
    _check_mv(y, "y")
    if not _runs(x, y):
        return _D._bilinear(kind, x, y)
    x, y = torch.broadcast_tensors(x, y)  # autograd sums the gradients back over broadcasting
    return _Product.apply(x, y, kind)


def geometric_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Geometric product ``x y``: (..., 16) × (..., 16) -> (..., 16), broadcasting."""
    return _bilinear("gp", x, y)


def outer_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Outer product ``x ∧ y``: (..., 16) × (..., 16) -> (..., 16), broadcasting."""
    return _bilinear("outer", x, y)


def join(x: torch.Tensor, y: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Equivariant join ``reference[..., 14] · dual(dual(x) ∧ dual(y))``; shapes as in
    :func:`hpga_fast.pga.functional.join`."""
    _check_mv(reference, "reference")
    return _bilinear("join", x, y) * reference[..., 14:15]


class _PairProducts(torch.autograd.Function):
    """The geometric bilinear layer's products on ``z (m, 4h, 16)`` and the join's reference
    component ``r (m,)``: ``(m, 2h, 16)`` = gp of channels [0:h] and [h:2h], then r · join of
    [2h:3h] and [3h:4h], without slicing z."""

    @staticmethod
    def forward(ctx, z, r):
        z, r = z.contiguous(), r.contiguous()
        m, h = z.shape[0], z.shape[1] // 4
        out = z.new_empty(m, 2 * h, 16)
        _fn("bilinear_fwd", z)(_p(z), _p(r), _p(out), m, h, _threads())
        ctx.save_for_backward(z, r)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        z, r = ctx.saved_tensors
        g = g.contiguous()
        gz, gr = torch.empty_like(z), torch.empty_like(r)
        _fn("bilinear_bwd", z)(_p(z), _p(r), _p(g), _p(gz), _p(gr), z.shape[0], z.shape[1] // 4,
                               _threads())  # fmt: skip
        return gz, gr


# --------------------------------------------------------------------------- equi-linear
class _Linear(torch.autograd.Function):
    """``y[p, o, k] = Σ_i wg[o, i, k] x[p, i, k] + we[o, i, k] x[p, i, src[k]]`` (+ extra[p, o]
    on component 0, + add[p, o, k]); x (m, in, 16), coeffs (out, in, 9), whose grade and e0
    maps the kernels lay out per component (wg, we: (out, in, 16)) and whose gradient they fold
    back, so the weights cost no autograd nodes of their own."""

    @staticmethod
    def forward(ctx, x, coeffs, extra, add):
        x, coeffs = x.contiguous(), coeffs.contiguous()
        extra = None if extra is None else extra.contiguous()
        add = None if add is None else add.contiguous()
        m, ci = x.shape[0], x.shape[1]
        co = coeffs.shape[0]
        wg, we = coeffs.new_empty(co, ci, 16), coeffs.new_empty(co, ci, 16)
        _fn("linear_fold", x)(_p(coeffs), _p(wg), _p(we), co * ci)
        y = x.new_empty(m, co, 16)
        _fn("linear_fwd", x)(_p(x), _p(wg), _p(we), _p(extra), _p(add), _p(y), m, ci, co,
                             _threads())  # fmt: skip
        ctx.save_for_backward(x, wg, we)
        ctx.has = (extra is not None, add is not None)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, wg, we = ctx.saved_tensors
        g = g.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx = torch.empty_like(x) if need_x else None
        gwg = torch.empty_like(wg) if need_w else None
        gwe = torch.empty_like(we) if need_w else None
        if need_x or need_w:
            _fn("linear_bwd", x)(_p(x), _p(wg), _p(we), _p(g), _p(gx), _p(gwg), _p(gwe),
                                 x.shape[0], x.shape[1], wg.shape[0], _threads())  # fmt: skip
        gc = None
        if need_w:
            gc = wg.new_empty(*wg.shape[:2], 9)
            _fn("linear_unfold", x)(_p(gwg), _p(gwe), _p(gc), wg.shape[0] * wg.shape[1])
        g_extra = g[..., 0] if ctx.has[0] and ctx.needs_input_grad[2] else None
        g_add = g if ctx.has[1] and ctx.needs_input_grad[3] else None
        return gx, gc, g_extra, g_add


def equi_linear(x: torch.Tensor, coeffs: torch.Tensor, bias: torch.Tensor | None = None):
    """Equivariant linear map, ``x (..., in, 16)``, ``coeffs (out, in, 9)``, ``bias (out,)``
    -> ``(..., out, 16)``; as :func:`hpga_fast.pga.functional.equi_linear`."""
    return equi_linear_mixed(x, None, coeffs, bias)[0]


def equi_linear_mixed(
    x: torch.Tensor,
    s: torch.Tensor | None,
    coeffs: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
    w_mv2s: torch.Tensor | None = None,
    w_s2s: torch.Tensor | None = None,
    b_s: torch.Tensor | None = None,
    residual: tuple[torch.Tensor, torch.Tensor | None] | None = None,
):
    """Equivariant linear map with scalar channels; arguments, shapes and results as
    :func:`hpga_fast.pga.layers.equi_linear_mixed`.

    Returns
    -------
    mv : (..., out, 16); s_out : (..., out_s) or None
    """
    if not _runs(x, coeffs, s, residual[0] if residual is not None else None):
        return _D.equi_linear_mixed(x, s, coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, residual)
    _D._check_linear(x, coeffs, bias)
    check_residual(residual, w_mv2s is not None)
    o, i = coeffs.shape[:2]
    lead = x.shape[:-2]
    uses_s = s is not None and (w_s2mv is not None or (w_s2s is not None and w_mv2s is not None))
    xf = x.reshape(-1, i, 16)
    flat_s = None if s is None else s.reshape(-1, s.shape[-1])
    extra = None  # what component 0 of each output channel gets besides the maps
    if uses_s and w_s2mv is not None:
        extra = F.linear(flat_s, w_s2mv, bias)  # (m, out)
    elif bias is not None:
        extra = bias.expand(xf.shape[0], o)
    add = None if residual is None else residual[0].reshape(-1, o, 16)
    mv = _Linear.apply(xf, coeffs, extra, add).reshape(*lead, o, 16)
    if w_mv2s is None:
        return mv, None
    x0 = xf[..., 0]
    if uses_s and w_s2s is not None:
        s_out = F.linear(torch.cat([x0, flat_s], -1), torch.cat([w_mv2s, w_s2s], 1), b_s)
    else:
        s_out = F.linear(x0, w_mv2s, b_s)
    s_out = s_out.reshape(*lead, w_mv2s.shape[0])
    if residual is not None:
        s_out = s_out + residual[1]
    return mv, s_out


def geometric_bilinear(
    x: torch.Tensor,
    s: torch.Tensor | None,
    coeffs: torch.Tensor,
    reference: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
) -> torch.Tensor:
    """``cat(gp(l, r), join(jl, jr, reference))`` of four projections, (..., 2h, 16); arguments
    as :func:`hpga_fast.pga.layers.geometric_bilinear`."""
    if coeffs.shape[0] % 4:
        raise ValueError(f"coeffs must have 4h output channels, got {tuple(coeffs.shape)}")
    if not _runs(x, coeffs, reference):
        return _D.geometric_bilinear(x, s, coeffs, reference, bias, w_s2mv)
    _check_mv(reference, "reference")
    z, _ = equi_linear_mixed(x, s, coeffs, bias, w_s2mv)
    lead = z.shape[:-2]
    r = reference[..., 14].expand(lead)  # one reference component per row
    out = _PairProducts.apply(z.reshape(-1, *z.shape[-2:]), r.reshape(-1))
    return out.reshape(*lead, *out.shape[-2:])


# --------------------------------------------------------------------------- norm, nonlinearity
class _Norm(torch.autograd.Function):
    """Equivariant layer norm of ``x (m, c, 16)``; the per-row mean square is saved."""

    @staticmethod
    def forward(ctx, x, eps: float):
        x = x.contiguous()
        m, c = x.shape[0], x.shape[1]
        y, sq = torch.empty_like(x), x.new_empty(m)
        _fn("norm_fwd", x)(_p(x), _p(y), _p(sq), m, c, eps, _threads())
        ctx.save_for_backward(x, sq)
        ctx.eps = eps
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, sq = ctx.saved_tensors
        g = g.contiguous()
        gx = torch.empty_like(x)
        _fn("norm_bwd", x)(_p(x), _p(sq), _p(g), _p(gx), x.shape[0], x.shape[1], ctx.eps,
                           _threads())  # fmt: skip
        return gx, None


class _Gelu(torch.autograd.Function):
    """Gated GELU of ``x (n, 16)``, gated by component 0."""

    @staticmethod
    def forward(ctx, x):
        x = x.contiguous()
        y = torch.empty_like(x)
        _fn("gelu_fwd", x)(_p(x), _p(y), x.numel() // 16, _D.GELU_C, _threads())
        ctx.save_for_backward(x)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        g = g.contiguous()
        gx = torch.empty_like(x)
        _fn("gelu_bwd", x)(_p(x), _p(g), _p(gx), x.numel() // 16, _D.GELU_C, _threads())
        return gx


def equi_layer_norm(x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS):
    """``x / sqrt(clamp(mean_c <x_c, x_c>, eps))``, plain layer norm on s; x (..., C, 16),
    s (..., S); as :func:`hpga_fast.pga.layers.equi_layer_norm`."""
    _check_mv(x)
    if not _runs(x, s) or x.shape[-2] == 0:
        return _D.equi_layer_norm(x, s, eps)
    y = _Norm.apply(x.reshape(-1, *x.shape[-2:]), float(eps)).reshape(x.shape)
    return y, None if s is None else F.layer_norm(s, s.shape[-1:])


def equi_layer_norm_with_skip(
    x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS, reference: bool = False
):
    """As :func:`hpga_fast.pga.layers.equi_layer_norm_with_skip`."""
    return with_skip(equi_layer_norm, x, s, eps, reference)


def gated_gelu(x: torch.Tensor, s: torch.Tensor | None = None):
    """``x · σ(2√(2/π)(g + 0.044715 g³))``, g = x[..., 0]; exact GELU on s; x (..., C, 16)."""
    _check_mv(x)
    if not _runs(x, s):
        return _D.gated_gelu(x, s)
    y = _Gelu.apply(x.reshape(-1, 16)).reshape(x.shape)
    return y, None if s is None else F.gelu(s)


# --------------------------------------------------------------------------- attention
class _AttentionFeatures(torch.autograd.Function):
    """Heads and features of a packed q|k|v projection in one pass: qkv (b, n, P·c, 16), qs
    (b, n, P·sc) or None -> qf (b, h, n, F), kf (b, hk, n, F), v (b, hk, n, 16·c + sc); see
    the kernel's comment in :mod:`hpga_fast.pga.native_src`."""

    @staticmethod
    def forward(ctx, qkv, qs, h: int, hk: int, dist: bool):
        qkv = qkv.contiguous()
        qs = None if qs is None else qs.contiguous()
        b, n = qkv.shape[:2]
        c = qkv.shape[2] // (h + 2 * hk)
        sc = 0 if qs is None else qs.shape[2] // (h + 2 * hk)
        f = native_src.attention_features(c, sc, dist)
        qf, kf = qkv.new_empty(b, h, n, f), qkv.new_empty(b, hk, n, f)
        v = qkv.new_empty(b, hk, n, 16 * c + sc)
        dims = (b, n, h, hk, c, sc, int(dist), _threads())
        _fn("attn_features_fwd", qkv)(_p(qkv), _p(qs), _p(qf), _p(kf), _p(v), *dims)
        ctx.save_for_backward(qkv)
        ctx.dims, ctx.has_s = dims[:-1], qs is not None
        return qf, kf, v

    @staticmethod
    @once_differentiable
    def backward(ctx, gqf, gkf, gv):
        (qkv,) = ctx.saved_tensors
        b, n, h, hk, c, sc, dist = ctx.dims
        gqf = torch.zeros_like(gqf) if gqf is None else gqf.contiguous()
        gkf = torch.zeros_like(gkf) if gkf is None else gkf.contiguous()
        gv = torch.zeros_like(gv) if gv is None else gv.contiguous()
        gqkv = torch.empty_like(qkv)
        gqs = qkv.new_empty(b, n, (h + 2 * hk) * sc) if ctx.has_s else None
        _fn("attn_features_bwd", qkv)(_p(qkv), _p(gqf), _p(gkf), _p(gv), _p(gqkv), _p(gqs),
                                      *ctx.dims, _threads())  # fmt: skip
        return gqkv, gqs, None, None, None


def packed_geometric_attention(
    qkv_mv: torch.Tensor,
    qkv_s: torch.Tensor | None,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
):
    """GATr multivector attention on one packed q|k|v projection: the heads' features from one
    kernel, then torch's ``scaled_dot_product_attention``; as
    :func:`hpga_fast.pga.layers.packed_geometric_attention`.

    Returns
    -------
    out_mv : (..., N, H·C, 16); out_s : (..., N, H·S) or None
    """
    if not _runs(qkv_mv, qkv_s):
        return _D.packed_geometric_attention(qkv_mv, qkv_s, num_heads, kv_heads, distance_aware,
                                             causal)  # fmt: skip
    check_packed_qkv(qkv_mv, qkv_s, num_heads, kv_heads)
    lead, n = qkv_mv.shape[:-3], qkv_mv.shape[-3]
    b, parts = math.prod(lead), num_heads + 2 * kv_heads
    c = qkv_mv.shape[-2] // parts
    qs = None if qkv_s is None else qkv_s.reshape(b, n, qkv_s.shape[-1])
    qf, kf, v = _AttentionFeatures.apply(qkv_mv.reshape(b, n, parts * c, 16), qs, num_heads,
                                         kv_heads, distance_aware)  # fmt: skip
    if kv_heads != num_heads:  # multi-query: one key/value head for every query head
        kf, v = kf.expand(-1, num_heads, -1, -1), v.expand(-1, num_heads, -1, -1)
    scale = 1.0 / math.sqrt(qf.shape[-1]) if qf.shape[-1] else 1.0
    if b == 0 or n == 0:  # torch's fused kernel refuses zero-sized inputs
        out = torch.softmax(qf @ kf.transpose(-1, -2) * scale, dim=-1) @ v
    else:
        out = F.scaled_dot_product_attention(qf, kf, v, is_causal=causal, scale=scale)
    out = out.transpose(1, 2)  # (b, n, h, 16·c + sc)
    o_mv = out[..., : 16 * c].reshape(*lead, n, num_heads * c, 16)
    sc = 0 if qkv_s is None else qkv_s.shape[-1] // parts
    o_s = None if qkv_s is None else out[..., 16 * c :].reshape(*lead, n, num_heads * sc)
    return o_mv, o_s


def pgatr_block(
    mv: torch.Tensor,
    s: torch.Tensor | None,
    weights,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
    eps: float = NORM_EPS,
):
    """One pre-norm P-GATr block on its 27 weights; as :func:`hpga_fast.pga.layers.pgatr_block`.

    Returns
    -------
    mv : (..., N, C, 16); s : (..., N, S) or None
    """
    return compose_block(sys.modules[__name__], mv, s, weights, num_heads, kv_heads,
                         distance_aware, causal, eps)  # fmt: skip
