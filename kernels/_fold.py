"""Folding the equivariant-linear parameters into one dense GEMM weight (shared helper).

The P-GATr equivariant linear map ``y[o] = Σ_{i,a} coeffs[o,i,a] · (B_a x[i])`` (the 9 basis maps
``B = equi_linear_basis()``, shape (9, 16, 16) as [a, out, in]) is a plain matrix product once the
basis is folded into the coefficients. With the optional scalar channels of
``hpga_fast.pga.layers.equi_linear_mixed`` it is still ONE matrix product:

    [x_flat | s] @ W + b  =  [y_flat | s_out]

    x_flat : (M, 16·in)     x.reshape(M, in·16), column ``16·i + n``
    s      : (M, in_s)
    W      : (16·in + in_s, 16·out + out_s)
    y_flat : (M, 16·out)    column ``16·o + m``;   s_out : (M, out_s)

Blocks of W (rows × columns):

    W[16i+n, 16o+m]     = Σ_a coeffs[o, i, a] · basis[a, m, n]      mv → mv
    W[16·in + j, 16o]   = w_s2mv[o, j]                              s → mv[0]
    W[16i, 16·out + t]  = w_mv2s[t, i]                              mv[0] → s
    W[16·in + j, 16·out + t] = w_s2s[t, j]                          s → s
    b[16o] = bias[o];   b[16·out + t] = b_s[t];   zero elsewhere

The fold is a ``torch.autograd.Function`` whose backward is the un-fold
(``d coeffs[o,i,a] = Σ_{m,n} basis[a,m,n] · dW[16i+n, 16o+m]``, the scalar blocks read back
from their rows/columns). It saves no tensors, so one folded W can feed many forward calls and
several backward passes (e.g. gradient accumulation without an optimizer step in between).

`cached_fold_equi_linear_weight` reuses a folded W only inside a `fold_cache()` scope (e.g. the
denoising loop of a sampler, where the same weights serve many calls); outside one it folds on
every call. Inside, an entry is reused while the weight tensor's identity, ``data_ptr``,
``_version``, dtype, device and grad mode are unchanged, and the outermost scope's exit drops
every entry. The cache is scoped, not global, because weights can change without a version bump:
fused optimizers (``torch.optim.AdamW(fused=True)``, the trainer's CUDA default) and
``p.data.copy_()`` write in place without bumping ``_version`` — a global cache served the
initial weights to every training step of a GPU run that way. Inside a scope, do not update the
weights (or call `clear_fold_cache` after doing so).

On CUDA tensors the fold is one Triton launch (`_fold_kernel`: every W element has at most one
source, found through the (16, 16) map-index table derived from the basis); on CPU it is the torch
einsum. `FOLD_IMPL` overrides that (``"triton"`` also runs under the interpreter: the tests and
``scripts/launch_census.py`` take the CUDA code path that way).

Public API
----------
fold_equi_linear_weight(coeffs, bias=None, w_s2mv=None, w_mv2s=None, w_s2s=None, b_s=None,
                        dtype=None) -> Folded(weight (K, N), bias (N,) or None, dims)
cached_fold_equi_linear_weight(...same..., differentiable=True, with_t=False) -> Folded
    (with_t: also Wᵀ stored (N, K), ``Folded.weight_t``, from the same launch)
unfold_partials(part (SPLIT, K+1, N), dims) -> all six parameter gradients in one launch
fold_equi_linear_bias(bias, b_s, out_mv, out_s) -> (N,) or None
unfold_equi_linear_grad(dW, dims) -> (d coeffs, d w_s2mv, d w_mv2s, d w_s2s)
fold_cache() -> context manager: reuse folded weights inside it
clear_fold_cache()
"""

from __future__ import annotations

import collections
import contextlib
import functools
import threading
import weakref
from typing import NamedTuple

import numpy as np
import torch
import triton
import triton.language as tl

from hpga_fast.pga import tables

