"""Reference (torch) functionals of the P-GATr layer primitives.

These define the exact math of every fused kernel in ``hpga_kernels``; the equivalence suite
compares each kernel against these functions evaluated in float64. The ``nn`` modules call them
through ``hpga_fast.ops``, which picks the backend.

Shapes: multivectors ``(..., channels, 16)``, scalars ``(..., s_channels)``.
"""

from __future__ import annotations

import math
import sys

import torch
import torch.nn.functional as F

from hpga_fast.pga.functional import (
    _check_mv,
    equi_linear,
    geometric_product,
    inner_components,
    join,
)

# GATr's normalisation clamps the mean squared norm from below at this value.
NORM_EPS = 0.01
GELU_C = 2.0 * math.sqrt(2.0 / math.pi)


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
    """Equivariant linear map with scalar channels.

    ``mv_out = equi_linear(x, coeffs, bias)``, plus ``s @ w_s2mv.T`` on component 0;
    ``s_out = x[..., 0] @ w_mv2s.T + s @ w_s2s.T + b_s``; plus ``residual`` when given.

    Parameters
    ----------
    x : (..., in, 16)
    s : (..., in_s) or None
    coeffs : (out, in, 9); bias : (out,) or None
    w_s2mv : (out, in_s) or None; w_mv2s : (out_s, in) or None; w_s2s : (out_s, in_s) or None;
    b_s : (out_s,) or None
    residual : (r_mv (..., out, 16), r_s (..., out_s) or None) or None
        Added to the outputs (a pre-norm block's skip connection); ``r_s`` must be given
        exactly when there are output scalars.

    Returns
    -------
    mv : (..., out, 16); s_out : (..., out_s) or None (None when ``w_mv2s`` is None)
    """
    check_residual(residual, w_mv2s is not None)
    y = equi_linear(x, coeffs, bias)
    if s is not None and w_s2mv is not None:
        y = torch.cat([y[..., :1] + (s @ w_s2mv.T)[..., None], y[..., 1:]], dim=-1)
    if residual is not None:
        y = y + residual[0]
    if w_mv2s is None:
        return y, None
    s_out = x[..., 0] @ w_mv2s.T
    if s is not None and w_s2s is not None:
        s_out = s_out + s @ w_s2s.T
    if b_s is not None:
        s_out = s_out + b_s
    if residual is not None:
        s_out = s_out + residual[1]
    return y, s_out


def check_residual(residual, has_s_out: bool) -> None:
    """``residual`` is None or (r_mv, r_s) with r_s given iff there are output scalars."""
    if residual is None:
        return
    if not isinstance(residual, tuple | list) or len(residual) != 2:
        raise ValueError(f"residual must be None or a pair (r_mv, r_s), got {type(residual)}")
    if (residual[1] is not None) != has_s_out:
        got = "a tensor" if residual[1] is not None else None
        raise ValueError(
            "residual scalars must be given exactly when the layer has output scalars "
            f"(output scalars: {has_s_out}, got r_s={got})"
        )


def equi_layer_norm(x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS):
    """E(3)-equivariant layer norm: ``x / sqrt(clamp(mean_c <x_c, x_c>, eps))``.

    Scalars get a plain layer norm without affine parameters.

    Parameters
    ----------
    x : (..., C, 16); s : (..., S) or None

    Returns
    -------
    (x_normed (..., C, 16), s_normed (..., S) or None)
    """
    _check_mv(x)
    sq = (inner_components(x) ** 2).sum(-1).mean(-1, keepdim=True)
    y = x / torch.sqrt(torch.clamp(sq, min=eps))[..., None]
    s_out = None if s is None else F.layer_norm(s, s.shape[-1:])
    return y, s_out


def reference_multivector(mv: torch.Tensor) -> torch.Tensor:
    """The join's reference: mean over items and channels, (..., N, C, 16) -> (..., 1, 16)."""
    if mv.ndim < 3 or mv.shape[-1] != 16:
        raise ValueError(f"the reference needs mv of shape (..., N, C, 16), got {tuple(mv.shape)}")
    return mv.mean(dim=(-3, -2))[..., None, :]


