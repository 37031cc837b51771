"""GATr multivector attention as a Triton flash-attention kernel.

The reference is ``hpga_fast.pga.layers.geometric_attention``: per-token features (the 8
inner-product components of every query/key channel, optionally 5 distance-aware features per
channel, then the scalar channels) give the logits ``q_f · k_f / sqrt(F)``; the values are all 16
components of every value channel plus the value scalars.

How the features are formed without materialising them
------------------------------------------------------
A q/k channel chunk is loaded as a ``(rows, BLOCK_C, 16)`` register tile straight from the
``(..., C, 16)`` layout (contiguous, so every 128-byte line is used; reading only the 8
inner-product components would touch the same lines). The query's e0-components are zeroed, so
the 16-wide dot equals the 8-wide inner product. With ``distance_aware`` the 5 extra features of
a channel go into free e0-slots of that same tile: slot A ``q₀² | −‖k‖²``, slot B
``‖q‖² | −k₀²`` and the three e0-trivector slots ``2q₀q_j | k₀k_j`` (q, k the e0-trivector
parts, q₀, k₀ the e123 component). One ``tl.dot`` over ``BLOCK_C·16`` then yields inner product
plus distance term of every channel in the chunk. The backward maps feature gradients back through
the same slots (chain rule in registers). Slot indices are derived from ``hpga_fast.pga.tables``
(``_attention_stages.py``, with the kernels' shared ``@triton.jit`` helpers and autotune configs;
the forward kernel is in ``_attention_fwd.py``, the backward ones in ``_attention_bwd.py``).

Kernels
-------
- forward (grid: kv-group × row block × [value chunk]): when all keys fit one tile (``M ≤
  BLOCK_M``, the hPGA-DP case of 16 tokens) the logits are computed once, softmaxed exactly and the
  values are streamed chunk by chunk; otherwise an online softmax (exp2, log2e folded into the
  scale) over key blocks, the value features then split over the grid. The log2-domain
  logsumexp is saved for the backward.
- backward, fused (all rows of a kv group and all keys in one tile of at most
  ``FUSED_BWD_MAX_TILE`` elements, i.e. hPGA-DP's 16-token sequences): one
  program per kv group recomputes P from the saved LSE, streams dO/V chunks for dP and dV, forms
  ``dS = P ∘ (dP − rowsum(P ∘ dP))`` (that rowsum equals rowsum(dO ∘ O) in exact arithmetic, and
  saves reading O), then streams q/k chunks again for dQ and dK. Multi-query rows (all H query
  heads of the one kv head) are rows of the same tile, so dK/dV sum over heads inside the dot:
  no atomics, no partial buffers.
- backward, split (longer sequences, row blocks of at most ``SPLIT_BLOCK_R``): kernel A writes P
  and dS (B·Hk × R × M floats; delta from rowsum(P ∘ dP) when all keys fit one tile, else from
  rowsum(dO ∘ O)); kernel B loops over row blocks for dK/dV of one key block and feature chunk;
  kernel C loops over key blocks for dQ. The fused kernel's register pressure grows with the
  tile, the split kernels' far less (see ``FUSED_BWD_MAX_TILE``). P and dS are O(R·M) floats
  per kv group, which is why ``impl="auto"`` may route long sequences to SDPA once the lead fills
  ``AUTO_TABLE``.

Rows: query rows of one kv group are ``r = g·N + n`` over the ``G = H / Hk`` query heads that share
it (G = 1 without multi-query), so a multi-query group is one tall tile.

Bytes-moved floor: forward reads q, k, v (+ scalars) once and writes out (+ 4 B of LSE per row);
the fused backward reads q, k, v, dO and writes dq, dk, dv (it re-reads q/k chunks, which are
L2-resident by then; O is not needed). ``hpga_fast.profile.cases.attention`` times each case.
"""

from __future__ import annotations

import math

import torch

from hpga_fast.pga.layers import attention_features, check_packed_qkv, split_packed_heads

