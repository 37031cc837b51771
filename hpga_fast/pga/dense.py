"""Fast torch forms of the P-GATr layer primitives (the ``dense`` backend: the CPU
default where no C compiler builds the ``native`` one, whose fallback forms these are).

Same math as :mod:`hpga_fast.pga.layers` (the float64 oracle the tests compare against), written
for a CPU: every sparse map becomes one dense BLAS call on folded operands, and the small
elementwise ops are fewer.

- Equi-linear with scalar channels: below 16 channels in or out, the 9-map coefficients, the
  scalar weights and both biases fold into one ``(out·16 + out_s, in·16 + in_s)`` matrix and the
  layer is one ``linear`` on the flattened ``[mv | s]`` input (the reference's einsum over the
  basis runs three contractions). From 16 channels on, per output component: each component
  takes its grade's map from the same component and at most one e0 map from one other, so the
  layer is two batched GEMMs over the 16 components (``in × out`` each, 1/8 of the folded
  matrix's multiply-adds; measured ≈ 1.4× faster fwd+bwd at 16 → 48 and 32 → 32 channels, and
  slower at 4 and 8 channels, where the copies to component-major order cost more than the
  GEMM saves).
- Geometric product and join: the outer product of the two factors ``(..., 256)`` times the
  dense ``(256, 16)`` table, one GEMM (192 of its 256 rows are non-zero for the geometric
  product), with a hand-written backward (:class:`_Product`).
- Attention: queries carry the 16 components with the e0 ones zeroed instead of a gather of the
  8 Euclidean ones (same logits; a gather's backward is a scatter), then torch's fused
  ``scaled_dot_product_attention`` with the reference's scale.
- Norms: the squared norm as a matmul with the 0/1 Euclidean mask (no gather).

Autograd differentiates all of it; ``tests/test_dense.py`` holds outputs and every input's and
weight's gradient to the float64 reference.
"""

from __future__ import annotations

import math
import sys

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from hpga_fast.pga import tables
from hpga_fast.pga.functional import _check_mv
from hpga_fast.pga.layers import (
    NORM_EPS,
    check_packed_qkv,
    check_residual,
    compose_block,
    reference_multivector,
    split_packed_heads,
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
    "reference_multivector",  # compose_block takes it from this module
]

GELU_C = 2.0 * math.sqrt(2.0 / math.pi)


def _pairs(kind: str):
    # T[out, left, right] -> (16 out, 256 = left·16 + right): linear(outer(x, y), T2) = product
    t = tables.dense_join_table() if kind == "join" else tables.dense_table(kind)
    return t.reshape(16, 256)


_BUILDERS = {
    "gp": lambda: _pairs("gp"),
    "outer": lambda: _pairs("outer"),
    "join": lambda: _pairs("join"),
    "basis": lambda: tables.equi_linear_basis().reshape(9, 256),
    # 1 on the 8 components without e0 (the inner product's), 0 on the others
    "euclid": lambda: [0.0 if 0 in b else 1.0 for b in tables.BLADES],
}
# A plain dict (not lru_cache), keyed by device and dtype, as in pga.functional.
_CACHE: dict[tuple[str, torch.device, torch.dtype], torch.Tensor] = {}


def _table(name: str, like: torch.Tensor) -> torch.Tensor:
    key = (name, like.device, like.dtype)
    t = _CACHE.get(key)
    if t is None:
        t = torch.as_tensor(_BUILDERS[name](), device=like.device, dtype=like.dtype).contiguous()
        _CACHE[key] = t
    return t


# --------------------------------------------------------------------------- bilinear products
class _Product(torch.autograd.Function):
    """``linear(outer(x, y), table)`` with a backward that never forms the outer product's
    gradient twice: ``G = g @ table`` once, then ``G y`` and ``x G`` as batched mat-vecs
    (autograd's own backward multiplies and reduces the 256-wide G once per factor; this
    measured ≈ 1.45× faster fwd+bwd at 512 × 16 × 16 multivectors, 1 thread)."""

    @staticmethod
    def forward(ctx, x, y, t):
        ctx.save_for_backward(x, y, t)
        shape = (*x.shape, 16)  # x and y already broadcast to one shape
        # expanded operands: measured faster than a broadcasting multiply on the CPU
        outer = x.unsqueeze(-1).expand(shape) * y.unsqueeze(-2).expand(shape)
        return F.linear(outer.flatten(-2), t)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, y, t = ctx.saved_tensors
        big = (g @ t).unflatten(-1, (16, 16))  # d loss / d outer[j, k]
        gx = (big @ y.unsqueeze(-1)).squeeze(-1) if ctx.needs_input_grad[0] else None
        gy = (x.unsqueeze(-2) @ big).squeeze(-2) if ctx.needs_input_grad[1] else None
        return gx, gy, None