def equi_layer_norm_with_skip(
    x: torch.Tensor, s: torch.Tensor | None = None, eps: float = NORM_EPS,
    reference: bool = False,
):  # fmt: skip
    """``(*equi_layer_norm(x, s, eps), x, s)``: the norm and the inputs for a pre-norm block's
    skip branch (the triton kernel adds the skip branch's gradient inside the norm's backward).
    With ``reference=True`` also the join's reference multivector, the mean of x over items and
    channels (whose gradient the kernel adds in the same place).

    Returns
    -------
    x_normed : (..., C, 16); s_normed : (..., S) or None; x; s; with ``reference``: the
    reference (..., 1, 16) of x (..., N, C, 16)
    """
    return with_skip(equi_layer_norm, x, s, eps, reference)


def with_skip(norm, x, s, eps: float, reference: bool):
    """``equi_layer_norm_with_skip`` on a backend's ``norm(x, s, eps)``: every backend returns
    the same tuple around its own norm."""
    y, ys = norm(x, s, eps)
    if not reference:
        return y, ys, x, s
    return y, ys, x, s, reference_multivector(x)


def gated_gelu(x: torch.Tensor, s: torch.Tensor | None = None):
    """Scalar-gated GELU: ``x · σ(2√(2/π)(g + 0.044715 g³))`` with g = x[..., 0]; exact GELU on s.

    Parameters
    ----------
    x : (..., C, 16); s : (..., S) or None
    """
    _check_mv(x)
    g = x[..., 0:1]
    y = x * torch.sigmoid(GELU_C * (g + 0.044715 * g**3))
    return y, None if s is None else F.gelu(s)


def geometric_bilinear(
    x: torch.Tensor,
    s: torch.Tensor | None,
    coeffs: torch.Tensor,
    reference: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
) -> torch.Tensor:
    """Four equivariant projections; geometric product of the first two, join of the last two.

    Parameters
    ----------
    x : (..., in, 16); s : (..., in_s) or None
    coeffs : (4h, in, 9): channels [0:h] left and [h:2h] right factors of the geometric product,
        [2h:3h] and [3h:4h] the join's.
    reference : (..., 16) broadcastable to x[..., 0, :] (one reference multivector per item/batch)
    bias : (4h,) or None; w_s2mv : (4h, in_s) or None

    Returns
    -------
    (..., 2h, 16): ``cat(gp(l, r), join(jl, jr, reference))`` over channels.
    """
    if coeffs.shape[0] % 4:
        raise ValueError(f"coeffs must have 4h output channels, got {tuple(coeffs.shape)}")
    h = coeffs.shape[0] // 4
    z, _ = equi_linear_mixed(x, s, coeffs, bias, w_s2mv)
    gp = geometric_product(z[..., :h, :], z[..., h : 2 * h, :])
    jn = join(z[..., 2 * h : 3 * h, :], z[..., 3 * h :, :], reference[..., None, :])
    return torch.cat([gp, jn], dim=-2)