from ._attention_bwd import _attn_bwd_dkdv_kernel, _attn_bwd_dq_kernel, _attn_bwd_kernel
from ._attention_fwd import _attn_fwd_kernel
from ._attention_stages import _configs  # noqa: F401  (scripts/ptxas_report.py reads it here)
from ._common import cdiv, empty, next_pow2
from ._launch import launch

__all__ = ["geometric_attention", "packed_geometric_attention"]

# ----------------------------------------------------------------------------------------------
# constants
# ----------------------------------------------------------------------------------------------
LOG2E = 1.4426950408889634

# fp32 dots: None follows the other Triton GEMMs (``equi_linear.default_precision``: TF32 on a
# CUDA device when ``torch.backends.cuda.matmul.allow_tf32`` is on, else exact "ieee"), so
# `hpga_fast.ops.set_fp32_precision` sets the attention's math too. Exact-fp32 dots are FMA loops
# with blocked register layouts: at 64-token tiles they spilled tens of KB per thread in the
# backward (ptxas, sm_90), where the TF32 MMA layouts did not. "ieee" / "tf32" force one.
# Half-precision inputs are upcast in registers and dotted as tf32.
FP32_DOT_PRECISION: str | None = None
HALF_DOT_PRECISION = "tf32"

# The fused backward (one program per kv group holds P, dP and dS of the whole sequence, plus the
# dO/V and q/k chunks) only for tiles up to this many row x key elements; larger ones take the
# three-kernel backward with row blocks of at most SPLIT_BLOCK_R. Why: register pressure. ptxas
# (sm_90, Triton 3.9; scripts/ptxas_report.py) reports for the P-GATr denoiser's 64-token heads
# (64 x 64 tiles) 4-78 KB of spills per thread in the fused kernel with exact-fp32 dots and
# 0.6-2.2 KB with TF32, and at most 0.5 KB for the split kernels at 32 rows (none at 8 warps); on
# an H100 that fused backward took 7.7 ms per call (23x its forward). At 16 x 16 (hPGA-DP's
# 16-token encoder) fusing saves two launches and the P/dS round trip for a few bytes of spill.
FUSED_BWD_MAX_TILE = 16 * 16
SPLIT_BLOCK_R = 32

# Largest row / key tile. A whole hPGA-DP sequence (16 tokens; ×H query heads under multi-query)
# fits, which enables the single-tile forward and the fused backward.
MAX_BLOCK_R = 128
MAX_BLOCK_M = 128

# impl="auto": list of (predicate(shape_info) -> bool, impl) rules, first match wins; the lead
# fills it from GPU timings. shape_info keys: B, H, Hk, N, M, C, Cv, S, Sv, distance_aware,
# causal, dtype. Until then everything goes to the Triton kernel.
AUTO_TABLE: list = []



# ----------------------------------------------------------------------------------------------
# launchers
# ----------------------------------------------------------------------------------------------
def _mv_rows(t):
    """t with its (C, 16) tail contiguous (the kernels index components as c·16 + i)."""
    if t.stride(-1) == 1 and (t.shape[-2] <= 1 or t.stride(-2) == 16):
        return t
    return t.contiguous()


def _s_rows(t):
    if t is None or t.stride(-1) == 1 or t.shape[-1] <= 1:
        return t
    return t.contiguous()


def _strides3(t, ref):
    """(b, h, n) strides of t, or those of ref when t is None (then never dereferenced)."""
    return tuple((t if t is not None else ref).stride()[:3])


def _pad16(n):
    return max(16, next_pow2(max(n, 1)))


def _dot_precision(dtype, device) -> str:
    if dtype != torch.float32:
        return HALF_DOT_PRECISION
    if FP32_DOT_PRECISION is not None:
        return FP32_DOT_PRECISION
    from .equi_linear import default_precision

    return default_precision(dtype, device)