def _bilinear(name: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    _check_mv(x, "x")
    _check_mv(y, "y")
    x, y = torch.broadcast_tensors(x, y)  # autograd sums the gradients back over broadcasting
    return _Product.apply(x, y, _table(name, x))


def geometric_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Geometric product ``x y``: (..., 16) × (..., 16) -> (..., 16), broadcasting."""
    return _bilinear("gp", x, y)


def outer_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Outer product ``x ∧ y``: (..., 16) × (..., 16) -> (..., 16)."""
    return _bilinear("outer", x, y)


def join(x: torch.Tensor, y: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Equivariant join ``reference[..., 14] · dual(dual(x) ∧ dual(y))``; shapes as in
    :func:`hpga_fast.pga.functional.join`."""
    _check_mv(reference, "reference")
    return _bilinear("join", x, y) * reference[..., 14:15]


def inner_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Invariant inner product over the 8 components without e0: (..., 16)² -> (..., 1)."""
    _check_mv(x, "x")
    _check_mv(y, "y")
    return ((x * y) @ _table("euclid", x))[..., None]


# --------------------------------------------------------------------------- equi-linear
def fold_mixed(
    coeffs: torch.Tensor,
    w_s2mv: torch.Tensor | None,
    w_mv2s: torch.Tensor | None,
    w_s2s: torch.Tensor | None,
    uses_s: bool,
) -> torch.Tensor:
    """The equi-linear layer as one matrix ``(out·16 [+ out_s], in·16 [+ in_s])``.

    Rows: the 16 components of each output channel, then the output scalars (when ``w_mv2s``);
    columns: the 16 components of each input channel, then the input scalars (when ``uses_s``).
    """
    o, i, _ = coeffs.shape
    w = (coeffs.reshape(o * i, 9) @ _table("basis", coeffs)).view(o, i, 16, 16)
    w = w.transpose(1, 2).reshape(o * 16, i * 16)  # [o, m, i, n]
    in_s = 0
    if uses_s:
        in_s = (w_s2mv if w_s2mv is not None else w_s2s).shape[1]
        if w_s2mv is not None:  # only onto component 0 of each output channel
            s2mv = F.pad(w_s2mv[:, None, :], (0, 0, 0, 15)).reshape(o * 16, in_s)
        else:
            s2mv = w.new_zeros(o * 16, in_s)
        w = torch.cat([w, s2mv], dim=1)
    if w_mv2s is not None:  # only from component 0 of each input channel
        rows = F.pad(w_mv2s[:, :, None], (0, 15)).reshape(w_mv2s.shape[0], i * 16)
        if uses_s:
            s2s = w_s2s if w_s2s is not None else w.new_zeros(w_mv2s.shape[0], in_s)
            rows = torch.cat([rows, s2s], dim=1)
        w = torch.cat([w, rows], dim=0)
    return w


# From this many channels (in and out) the equi-linear runs per component (see the module doc).
BY_COMPONENT_MIN_CHANNELS = 16


def _component_maps():
    """Per output component m of the 9 basis maps: the grade map's index and scale, and the e0
    map's index, its source component and scale (scale 0 where no e0 map reaches m)."""
    basis = tables.equi_linear_basis()
    grade, g_scale, e0, src, e_scale = [], [], [], [], []
    for m in range(16):
        a = next(a for a in range(5) if basis[a, m, m] != 0)
        grade.append(a)
        g_scale.append(basis[a, m, m])
        hits = [(a, n) for a in range(5, 9) for n in range(16) if basis[a, m, n] != 0]
        assert len(hits) <= 1  # the basis has at most one e0 term per output component
        a, n = hits[0] if hits else (5, m)
        e0.append(a)
        src.append(n)
        e_scale.append(basis[a, m, n] if hits else 0.0)
    return grade, g_scale, e0, src, e_scale


def _component_tables(like: torch.Tensor):
    key = ("components", like.device, like.dtype)
    t = _CACHE.get(key)
    if t is None:
        grade, g_scale, e0, src, e_scale = _component_maps()
        idx = torch.tensor([grade, e0, src], device=like.device)
        scale = torch.tensor([g_scale, e_scale], device=like.device, dtype=like.dtype)
        t = _CACHE[key] = (idx, scale)
    return t


def _by_component(x, s, coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, uses_s):
    """The equi-linear layer as two batched GEMMs over the output components."""
    o, i = coeffs.shape[:2]
    lead = x.shape[:-2]
    (grade, e0, src), (g_scale, e_scale) = _component_tables(coeffs)
    # component-major copies: bmm on strided batches copies every batch item on its own
    xc = x.reshape(-1, i, 16).permute(2, 0, 1).contiguous()  # (16, M, in)
    w_grade = (coeffs[:, :, grade] * g_scale).permute(2, 1, 0).contiguous()  # (16, in, out)
    w_e0 = (coeffs[:, :, e0] * e_scale).permute(2, 1, 0).contiguous()
    y = torch.baddbmm(torch.bmm(xc, w_grade), xc.index_select(0, src), w_e0)  # (16, M, out)
    y = y.permute(1, 2, 0)  # (M, out, 16)
    flat_s = None if s is None else s.reshape(-1, s.shape[-1])
    extra = bias  # what component 0 of each output channel gets besides the maps
    if uses_s and w_s2mv is not None:
        extra = F.linear(flat_s, w_s2mv, bias)  # (M, out)
    if extra is not None:
        y = y + F.pad(extra[..., None], (0, 15))  # also makes y token-major contiguous
    mv = y.reshape(*lead, o, 16)
    if w_mv2s is None:
        return mv, None
    if uses_s and w_s2s is not None:
        s_out = F.linear(torch.cat([xc[0], flat_s], -1), torch.cat([w_mv2s, w_s2s], 1), b_s)
    else:
        s_out = F.linear(xc[0], w_mv2s, b_s)
    return mv, s_out.reshape(*lead, w_mv2s.shape[0])


def _fold_bias(o: int, bias, b_s, out_s: int, like: torch.Tensor):
    if bias is None and b_s is None:
        return None
    if bias is not None:  # onto component 0 of each output channel
        mv = F.pad(bias[:, None], (0, 15)).reshape(o * 16)
    else:
        mv = like.new_zeros(o * 16)
    if not out_s:
        return mv
    return torch.cat([mv, b_s if b_s is not None else like.new_zeros(out_s)])


def _check_linear(x: torch.Tensor, coeffs: torch.Tensor, bias) -> None:
    _check_mv(x)
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9:
        raise ValueError(f"coeffs must have shape (out, in, 9), got {tuple(coeffs.shape)}")
    if x.ndim < 2 or x.shape[-2] != coeffs.shape[1]:
        raise ValueError(
            f"x must have shape (..., {coeffs.shape[1]}, 16) to match coeffs "
            f"{tuple(coeffs.shape)}, got {tuple(x.shape)}"
        )
    if bias is not None and bias.shape != (coeffs.shape[0],):
        raise ValueError(f"bias must have shape ({coeffs.shape[0]},), got {tuple(bias.shape)}")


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
    """Equivariant linear map with scalar channels as one GEMM; arguments, shapes and results as
    :func:`hpga_fast.pga.layers.equi_linear_mixed`.

    Returns
    -------
    mv : (..., out, 16); s_out : (..., out_s) or None
    """
    _check_linear(x, coeffs, bias)
    check_residual(residual, w_mv2s is not None)
    o, i = coeffs.shape[:2]
    uses_s = s is not None and (w_s2mv is not None or (w_s2s is not None and w_mv2s is not None))
    out_s = 0 if w_mv2s is None else w_mv2s.shape[0]
    if min(o, i) >= BY_COMPONENT_MIN_CHANNELS:
        mv, s_out = _by_component(x, s, coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, uses_s)
    else:
        lead = x.shape[:-2]
        inp = x.reshape(*lead, i * 16)
        if uses_s:
            inp = torch.cat([inp, s], dim=-1)
        w = fold_mixed(coeffs, w_s2mv, w_mv2s, w_s2s, uses_s)
        y = F.linear(inp, w, _fold_bias(o, bias, b_s, out_s, coeffs))
        mv = y[..., : o * 16].unflatten(-1, (o, 16))
        s_out = y[..., o * 16 :] if out_s else None
    if residual is not None:
        mv = mv + residual[0]
        if s_out is not None:
            s_out = s_out + residual[1]
    return mv, s_out


# --------------------------------------------------------------------------- norms, nonlinearity
def equi_layer_norm(x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS):
    """``x / sqrt(clamp(mean_c <x_c, x_c>, eps))``, plain layer norm on s; x (..., C, 16)."""
    _check_mv(x)
    sq = ((x * x) @ _table("euclid", x)).mean(-1, keepdim=True)  # (..., 1)
    y = x * torch.rsqrt(torch.clamp(sq, min=eps))[..., None]
    return y, None if s is None else F.layer_norm(s, s.shape[-1:])


def equi_layer_norm_with_skip(
    x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS, reference: bool = False
):
    """As :func:`hpga_fast.pga.layers.equi_layer_norm_with_skip`."""
    return with_skip(equi_layer_norm, x, s, eps, reference)


def gated_gelu(x: torch.Tensor, s: torch.Tensor | None = None):
    """``x · σ(2√(2/π)(g + 0.044715 g³))``, g = x[..., 0]; exact GELU on s."""
    _check_mv(x)
    g = x[..., 0:1]
    y = x * torch.sigmoid(GELU_C * g * (1.0 + 0.044715 * g * g))
    return y, None if s is None else F.gelu(s)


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
    h = coeffs.shape[0] // 4
    z, _ = equi_linear_mixed(x, s, coeffs, bias, w_s2mv)
    gp = _bilinear("gp", z[..., :h, :], z[..., h : 2 * h, :])
    jn = _bilinear("join", z[..., 2 * h : 3 * h, :], z[..., 3 * h :, :])
    return torch.cat([gp, jn * reference[..., None, 14:15]], dim=-2)


# --------------------------------------------------------------------------- attention
def _features(mv, s, distance_aware: bool, is_query: bool) -> tuple[torch.Tensor, int]:
    """Features whose dot products are the reference's logits, and the reference's feature
    count (the scale uses it). Queries keep 16 components with the e0 ones zeroed."""
    c = mv.shape[-2]
    feats = [(mv * _table("euclid", mv) if is_query else mv).flatten(-2)]
    n = 8 * c
    if distance_aware:
        t, t0 = mv[..., 11:14], mv[..., 14:15]
        tt = (t * t).sum(-1, keepdim=True)
        if is_query:
            d = torch.cat([t0 * t0, tt, 2.0 * t0 * t], dim=-1)
        else:
            d = torch.cat([-tt, -(t0 * t0), t0 * t], dim=-1)
        feats.append(d.flatten(-2))
        n += 5 * c
    if s is not None:
        feats.append(s)
        n += s.shape[-1]
    return torch.cat(feats, dim=-1), n


def geometric_attention(
    q_mv: torch.Tensor,
    k_mv: torch.Tensor,
    v_mv: torch.Tensor,
    q_s: torch.Tensor | None = None,
    k_s: torch.Tensor | None = None,
    v_s: torch.Tensor | None = None,
    distance_aware: bool = False,
    causal: bool = False,
):
    """GATr multivector attention through ``scaled_dot_product_attention``; arguments and
    shapes as :func:`hpga_fast.pga.layers.geometric_attention`."""
    if (q_s is None) != (k_s is None):
        raise ValueError("q_s and k_s must both be given or both be None")
    for name, t in (("q_mv", q_mv), ("k_mv", k_mv), ("v_mv", v_mv)):
        if t.ndim != 5 or t.shape[-1] != 16:
            raise ValueError(f"{name} must have shape (B, H, N, C, 16), got {tuple(t.shape)}")
    qf, nf = _features(q_mv, q_s, distance_aware, is_query=True)
    kf, _ = _features(k_mv, k_s, distance_aware, is_query=False)
    cv = v_mv.shape[-2]
    v = v_mv.flatten(-2)
    if v_s is not None:
        v = torch.cat([v, v_s], dim=-1)
    h = q_mv.shape[1]
    if kf.shape[1] != h:  # multi-query: one key/value head for every query head
        kf, v = kf.expand(-1, h, -1, -1), v.expand(-1, h, -1, -1)
    if qf.shape[0] == 0 or qf.shape[2] == 0 or kf.shape[2] == 0:
        # empty batch or sequence: torch's fused kernel refuses zero-sized inputs
        logits = torch.einsum("bhnf,bhmf->bhnm", qf, kf) / math.sqrt(nf)
        out = torch.softmax(logits, dim=-1) @ v
    else:
        out = F.scaled_dot_product_attention(qf, kf, v, is_causal=causal, scale=1.0 / math.sqrt(nf))
    out_mv = out[..., : cv * 16].unflatten(-1, (cv, 16))
    return out_mv, None if v_s is None else out[..., cv * 16 :]


def packed_geometric_attention(
    qkv_mv: torch.Tensor,
    qkv_s: torch.Tensor | None,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
):
    """:func:`geometric_attention` on one packed q|k|v projection; as
    :func:`hpga_fast.pga.layers.packed_geometric_attention`.

    Returns
    -------
    out_mv : (..., N, H·C, 16); out_s : (..., N, H·S) or None
    """
    check_packed_qkv(qkv_mv, qkv_s, num_heads, kv_heads)
    lead, n = qkv_mv.shape[:-3], qkv_mv.shape[-3]
    b = math.prod(lead)

    def heads(t):
        if t is not None:
            t = t.reshape(b, n, *t.shape[len(lead) + 1 :])
        return split_packed_heads(t, num_heads, kv_heads)

    o_mv, o_s = geometric_attention(*heads(qkv_mv), *heads(qkv_s), distance_aware, causal)
    o_mv = o_mv.transpose(1, 2).reshape(*lead, n, num_heads * o_mv.shape[-2], 16)
    if o_s is not None:
        o_s = o_s.transpose(1, 2).reshape(*lead, n, num_heads * o_s.shape[-1])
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