from ._common import cdiv, next_pow2, num_sms
from ._launch import launch

# "auto": the Triton fold on CUDA tensors, torch on the CPU; "torch" / "triton" force one
FOLD_IMPL = "auto"


class FoldDims(NamedTuple):
    """Channel counts of a folded weight: K = 16·in_mv + in_s rows, N = 16·out_mv + out_s cols."""

    in_mv: int
    in_s: int
    out_mv: int
    out_s: int

    @property
    def k(self) -> int:
        return 16 * self.in_mv + self.in_s

    @property
    def n(self) -> int:
        return 16 * self.out_mv + self.out_s


class Folded(NamedTuple):
    """A folded equivariant-linear weight: ``[x_flat | s] @ weight + bias``."""

    weight: torch.Tensor  # (K, N)
    bias: torch.Tensor | None  # (N,) or None
    dims: FoldDims
    # Wᵀ stored (N, K) row-major, when asked for (``with_t``): a TF32 GEMM reading W as its B
    # operand wants the reduction dimension contiguous, which W (K, N) gives only to x @ Wᵀ
    weight_t: torch.Tensor | None = None


@functools.lru_cache(maxsize=16)
def _basis(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(tables.equi_linear_basis(), device=device, dtype=dtype)


# ---------------------------------------------------------------------------------------------
# Triton fold / un-fold (one launch each; the torch versions below are the CPU path)
# ---------------------------------------------------------------------------------------------

_UNFOLD_L = 6  # the largest basis map (grade-2 projection) has 6 non-zero entries


@functools.lru_cache(maxsize=1)
def _sparse_basis():
    """Derived from the basis: every (m, n) has at most one map a with basis[a, m, n] != 0.

    Returns (aidx (16, 16) int32, -1 where no map; aval (16, 16); tab_m, tab_n, tab_v (9, L):
    the (m, n, value) entries of each map, zero-padded)."""
    b = tables.equi_linear_basis()
    nz = b != 0
    if nz.sum(0).max() > 1 or nz.sum((1, 2)).max() > _UNFOLD_L:
        raise AssertionError("equi_linear_basis is not in the expected sparse form")
    aidx = np.where(nz.any(0), nz.argmax(0), -1).astype(np.int32)
    aval = b.sum(0)
    tab = np.zeros((3, 9, _UNFOLD_L))
    for a in range(9):
        ms, ns = np.nonzero(nz[a])
        tab[0, a, : len(ms)] = ms
        tab[1, a, : len(ms)] = ns
        tab[2, a, : len(ms)] = b[a, ms, ns]
    return aidx, aval, tab[0].astype(np.int32), tab[1].astype(np.int32), tab[2]


@functools.lru_cache(maxsize=16)
def _sparse_tables(device: torch.device):
    aidx, aval, tm, tn, tv = _sparse_basis()
    f = dict(device=device)
    return (torch.as_tensor(aidx, **f), torch.as_tensor(aval, dtype=torch.float32, **f),
            torch.as_tensor(tm, **f), torch.as_tensor(tn, **f),
            torch.as_tensor(tv, dtype=torch.float32, **f))


@triton.jit
def _fold_kernel(
    c_ptr, s2mv_ptr, mv2s_ptr, s2s_ptr, aidx_ptr, aval_ptr, w_ptr, wt_ptr,
    K1, K, N1, N,
    sc_o, sc_i, sc_a, s1_o, s1_j, s2_t, s2_i, s3_t, s3_j,
    HAS_S2MV: tl.constexpr, HAS_MV2S: tl.constexpr, HAS_S2S: tl.constexpr,
    WITH_T: tl.constexpr, BLOCK_K: tl.constexpr, BLOCK_N: tl.constexpr,
):
    """W tile (BLOCK_K, BLOCK_N) from the weights: each element has at most one source. With
    WITH_T the tile is also stored transposed into Wᵀ (N, K) row-major."""
    rk = tl.program_id(0) * BLOCK_K + tl.arange(0, BLOCK_K)
    rn = tl.program_id(1) * BLOCK_N + tl.arange(0, BLOCK_N)
    kk = rk[:, None]
    nn = rn[None, :]
    i = kk // 16
    n = kk % 16
    o = nn // 16
    m = nn % 16
    mv = (kk < K1) & (nn < N1)
    a = tl.load(aidx_ptr + m * 16 + n, mask=mv, other=-1)
    v = tl.load(aval_ptr + m * 16 + n, mask=mv, other=0.0)
    ok = mv & (a >= 0)
    c = tl.load(c_ptr + o * sc_o + i * sc_i + a * sc_a, mask=ok, other=0.0)
    val = c.to(tl.float32) * v
    if HAS_S2MV:
        msk = (kk >= K1) & (kk < K) & (nn < N1) & (m == 0)
        val += tl.load(s2mv_ptr + o * s1_o + (kk - K1) * s1_j, mask=msk, other=0.0).to(tl.float32)
    if HAS_MV2S:
        msk = (kk < K1) & (n == 0) & (nn >= N1) & (nn < N)
        val += tl.load(mv2s_ptr + (nn - N1) * s2_t + i * s2_i, mask=msk, other=0.0).to(tl.float32)
    if HAS_S2S:
        msk = (kk >= K1) & (kk < K) & (nn >= N1) & (nn < N)
        val += tl.load(s2s_ptr + (nn - N1) * s3_t + (kk - K1) * s3_j, mask=msk,
                       other=0.0).to(tl.float32)
    inside = (kk < K) & (nn < N)
    tl.store(w_ptr + kk.to(tl.int64) * N + nn, val.to(w_ptr.dtype.element_ty), mask=inside)
    if WITH_T:
        tl.store(wt_ptr + nn.to(tl.int64) * K + kk, val.to(wt_ptr.dtype.element_ty), mask=inside)


@triton.jit
def _unfold_kernel(
    part_ptr, out_ptr, tab_m_ptr, tab_n_ptr, tab_v_ptr,
    SPLIT, split_stride, N, K1, N1, KROW, IN_MV, IN_S_D, IN_MV_D,
    E0, E1, E2, E3, E4, E5,
    L: tl.constexpr, BLOCK: tl.constexpr, SPLIT_BLOCK: tl.constexpr,
):
    """Flat output [dcoeffs | dw_s2mv | dw_mv2s | dw_s2s | dbias | db_s] from the per-split
    partials ``part (SPLIT, K+1, N)`` (row K = column sums): each output element is a weighted
    sum of at most L entries of Σ_split part. SPLIT_BLOCK splits are loaded as one 2-D tile, so
    their gathers are in flight together instead of one after the other."""
    e = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    live = e < E5
    # region 0: coeffs[o, i, a]
    in0 = e < E0
    o0 = e // (IN_MV_D * 9)
    i0 = (e // 9) % IN_MV_D
    a0 = e % 9
    # regions 1..5: the scalar weights and biases, one source each
    in1 = (e >= E0) & (e < E1)
    in2 = (e >= E1) & (e < E2)
    in3 = (e >= E2) & (e < E3)
    in4 = (e >= E3) & (e < E4)
    in5 = (e >= E4) & live
    r1 = e - E0
    r2 = e - E1
    r3 = e - E2
    r4 = e - E3
    r5 = e - E4
    acc = tl.zeros((BLOCK,), dtype=tl.float32)
    for l in tl.static_range(L):
        tm = tl.load(tab_m_ptr + a0 * L + l, mask=in0, other=0)
        tn = tl.load(tab_n_ptr + a0 * L + l, mask=in0, other=0)
        v = tl.load(tab_v_ptr + a0 * L + l, mask=in0, other=0.0)
        row = 16 * i0 + tn
        col = 16 * o0 + tm
        if l == 0:
            # w_s2mv[o, j] = W[K1 + j, 16 o]
            row = tl.where(in1, K1 + r1 % IN_S_D, row)
            col = tl.where(in1, 16 * (r1 // IN_S_D), col)
            # w_mv2s[t, i] = W[16 i, N1 + t]
            row = tl.where(in2, 16 * (r2 % IN_MV_D), row)
            col = tl.where(in2, N1 + r2 // IN_MV_D, col)
            # w_s2s[t, j] = W[K1 + j, N1 + t]
            row = tl.where(in3, K1 + r3 % IN_S_D, row)
            col = tl.where(in3, N1 + r3 // IN_S_D, col)
            # bias[o] = colsum[16 o];  b_s[t] = colsum[N1 + t]
            row = tl.where(in4 | in5, KROW, row)
            col = tl.where(in4, 16 * r4, col)
            col = tl.where(in5, N1 + r5, col)
            v = tl.where(in0, v, 1.0)
        ok = live & (v != 0.0)
        ptrs = part_ptr + row.to(tl.int64) * N + col
        sp = tl.arange(0, SPLIT_BLOCK)
        tot = tl.zeros((SPLIT_BLOCK, BLOCK), dtype=tl.float32)
        for sp0 in range(0, SPLIT, SPLIT_BLOCK):
            spl = sp0 + sp
            tot += tl.load(
                ptrs[None, :] + spl.to(tl.int64)[:, None] * split_stride,
                mask=(spl < SPLIT)[:, None] & ok[None, :], other=0.0,
            )
        acc += v * tl.sum(tot, axis=0)
    tl.store(out_ptr + e, acc, mask=live)


def _use_triton(t: torch.Tensor) -> bool:
    impl = FOLD_IMPL
    if impl not in ("auto", "torch", "triton"):
        raise ValueError(f"FOLD_IMPL must be auto|torch|triton, got {impl!r}")
    if t.dtype == torch.float64:
        return False
    return impl == "triton" or (impl == "auto" and t.is_cuda)


def _fold_triton(coeffs, w_s2mv, w_mv2s, w_s2s, dims: FoldDims, dtype: torch.dtype,
                 with_t: bool = False):
    """W (K, N), and with ``with_t`` also Wᵀ stored (N, K) row-major (returned as a pair)."""
    aidx, aval, *_ = _sparse_tables(coeffs.device)
    k, n = dims.k, dims.n
    w = torch.empty((k, n), device=coeffs.device, dtype=dtype)
    wt = torch.empty((n, k), device=coeffs.device, dtype=dtype) if with_t else None
    if k == 0 or n == 0:
        return (w, wt) if with_t else w
    dummy = coeffs
    s1 = w_s2mv if w_s2mv is not None else dummy
    s2 = w_mv2s if w_mv2s is not None else dummy
    s3 = w_s2s if w_s2s is not None else dummy
    st = lambda t: (t.stride(0), t.stride(1))  # noqa: E731
    bk, bn = 32, 64
    launch(_fold_kernel, (cdiv(k, bk), cdiv(n, bn)),
        coeffs, s1, s2, s3, aidx, aval, w, wt if with_t else w,
        16 * dims.in_mv, k, 16 * dims.out_mv, n,
        coeffs.stride(0), coeffs.stride(1), coeffs.stride(2), *st(s1), *st(s2), *st(s3),
        HAS_S2MV=w_s2mv is not None, HAS_MV2S=w_mv2s is not None, HAS_S2S=w_s2s is not None,
        WITH_T=with_t, BLOCK_K=bk, BLOCK_N=bn, num_warps=4,
    )
    return (w, wt) if with_t else w


def unfold_partials(part: torch.Tensor, dims: FoldDims):
    """All weight and bias gradients from per-split partials, in one launch.

    Parameters
    ----------
    part : (SPLIT, K + 1, N) float32, contiguous in its last two dims; ``Σ_split part[:, :K]`` is
        dW and ``Σ_split part[:, K]`` the column sums of the output gradient.
    dims : FoldDims of the folded weight

    Returns
    -------
    (d coeffs (out, in, 9), d w_s2mv (out, in_s), d w_mv2s (out_s, in), d w_s2s (out_s, in_s),
    d bias (out,), d b_s (out_s,)) float32 contiguous views of one buffer; blocks of size 0 when
    the channel count is 0.
    """
    _, _, tm, tn, tv = _sparse_tables(part.device)
    o, i, si = dims.out_mv, dims.in_mv, dims.in_s
    bounds = grad_bounds(dims)
    out = torch.empty(bounds[-1], device=part.device, dtype=torch.float32)
    if bounds[-1]:
        split = part.shape[0]
        # A few thousand outputs at hPGA-DP sizes: blocks small enough for ~2 programs per SM
        # (256-wide blocks gave 12 programs, each reducing its splits one load at a time).
        per_prog = cdiv(bounds[-1], 2 * num_sms(part.device))
        block = min(256, max(32, next_pow2(per_prog)))
        split_block = min(next_pow2(split), max(1, 2048 // block))
        launch(_unfold_kernel, (cdiv(bounds[-1], block),),
            part, out, tm, tn, tv,
            split, part.stride(0), dims.n, 16 * i, 16 * o, dims.k, i, max(si, 1),
            max(i, 1), *bounds,
            L=_UNFOLD_L, BLOCK=block, SPLIT_BLOCK=split_block, num_warps=4,
        )
    return grad_views(out, dims)


# (both run in every backward of every layer: cached per shape, the eager step is host-bound)
@functools.lru_cache(maxsize=256)
def _grad_shapes(dims: FoldDims) -> tuple[tuple[int, ...], ...]:
    o, i, si, so = dims.out_mv, dims.in_mv, dims.in_s, dims.out_s
    return ((o, i, 9), (o, si), (so, i), (so, si), (o,), (so,))


@functools.lru_cache(maxsize=256)
def grad_bounds(dims: FoldDims) -> tuple[int, ...]:
    """Ends of the six gradient blocks in the flat layout
    ``[d coeffs | d w_s2mv | d w_mv2s | d w_s2s | d bias | d b_s]``."""
    return tuple(np.cumsum([int(np.prod(s)) for s in _grad_shapes(dims)]).tolist())


def upstream_grads(gy, gso, like: torch.Tensor, y_shape: tuple[int, ...], out_s: int):
    """The incoming gradients of an equi-linear GEMM's (y, s_out) in ``like.dtype``: an
    undefined gy becomes a stride-0 zero view (no memory), an unused gso None."""
    if gy is None:
        gy = like.new_zeros(()).expand(*y_shape)
    gy = gy.to(like.dtype)
    gso = None if gso is None or out_s == 0 else gso.to(like.dtype)
    return gy, gso


def weight_dtypes(*weights: torch.Tensor | None) -> tuple[torch.dtype | None, ...]:
    """Each weight's dtype (None for an absent weight), for `cast_weight_grads`."""
    return tuple(None if w is None else w.dtype for w in weights)


def cast_weight_grads(grads, dtypes, needs) -> list[torch.Tensor | None]:
    """Each weight gradient in its weight's dtype; None where the weight is absent (dtype None),
    not wanted, or has no gradient."""
    return [
        g.to(dt) if (g is not None and dt is not None and nd) else None
        for g, dt, nd in zip(grads, dtypes, needs)
    ]


def grad_views(flat: torch.Tensor, dims: FoldDims) -> tuple[torch.Tensor, ...]:
    """The six parameter gradients as views of ``flat`` (laid out as in `grad_bounds`)."""
    views, start = [], 0
    for end, shape in zip(grad_bounds(dims), _grad_shapes(dims)):
        views.append(flat[start:end].view(shape))
        start = end
    return tuple(views)


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    # Fold in float32 (float64 stays float64 so that the reference-grade tests stay exact).
    return torch.float64 if dtype == torch.float64 else torch.float32


def fold_dims(
    coeffs: torch.Tensor,
    w_s2mv: torch.Tensor | None = None,
    w_mv2s: torch.Tensor | None = None,
    w_s2s: torch.Tensor | None = None,
) -> FoldDims:
    """Validate the weight shapes and return the channel counts of the folded matrix."""
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9:
        raise ValueError(f"coeffs must have shape (out, in, 9), got {tuple(coeffs.shape)}")
    out_mv, in_mv = coeffs.shape[:2]
    in_s = 0
    for name, w in (("w_s2mv", w_s2mv), ("w_s2s", w_s2s)):
        if w is not None:
            if w.ndim != 2 or (in_s and w.shape[1] != in_s):
                raise ValueError(f"{name} has inconsistent shape {tuple(w.shape)}")
            in_s = w.shape[1]
    if w_s2mv is not None and w_s2mv.shape[0] != out_mv:
        raise ValueError(f"w_s2mv must have shape ({out_mv}, in_s), got {tuple(w_s2mv.shape)}")
    out_s = 0
    if w_mv2s is not None:
        if w_mv2s.ndim != 2 or w_mv2s.shape[1] != in_mv:
            raise ValueError(f"w_mv2s must have shape (out_s, {in_mv}), got {tuple(w_mv2s.shape)}")
        out_s = w_mv2s.shape[0]
    if w_s2s is not None and (w_mv2s is None or w_s2s.shape[0] != out_s):
        raise ValueError("w_s2s needs w_mv2s and must have shape (out_s, in_s)")
    return FoldDims(in_mv, in_s, out_mv, out_s)


def _fold_dense(coeffs, w_s2mv, w_mv2s, w_s2s, dims: FoldDims, dtype: torch.dtype,
                with_t: bool = False):
    """W (K, N); with ``with_t`` the pair (W, Wᵀ stored (N, K) row-major)."""
    if _use_triton(coeffs):
        return _fold_triton(coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype, with_t)
    if with_t:
        w = _fold_dense(coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype)
        return w, w.T.contiguous()
    acc = _acc_dtype(coeffs.dtype)
    basis = _basis(coeffs.device, acc)
    k1, n1 = 16 * dims.in_mv, 16 * dims.out_mv
    w = torch.zeros(dims.k, dims.n, device=coeffs.device, dtype=acc)
    # W[16i+n, 16o+m] = Σ_a coeffs[o,i,a] basis[a,m,n]
    w[:k1, :n1] = torch.einsum("oia,amn->inom", coeffs.to(acc), basis).reshape(k1, n1)
    if w_s2mv is not None:
        w[k1:, 0:n1:16] = w_s2mv.to(acc).T
    if w_mv2s is not None:
        w[0:k1:16, n1:] = w_mv2s.to(acc).T
    if w_s2s is not None:
        w[k1:, n1:] = w_s2s.to(acc).T
    return w.to(dtype)


def unfold_equi_linear_grad(dw: torch.Tensor, dims: FoldDims, need=(True, True, True, True)):
    """Adjoint of the fold: gradients of (coeffs, w_s2mv, w_mv2s, w_s2s) from ``dW (K, N)``.

    Entries for weights that are absent (or not in ``need``) are None.
    """
    acc = _acc_dtype(dw.dtype)
    dw = dw.to(acc)
    basis = _basis(dw.device, acc)
    k1, n1 = 16 * dims.in_mv, 16 * dims.out_mv
    dc = ds2mv = dmv2s = ds2s = None
    if need[0]:
        blk = dw[:k1, :n1].reshape(dims.in_mv, 16, dims.out_mv, 16)
        dc = torch.einsum("inom,amn->oia", blk, basis)
    if need[1] and dims.in_s:
        ds2mv = dw[k1:, 0:n1:16].T
    if need[2] and dims.out_s:
        dmv2s = dw[0:k1:16, n1:].T
    if need[3] and dims.in_s and dims.out_s:
        ds2s = dw[k1:, n1:].T
    return dc, ds2mv, dmv2s, ds2s


class _FoldFunction(torch.autograd.Function):
    """Differentiable fold; backward = un-fold. Saves no tensors (re-entrant backward is fine)."""

    @staticmethod
    def forward(ctx, coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype):
        ctx.dims = dims
        ctx.dtypes = tuple(None if t is None else t.dtype for t in (coeffs, w_s2mv, w_mv2s, w_s2s))
        return _fold_dense(coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype)

    @staticmethod
    def backward(ctx, dw):
        need = ctx.needs_input_grad[:4]
        grads = unfold_equi_linear_grad(dw, ctx.dims, need)
        grads = [
            None if (g is None or dt is None) else g.to(dt)
            for g, dt in zip(grads, ctx.dtypes)
        ]
        return (*grads, None, None)


def fold_equi_linear_bias(
    bias: torch.Tensor | None, b_s: torch.Tensor | None, out_mv: int, out_s: int,
    dtype: torch.dtype | None = None,
) -> torch.Tensor | None:
    """The folded bias ``(16·out_mv + out_s,)``: bias on component 0 of each channel, then b_s.

    Differentiable through plain torch ops (cat/pad save no tensors). None when both are None.
    """
    if bias is None and b_s is None:
        return None
    ref = bias if bias is not None else b_s
    dtype = dtype or ref.dtype
    parts = []
    if bias is not None:
        parts.append(torch.nn.functional.pad(bias.to(dtype)[:, None], (0, 15)).reshape(-1))
    else:
        parts.append(ref.new_zeros(16 * out_mv, dtype=dtype))
    if out_s:
        parts.append(b_s.to(dtype) if b_s is not None else ref.new_zeros(out_s, dtype=dtype))
    return torch.cat(parts)


def fold_equi_linear_weight(
    coeffs: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
    w_mv2s: torch.Tensor | None = None,
    w_s2s: torch.Tensor | None = None,
    b_s: torch.Tensor | None = None,
    dtype: torch.dtype | None = None,
) -> Folded:
    """Fold the equivariant-linear parameters into one GEMM weight (not cached).

    Parameters
    ----------
    coeffs : (out, in, 9)
    bias : (out,) or None
    w_s2mv : (out, in_s) or None — pass None when there is no scalar input
    w_mv2s : (out_s, in) or None — None means no scalar output (then w_s2s, b_s are ignored)
    w_s2s : (out_s, in_s) or None
    b_s : (out_s,) or None
    dtype : dtype of the folded weight (default coeffs.dtype); the fold runs in float32

    Returns
    -------
    Folded(weight (16·in + in_s, 16·out + out_s), bias (16·out + out_s,) or None, dims)
    such that ``[x.reshape(M, 16·in) | s] @ weight + bias = [y.reshape(M, 16·out) | s_out]``.
    Both are differentiable with respect to all parameters.
    """
    if w_mv2s is None:
        w_s2s, b_s = None, None
    dims = fold_dims(coeffs, w_s2mv, w_mv2s, w_s2s)
    dtype = dtype or coeffs.dtype
    w = _FoldFunction.apply(coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype)
    b = fold_equi_linear_bias(bias, b_s, dims.out_mv, dims.out_s, dtype)
    return Folded(w, b, dims)


# ---------------------------------------------------------------------------------------------
# Scoped cache of the folded weight
# ---------------------------------------------------------------------------------------------

_CACHE_SIZE = 256
_cache: collections.OrderedDict = collections.OrderedDict()
_lock = threading.Lock()


def clear_fold_cache() -> None:
    """Drop every cached folded weight (needed after writes that bypass ``_version``)."""
    with _lock:
        _cache.clear()


_scope = threading.local()


@contextlib.contextmanager
def fold_cache():
    """Scope inside which folded equi-linear weights are reused across calls (see module doc).

    The weights must not change inside the scope except by ops that bump ``_version``. Scopes
    nest; leaving the outermost one (of this thread) clears the cache.
    """
    depth = getattr(_scope, "depth", 0)
    _scope.depth = depth + 1
    try:
        yield
    finally:
        _scope.depth = depth
        if depth == 0:
            clear_fold_cache()


def _cache_enabled() -> bool:
    return getattr(_scope, "depth", 0) > 0


def _tensor_key(t: torch.Tensor | None):
    if t is None:
        return None
    return (id(t), t.data_ptr(), t._version, tuple(t.shape), t.dtype)


def cached_fold_equi_linear_weight(
    coeffs: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
    w_mv2s: torch.Tensor | None = None,
    w_s2s: torch.Tensor | None = None,
    b_s: torch.Tensor | None = None,
    dtype: torch.dtype | None = None,
    differentiable: bool = True,
    with_t: bool = False,
) -> Folded:
    """`fold_equi_linear_weight` with the folded weight cached until a weight changes.

    Key: identity, ``data_ptr`` and ``_version`` of each weight, dtype, device and whether the
    result must carry autograd history. The cached entry holds weak references to the weights and
    is only used while they are still the same tensor objects. Only the weight matrix is cached;
    the bias vector is rebuilt (it is tiny). Inference-mode tensors are never cached.

    With ``differentiable=False`` the weight is returned without autograd history (and the bias
    is None): for kernels whose backward returns the parameter gradients themselves (through
    `unfold_partials`), so that the cache keeps no autograd graph alive. ``with_t`` (only with
    ``differentiable=False``) also returns Wᵀ stored (N, K), written by the same fold launch.
    """
    if with_t and differentiable:
        raise ValueError("with_t=True needs differentiable=False")
    if w_mv2s is None:
        w_s2s, b_s = None, None
    weights = (coeffs, w_s2mv, w_mv2s, w_s2s)
    dtype = dtype or coeffs.dtype

    def fresh():
        if differentiable:
            return fold_equi_linear_weight(coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, dtype)
        dims = fold_dims(coeffs, w_s2mv, w_mv2s, w_s2s)
        with torch.no_grad():
            w = _fold_dense(coeffs, w_s2mv, w_mv2s, w_s2s, dims, dtype, with_t)
        return Folded(w[0], None, dims, w[1]) if with_t else Folded(w, None, dims)

    if (
        not _cache_enabled()
        or torch.is_inference_mode_enabled()
        or any(t is not None and t.is_inference() for t in weights)
    ):
        return fresh()
    grad = differentiable and torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in weights
    )
    key = (tuple(_tensor_key(t) for t in weights), dtype, coeffs.device, grad, differentiable,
           with_t)
    with _lock:
        hit = _cache.get(key)
        if hit is not None:
            refs, w, wt, dims = hit
            if all((r is None and t is None) or (r is not None and r() is t)
                   for r, t in zip(refs, weights)):
                _cache.move_to_end(key)
                b = None
                if differentiable:
                    b = fold_equi_linear_bias(bias, b_s, dims.out_mv, dims.out_s, dtype)
                return Folded(w, b, dims, wt)
            del _cache[key]
    folded = fresh()
    refs = tuple(None if t is None else weakref.ref(t) for t in weights)
    with _lock:
        # One live entry per coeffs tensor: a new version replaces the old one at once, so a
        # long run holds one folded matrix per layer, not one per step.
        stale = [
            k for k in _cache
            if k[0][0][0] == id(coeffs) and k[1:] == key[1:] and k != key
        ]
        for k in stale:
            del _cache[k]
        _cache[key] = (refs, folded.weight, folded.weight_t, folded.dims)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return folded