def _plan(B, H, Hk, N, M, C, Cv, S, Sv, distance_aware, causal, dtype, device):
    G = H // Hk
    R = G * N
    block_r = min(_pad16(R), MAX_BLOCK_R)
    block_m = min(_pad16(M), MAX_BLOCK_M)
    feats = 8 * C + (5 * C if distance_aware else 0) + S
    scale = 1.0 / math.sqrt(feats)
    fused = (M <= block_m) and (R <= block_r) and block_r * block_m <= FUSED_BWD_MAX_TILE
    return dict(
        G=G, R=R, BLOCK_R=block_r, BLOCK_M=block_m, SINGLE_KV=M <= block_m, FUSED=fused,
        # the backward's row tile: whole rows when fused, else at most SPLIT_BLOCK_R
        BWD_BLOCK_R=block_r if fused else min(block_r, max(16, SPLIT_BLOCK_R)),
        scale=scale, S_PAD=_pad16(S), SV_PAD=_pad16(Sv), HAS_S=int(S > 0), HAS_VS=int(Sv > 0),
        DOT_PREC=_dot_precision(dtype, device),
    )  # fmt: skip


def _dims(q, k, v, qs, vs):
    B, H, N, C, _ = q.shape
    Hk, M = k.shape[1], k.shape[2]
    Cv = v.shape[3]
    S = 0 if qs is None else qs.shape[-1]
    Sv = 0 if vs is None else vs.shape[-1]
    return B, H, Hk, N, M, C, Cv, S, Sv


def _forward(q, k, v, qs, ks, vs, distance_aware, causal, out=None):
    """o (B, H, N, Cv, 16), os (B, H, N, Sv) | None, lse, plan; ``out`` = (o, os) views to write
    (contiguous tails, any (b, h, n) strides), else new contiguous buffers."""
    B, H, Hk, N, M, C, Cv, S, Sv = _dims(q, k, v, qs, vs)
    pl = _plan(B, H, Hk, N, M, C, Cv, S, Sv, distance_aware, causal, q.dtype, q.device)
    dev = q.device
    if out is None:
        o = empty((B, H, N, Cv, 16), dev, q.dtype)
        os_ = None if vs is None else empty((B, H, N, Sv), dev, q.dtype)
    else:
        o, os_ = out
    lse = empty((B * Hk, pl["R"]), dev, torch.float32)
    if B == 0 or N == 0 or H == 0:
        return o, os_, lse, pl
    if M == 0:  # softmax over no keys: the reference's einsum gives zeros
        o.zero_()
        if os_ is not None:
            os_.zero_()
        lse.fill_(float("-inf"))
        return o, os_, lse, pl
    R, br = pl["R"], pl["BLOCK_R"]

    def grid(meta):
        nv = 1 if pl["SINGLE_KV"] else cdiv(Cv, meta["BLOCK_CV"])
        return (B * Hk, cdiv(R, br), nv)

    launch(_attn_fwd_kernel, grid,
        q, k, v, qs if qs is not None else q, ks if ks is not None else k,
        vs if vs is not None else v, o, os_ if os_ is not None else o, lse,
        *q.stride()[:3], *k.stride()[:3], *v.stride()[:3],
        *_strides3(qs, q), *_strides3(ks, k), *_strides3(vs, v),
        *o.stride()[:3], *_strides3(os_, o),
        Hk, pl["G"], N, R, M, C, Cv, S, Sv, pl["scale"] * LOG2E,
        DA=bool(distance_aware), CAUSAL=bool(causal), HAS_S=pl["HAS_S"], HAS_VS=pl["HAS_VS"],
        SINGLE_KV=pl["SINGLE_KV"], BLOCK_R=br, BLOCK_M=pl["BLOCK_M"], S_PAD=pl["S_PAD"],
        SV_PAD=pl["SV_PAD"], DOT_PREC=pl["DOT_PREC"],
    )  # fmt: skip
    return o, os_, lse, pl