def attention_features(
    mv: torch.Tensor, s: torch.Tensor | None, distance_aware: bool, is_query: bool
) -> torch.Tensor:
    """Per-token attention features whose dot products give GATr's logits (unscaled).

    ``mv (..., C, 16)`` contributes its 8 inner-product components per channel; ``s (..., S)`` is
    appended. With ``distance_aware`` each channel adds 5 features with
    ``φ(q)·ψ(k) = −‖q·k₀ − k·q₀‖²`` (q, k the e0-trivector parts [11, 12, 13], q₀, k₀ the e123
    components).

    Returns (..., 8C [+5C] [+S]).
    """
    feats = [inner_components(mv).flatten(-2)]
    if distance_aware:
        t = mv[..., 11:14]
        t0 = mv[..., 14:15]
        tt = (t**2).sum(-1, keepdim=True)
        if is_query:
            d = torch.cat([t0**2, tt, 2.0 * t0 * t], dim=-1)
        else:
            d = torch.cat([-tt, -(t0**2), t0 * t], dim=-1)
        feats.append(d.flatten(-2))
    if s is not None:
        feats.append(s)
    return torch.cat(feats, dim=-1)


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
    """GATr multivector attention.

    Parameters
    ----------
    q_mv : (B, H, N, C, 16); k_mv : (B, Hk, M, C, 16); v_mv : (B, Hk, M, Cv, 16), Hk in {1, H}
        (Hk = 1 is multi-query attention).
    q_s, k_s : (B, H|Hk, N|M, S) or None (both or neither); v_s : (B, Hk, M, Sv) or None
    distance_aware : add the −‖q·k₀ − k·q₀‖² term per channel
    causal : mask keys after the query position (N == M)

    Returns
    -------
    out_mv : (B, H, N, Cv, 16); out_s : (B, H, N, Sv) or None

    Logits are ``(Σ_c <q_c, k_c> [+ distance term] + q_s·k_s) / sqrt(F)`` with F the number of
    features (8C [+ 5C] + S).
    """
    if (q_s is None) != (k_s is None):
        raise ValueError("q_s and k_s must both be given or both be None")
    for name, t in (("q_mv", q_mv), ("k_mv", k_mv), ("v_mv", v_mv)):
        if t.ndim != 5 or t.shape[-1] != 16:
            raise ValueError(f"{name} must have shape (B, H, N, C, 16), got {tuple(t.shape)}")
    qf = attention_features(q_mv, q_s, distance_aware, is_query=True)
    kf = attention_features(k_mv, k_s, distance_aware, is_query=False)
    b, hk, m, cv, _ = v_mv.shape
    v = v_mv.flatten(-2)
    if v_s is not None:
        v = torch.cat([v, v_s], dim=-1)
    scale = 1.0 / math.sqrt(qf.shape[-1])
    logits = torch.einsum("bhnf,bhmf->bhnm", qf, kf.expand(-1, q_mv.shape[1], -1, -1)) * scale
    if causal:
        n = logits.shape[-2]
        mask = torch.ones(n, m, dtype=torch.bool, device=logits.device).tril()
        logits = logits.masked_fill(~mask, float("-inf"))
    attn = torch.softmax(logits, dim=-1)
    out = torch.einsum("bhnm,bhmf->bhnf", attn, v.expand(-1, q_mv.shape[1], -1, -1))
    out_mv = out[..., : cv * 16].unflatten(-1, (cv, 16))
    out_s = None if v_s is None else out[..., cv * 16 :]
    return out_mv, out_s


def check_packed_qkv(qkv_mv, qkv_s, num_heads, kv_heads) -> None:
    """Shapes of a packed q|k|v projection (see :func:`packed_geometric_attention`)."""
    if not isinstance(num_heads, int) or num_heads < 1:
        raise ValueError(f"num_heads must be a positive int, got {num_heads!r}")
    if kv_heads not in (1, num_heads):
        raise ValueError(f"kv_heads must be 1 or num_heads={num_heads}, got {kv_heads!r}")
    parts = num_heads + 2 * kv_heads
    if qkv_mv.ndim < 3 or qkv_mv.shape[-1] != 16 or qkv_mv.shape[-2] % parts:
        raise ValueError(
            f"qkv_mv must have shape (..., N, (num_heads + 2·kv_heads)·C, 16) with "
            f"num_heads={num_heads}, kv_heads={kv_heads}, got {tuple(qkv_mv.shape)}"
        )
    if qkv_s is not None and (
        qkv_s.shape[:-1] != qkv_mv.shape[:-2] or qkv_s.shape[-1] % parts
        or qkv_s.dtype != qkv_mv.dtype or qkv_s.device != qkv_mv.device
    ):  # fmt: skip
        raise ValueError(
            f"qkv_s must have shape (..., N, (num_heads + 2·kv_heads)·S) matching qkv_mv "
            f"{tuple(qkv_mv.shape)} and its dtype and device, got {tuple(qkv_s.shape)} "
            f"{qkv_s.dtype} on {qkv_s.device}"
        )


def split_packed_heads(t: torch.Tensor | None, num_heads: int, kv_heads: int):
    """Views q, k, v (B, H|Hk, N, c[, 16]) of a packed (B, N, (H + 2Hk)·c[, 16]) tensor (Nones
    for None): the channel blocks ``[q heads | k heads | v heads]``, heads transposed forward."""
    if t is None:
        return None, None, None
    c = t.shape[2] // (num_heads + 2 * kv_heads)
    sizes = (num_heads, kv_heads, kv_heads)
    parts = t.split([h * c for h in sizes], dim=2)
    return tuple(x.unflatten(2, (h, c)).transpose(1, 2) for x, h in zip(parts, sizes))