def _backward(q, k, v, qs, ks, vs, o, os_, lse, do, dos, distance_aware, causal, pl, grads=None):
    """dq, dk, dv, dqs, dks, dvs: written into ``grads`` (views with the inputs' shapes and
    contiguous tails, e.g. of one packed buffer) or into new contiguous buffers."""
    B, H, Hk, N, M, C, Cv, S, Sv = _dims(q, k, v, qs, vs)
    dev, dt = q.device, q.dtype
    if grads is None:
        grads = tuple(
            None if t is None else empty(t.shape, dev, dt) for t in (q, k, v, qs, ks, vs)
        )
    dq, dk, dv, dqs, dks, dvs = grads
    if B == 0 or H == 0 or M == 0 or N == 0:
        for g in grads:
            if g is not None:
                g.zero_()
        return grads
    R, br, bm = pl["R"], pl["BWD_BLOCK_R"], pl["BLOCK_M"]
    fused = pl["FUSED"]
    if fused:
        p_buf = ds_buf = lse  # never dereferenced
    else:
        p_buf = empty((B * Hk, R, M), dev, torch.float32)
        ds_buf = empty((B * Hk, R, M), dev, torch.float32)
    if dos is None and vs is not None:
        dos = torch.zeros_like(os_)
    common = dict(
        DA=bool(distance_aware), CAUSAL=bool(causal), HAS_S=pl["HAS_S"], HAS_VS=pl["HAS_VS"],
        BLOCK_R=br, BLOCK_M=bm, S_PAD=pl["S_PAD"], SV_PAD=pl["SV_PAD"], DOT_PREC=pl["DOT_PREC"],
    )  # fmt: skip
    alt = lambda t, ref: t if t is not None else ref  # noqa: E731
    launch(_attn_bwd_kernel, (B * Hk, cdiv(R, br)),
        q, k, v, alt(qs, q), alt(ks, k), alt(vs, v), o, alt(os_, o), do, alt(dos, do), lse,
        p_buf, ds_buf, dq, dk, dv, alt(dqs, dq), alt(dks, dk), alt(dvs, dv),
        *q.stride()[:3], *k.stride()[:3], *v.stride()[:3],
        *_strides3(qs, q), *_strides3(ks, k), *_strides3(vs, v),
        *o.stride()[:3], *_strides3(os_, o), *do.stride()[:3], *_strides3(dos, do),
        *dq.stride()[:3], *dk.stride()[:3], *dv.stride()[:3],
        *_strides3(dqs, dq), *_strides3(dks, dk), *_strides3(dvs, dv),
        Hk, pl["G"], N, R, M, C, Cv, S, Sv, pl["scale"] * LOG2E, pl["scale"],
        SINGLE_KV=pl["SINGLE_KV"], FUSED=fused, **common,
    )  # fmt: skip
    if fused:
        return grads

    def grid_kv(meta):
        n = cdiv(C, meta["BLOCK_C"]) + cdiv(Cv, meta["BLOCK_CV"])
        return (B * Hk, n + pl["HAS_S"] + pl["HAS_VS"], cdiv(M, bm))

    launch(_attn_bwd_dkdv_kernel, grid_kv,
        q, k, alt(qs, q), do, alt(dos, do), p_buf, ds_buf, dk, dv, alt(dks, dk), alt(dvs, dv),
        *q.stride()[:3], *k.stride()[:3], *_strides3(qs, q),
        *do.stride()[:3], *_strides3(dos, do),
        *dk.stride()[:3], *dv.stride()[:3], *_strides3(dks, dk), *_strides3(dvs, dv),
        Hk, pl["G"], N, R, M, C, Cv, S, Sv, **common,
    )  # fmt: skip

    def grid_q(meta):
        return (B * Hk, cdiv(C, meta["BLOCK_C"]) + pl["HAS_S"], cdiv(R, br))

    launch(_attn_bwd_dq_kernel, grid_q,
        q, k, alt(ks, k), ds_buf, dq, alt(dqs, dq),
        *q.stride()[:3], *k.stride()[:3], *_strides3(ks, k),
        *dq.stride()[:3], *_strides3(dqs, dq),
        Hk, pl["G"], N, R, M, C, Cv, S, Sv, **common,
    )  # fmt: skip
    return grads


# ----------------------------------------------------------------------------------------------
# autograd
# ----------------------------------------------------------------------------------------------
class _GeometricAttentionFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, k, v, qs, ks, vs, distance_aware, causal):
        q, k, v = _mv_rows(q), _mv_rows(k), _mv_rows(v)
        qs, ks, vs = _s_rows(qs), _s_rows(ks), _s_rows(vs)
        o, os_, lse, pl = _forward(q, k, v, qs, ks, vs, distance_aware, causal)
        ctx.save_for_backward(q, k, v, qs, ks, vs, o, os_, lse)
        ctx.flags = (distance_aware, causal, pl)
        return o, os_

    @staticmethod
    def backward(ctx, do, dos):
        q, k, v, qs, ks, vs, o, os_, lse = ctx.saved_tensors
        distance_aware, causal, pl = ctx.flags
        do = _mv_rows(do)
        dos = _s_rows(dos)
        grads = _backward(q, k, v, qs, ks, vs, o, os_, lse, do, dos, distance_aware, causal, pl)
        return (*grads, None, None)


def _token_major(shape_bhn, tail, dtype, device):
    """A new (B, N, H, *tail) buffer and its (B, H, N, *tail) view."""
    B, H, N = shape_bhn
    t = empty((B, N, H, *tail), device, dtype)
    return t, t.transpose(1, 2)


class _PackedAttentionFn(torch.autograd.Function):
    """Attention on packed, token-major q|k|v: the heads are strided views of the input, the
    output and the gradient are written token-major, so neither direction copies."""

    @staticmethod
    def forward(ctx, qkv, qkv_s, heads, kv_heads, distance_aware, causal):
        qkv = _mv_rows(qkv)
        qkv_s = _s_rows(qkv_s)
        q, k, v = split_packed_heads(qkv, heads, kv_heads)
        qs, ks, vs = split_packed_heads(qkv_s, heads, kv_heads)
        B, H, N, C, _ = q.shape
        o_tok, o = _token_major((B, H, N), (C, 16), qkv.dtype, qkv.device)
        os_tok = os_ = None
        if qs is not None:
            os_tok, os_ = _token_major((B, H, N), (qs.shape[-1],), qkv.dtype, qkv.device)
        _, _, lse, pl = _forward(q, k, v, qs, ks, vs, distance_aware, causal, out=(o, os_))
        ctx.save_for_backward(qkv, qkv_s, o_tok, os_tok, lse)
        ctx.flags = (heads, kv_heads, distance_aware, causal, pl)
        return o_tok.flatten(2, 3), (None if os_tok is None else os_tok.flatten(2, 3))

    @staticmethod
    def backward(ctx, do, dos):
        qkv, qkv_s, o_tok, os_tok, lse = ctx.saved_tensors
        heads, kv_heads, distance_aware, causal, pl = ctx.flags
        q, k, v = split_packed_heads(qkv, heads, kv_heads)
        qs, ks, vs = split_packed_heads(qkv_s, heads, kv_heads)
        B, H, N, C, _ = q.shape
        o = o_tok.transpose(1, 2)
        os_ = None if os_tok is None else os_tok.transpose(1, 2)
        do = _mv_rows(do).unflatten(2, (H, C)).transpose(1, 2)
        if dos is not None and os_ is not None:
            dos = _s_rows(dos).unflatten(2, (H, os_.shape[-1])).transpose(1, 2)
        dqkv = empty(qkv.shape, qkv.device, qkv.dtype)
        dqkv_s = None if qkv_s is None else empty(qkv_s.shape, qkv.device, qkv.dtype)
        grads = (
            *split_packed_heads(dqkv, heads, kv_heads),
            *split_packed_heads(dqkv_s, heads, kv_heads),
        )
        _backward(q, k, v, qs, ks, vs, o, os_, lse, do, dos, distance_aware, causal, pl, grads)
        return dqkv, dqkv_s, None, None, None, None