def packed_geometric_attention(
    qkv_mv: torch.Tensor,
    qkv_s: torch.Tensor | None,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
):
    """:func:`geometric_attention` on the packed output of one q|k|v projection.

    Parameters
    ----------
    qkv_mv : (..., N, (H + 2·Hk)·C, 16)
        Channels ``[q heads | k heads | v heads]``, each head's C channels contiguous.
    qkv_s : (..., N, (H + 2·Hk)·S) or None
        Scalars in the same order.
    num_heads, kv_heads : H and Hk in {1, H}
    distance_aware, causal : as in :func:`geometric_attention`

    Returns
    -------
    out_mv : (..., N, H·C, 16); out_s : (..., N, H·S) or None (heads concatenated per token)
    """
    check_packed_qkv(qkv_mv, qkv_s, num_heads, kv_heads)
    lead, n = qkv_mv.shape[:-3], qkv_mv.shape[-3]
    b = math.prod(lead)

    def heads(t):  # (..., N, (H + 2Hk)·c[, 16]) -> q, k, v (B, H|Hk, N, c[, 16])
        if t is not None:
            t = t.reshape(b, n, *t.shape[len(lead) + 1 :])
        return split_packed_heads(t, num_heads, kv_heads)

    o_mv, o_s = geometric_attention(*heads(qkv_mv), *heads(qkv_s), distance_aware, causal)
    o_mv = o_mv.transpose(1, 2).flatten(2, 3)
    o_mv = o_mv.reshape(*lead, n, o_mv.shape[-2], 16)
    if o_s is not None:
        o_s = o_s.transpose(1, 2).flatten(2, 3)
        o_s = o_s.reshape(*lead, n, o_s.shape[-1])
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
    """One pre-norm P-GATr block with the join's reference computed from its input.

    ``x + Attn(Norm(x))``, then ``x + Lin(GELU(Bilinear(Norm(x))))``: what ``PGATrBlock`` does
    when called without a reference, written out on the block's weights.

    Parameters
    ----------
    mv : (..., N, C, 16); s : (..., N, S) or None
    weights : 27 tensors (None where a layer has no such weight), per layer ``coeffs, bias,
        w_s2mv, w_mv2s, w_s2s, b_s``: the attention's q|k|v and output projections, the
        bilinear's projection (its first three only) and output projection, the MLP's output
        projection
    num_heads, kv_heads, distance_aware, causal : the attention's options
    eps : the equivariant norms' clamp

    Returns
    -------
    mv : (..., N, C, 16); s : (..., N, S) or None
    """
    return compose_block(sys.modules[__name__], mv, s, weights, num_heads, kv_heads,
                         distance_aware, causal, eps)  # fmt: skip


def compose_block(prims, mv, s, weights, num_heads, kv_heads, distance_aware, causal, eps):
    """`pgatr_block` on the primitives of ``prims`` (a module with ``reference_multivector``,
    ``equi_layer_norm``, ``equi_linear_mixed``, ``packed_geometric_attention``,
    ``geometric_bilinear``, ``gated_gelu``): the reference's and the dense backend's block are
    this one composition."""
    if len(weights) != 27:
        raise ValueError(f"pgatr_block takes 27 weights, got {len(weights)}")
    wq, wo, wp, wt, wl = weights[0:6], weights[6:12], weights[12:15], weights[15:21], weights[21:]
    ref = prims.reference_multivector(mv)
    h, hs = prims.equi_layer_norm(mv, s, eps)
    q, qs = prims.equi_linear_mixed(h, hs, *wq)
    o, os_ = prims.packed_geometric_attention(q, qs, num_heads, kv_heads, distance_aware, causal)
    x2, s2 = prims.equi_linear_mixed(o, os_, *wo, residual=(mv, s))
    h, hs = prims.equi_layer_norm(x2, s2, eps)
    z = prims.geometric_bilinear(h, hs, wp[0], ref, wp[1], wp[2])
    y, ys = prims.equi_linear_mixed(z, hs, *wt)
    g, gs = prims.gated_gelu(y, ys)
    return prims.equi_linear_mixed(g, gs, *wl, residual=(x2, s2))