# ----------------------------------------------------------------------------------------------
# public function
# ----------------------------------------------------------------------------------------------
def _sdpa(q_mv, k_mv, v_mv, q_s, k_s, v_s, distance_aware, causal):
    """Build the features with torch and call ``scaled_dot_product_attention``."""
    import torch.nn.functional as F

    qf = attention_features(q_mv, q_s, distance_aware, is_query=True)
    kf = attention_features(k_mv, k_s, distance_aware, is_query=False)
    b, hk, m, cv, _ = v_mv.shape
    v = v_mv.flatten(-2)
    if v_s is not None:
        v = torch.cat([v, v_s], dim=-1)
    h = q_mv.shape[1]
    if hk != h:  # multi-query: a broadcast view, no copy
        kf = kf.expand(-1, h, -1, -1)
        v = v.expand(-1, h, -1, -1)
    out = F.scaled_dot_product_attention(
        qf, kf, v, is_causal=causal, scale=1.0 / math.sqrt(qf.shape[-1])
    )
    out_mv = out[..., : cv * 16].unflatten(-1, (cv, 16))
    out_s = None if v_s is None else out[..., cv * 16 :]
    return out_mv, out_s


def _auto_impl(q, k, v, qs, vs, distance_aware, causal) -> str:
    """The first matching rule of ``AUTO_TABLE`` for these inputs, else "triton"."""
    B, H, Hk, N, M, C, Cv, S, Sv = _dims(q, k, v, qs, vs)
    info = dict(B=B, H=H, Hk=Hk, N=N, M=M, C=C, Cv=Cv, S=S, Sv=Sv, dtype=q.dtype,
                distance_aware=bool(distance_aware), causal=bool(causal))  # fmt: skip
    for pred, impl in AUTO_TABLE:
        if pred(info):
            return impl
    return "triton"


def _validate(q_mv, k_mv, v_mv, q_s, k_s, v_s):
    if (q_s is None) != (k_s is None):
        raise ValueError("q_s and k_s must both be given or both be None")
    for name, t in (("q_mv", q_mv), ("k_mv", k_mv), ("v_mv", v_mv)):
        if t.ndim != 5 or t.shape[-1] != 16:
            raise ValueError(f"{name} must have shape (B, H, N, C, 16), got {tuple(t.shape)}")
    B, H, N, C, _ = q_mv.shape
    _, Hk, M, Ck, _ = k_mv.shape
    if k_mv.shape[0] != B or Ck != C:
        raise ValueError(f"k_mv {tuple(k_mv.shape)} does not match q_mv {tuple(q_mv.shape)}")
    if Hk not in (1, H):
        raise ValueError(f"k_mv must have 1 or {H} heads, got {Hk}")
    if v_mv.shape[:3] != k_mv.shape[:3]:
        raise ValueError(f"v_mv {tuple(v_mv.shape)} does not match k_mv {tuple(k_mv.shape)}")
    if q_s is not None:
        if q_s.shape[:3] != (B, H, N) or k_s.shape[:3] != (B, Hk, M):
            raise ValueError(f"q_s {tuple(q_s.shape)} / k_s {tuple(k_s.shape)} do not match")
        if q_s.shape[-1] != k_s.shape[-1]:
            raise ValueError("q_s and k_s must have the same number of channels")
    if v_s is not None and v_s.shape[:3] != (B, Hk, M):
        raise ValueError(f"v_s {tuple(v_s.shape)} does not match k_mv {tuple(k_mv.shape)}")
    tensors = [t for t in (q_mv, k_mv, v_mv, q_s, k_s, v_s) if t is not None]
    if len({t.dtype for t in tensors}) != 1 or len({t.device for t in tensors}) != 1:
        raise ValueError("all inputs must share one dtype and device")


def geometric_attention(
    q_mv: torch.Tensor,
    k_mv: torch.Tensor,
    v_mv: torch.Tensor,
    q_s: torch.Tensor | None = None,
    k_s: torch.Tensor | None = None,
    v_s: torch.Tensor | None = None,
    distance_aware: bool = False,
    causal: bool = False,
    impl: str = "triton",
):
    """GATr multivector attention (fused Triton flash attention, or features + torch SDPA).

    Same math as ``hpga_fast.pga.layers.geometric_attention``.

    Parameters
    ----------
    q_mv : (B, H, N, C, 16)
    k_mv : (B, Hk, M, C, 16), Hk in {1, H} (Hk = 1: multi-query)
    v_mv : (B, Hk, M, Cv, 16)
    q_s, k_s : (B, H, N, S) and (B, Hk, M, S), or both None
    v_s : (B, Hk, M, Sv) or None
    distance_aware : add −‖q·k₀ − k·q₀‖² per channel to the logits
    causal : key m is visible to query n iff m ≤ n
    impl : "triton" (fused kernel), "sdpa" (torch features + scaled_dot_product_attention) or
        "auto" (first matching rule of ``AUTO_TABLE``, else "triton")

    Returns
    -------
    out_mv : (B, H, N, Cv, 16); out_s : (B, H, N, Sv) or None. Dtype of the inputs (float32,
    bfloat16 or float16; accumulation in float32).
    """
    _validate(q_mv, k_mv, v_mv, q_s, k_s, v_s)
    if impl == "auto":
        impl = _auto_impl(q_mv, k_mv, v_mv, q_s, v_s, distance_aware, causal)
    if impl == "sdpa":
        return _sdpa(q_mv, k_mv, v_mv, q_s, k_s, v_s, distance_aware, causal)
    if impl != "triton":
        raise ValueError(f"impl must be 'triton', 'sdpa' or 'auto', got {impl!r}")
    if q_mv.dtype not in (torch.float32, torch.bfloat16, torch.float16):
        raise TypeError(f"triton geometric_attention supports fp32/bf16/fp16, got {q_mv.dtype}")
    return _GeometricAttentionFn.apply(q_mv, k_mv, v_mv, q_s, k_s, v_s, distance_aware, causal)


def packed_geometric_attention(
    qkv_mv: torch.Tensor,
    qkv_s: torch.Tensor | None,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
    impl: str = "triton",
):
    """:func:`geometric_attention` on packed, token-major projections (no head-transpose copies).

    Same math as ``hpga_fast.pga.layers.packed_geometric_attention``.

    Parameters
    ----------
    qkv_mv : (..., N, (H + 2·Hk)·C, 16)
        Channels ``[q heads | k heads | v heads]``, each head's C channels contiguous.
    qkv_s : (..., N, (H + 2·Hk)·S) or None
        Scalars in the same order.
    num_heads, kv_heads : H and Hk (Hk = 1: multi-query)
    distance_aware, causal, impl : as in :func:`geometric_attention`

    Returns
    -------
    out_mv : (..., N, H·C, 16); out_s : (..., N, H·S) or None
    """
    check_packed_qkv(qkv_mv, qkv_s, num_heads, kv_heads)
    lead, n = qkv_mv.shape[:-3], qkv_mv.shape[-3]
    b = math.prod(lead)
    x = qkv_mv.reshape(b, *qkv_mv.shape[-3:])
    xs = None if qkv_s is None else qkv_s.reshape(b, *qkv_s.shape[-2:])
    if impl in ("auto", "sdpa"):
        q, k, v = split_packed_heads(x, num_heads, kv_heads)
        qs, ks, vs = split_packed_heads(xs, num_heads, kv_heads)
        if impl == "auto":
            impl = _auto_impl(q, k, v, qs, vs, distance_aware, causal)
    if impl == "sdpa":
        o, os_ = _sdpa(q, k, v, qs, ks, vs, distance_aware, causal)
        o = o.transpose(1, 2).flatten(2, 3)
        os_ = None if os_ is None else os_.transpose(1, 2).flatten(2, 3)
    elif impl == "triton":
        if x.dtype not in (torch.float32, torch.bfloat16, torch.float16):
            raise TypeError(f"triton geometric_attention supports fp32/bf16/fp16, got {x.dtype}")
        o, os_ = _PackedAttentionFn.apply(x, xs, num_heads, kv_heads, distance_aware, causal)
    else:
        raise ValueError(f"impl must be 'triton', 'sdpa' or 'auto', got {impl!r}")
    o = o.reshape(*lead, n, *o.shape[-2:])
    return o, (None if os_ is None else os_.reshape(*lead, n, os_.shape[-1]))
