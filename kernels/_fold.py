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

`cached_fold_equi_linear_weight` keeps the folded W across calls within a training step: the cache
entry of a weight tensor is reused while its ``data_ptr`` and ``_version`` (bumped by every
in-place update, e.g. ``optimizer.step()``), dtype, device and grad mode are unchanged. Caveat: a
write that bypasses the version counter (``p.data.copy_(...)``) is not seen; call
`clear_fold_cache` after such writes, or set ``HPGA_FOLD_CACHE=0`` to fold on every call.

Public API
----------
fold_equi_linear_weight(coeffs, bias=None, w_s2mv=None, w_mv2s=None, w_s2s=None, b_s=None,
                        dtype=None) -> Folded(weight (K, N), bias (N,) or None, dims)
cached_fold_equi_linear_weight(...same...) -> Folded
fold_equi_linear_bias(bias, b_s, out_mv, out_s) -> (N,) or None
unfold_equi_linear_grad(dW, dims) -> (d coeffs, d w_s2mv, d w_mv2s, d w_s2s)
clear_fold_cache()
"""

from __future__ import annotations

import collections
import functools
import os
import threading
import weakref
from typing import NamedTuple

import torch

from hpga_fast.pga import tables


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


@functools.lru_cache(maxsize=16)
def _basis(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(tables.equi_linear_basis(), device=device, dtype=dtype)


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


def _fold_dense(coeffs, w_s2mv, w_mv2s, w_s2s, dims: FoldDims, dtype: torch.dtype):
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
# Per-step cache of the folded weight
# ---------------------------------------------------------------------------------------------

_CACHE_SIZE = 256
_cache: collections.OrderedDict = collections.OrderedDict()
_lock = threading.Lock()


def clear_fold_cache() -> None:
    """Drop every cached folded weight (needed after writes that bypass ``_version``)."""
    with _lock:
        _cache.clear()


def _cache_enabled() -> bool:
    return os.environ.get("HPGA_FOLD_CACHE", "1") != "0"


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
) -> Folded:
    """`fold_equi_linear_weight` with the folded weight cached until a weight changes.

    Key: identity, ``data_ptr`` and ``_version`` of each weight, dtype, device and whether the
    result must carry autograd history. The cached entry holds weak references to the weights and
    is only used while they are still the same tensor objects. Only the weight matrix is cached;
    the bias vector is rebuilt (it is tiny). Inference-mode tensors are never cached.
    """
    if w_mv2s is None:
        w_s2s, b_s = None, None
    weights = (coeffs, w_s2mv, w_mv2s, w_s2s)
    dtype = dtype or coeffs.dtype
    if (
        not _cache_enabled()
        or torch.is_inference_mode_enabled()
        or any(t is not None and t.is_inference() for t in weights)
    ):
        return fold_equi_linear_weight(coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, dtype)
    grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in weights)
    key = (tuple(_tensor_key(t) for t in weights), dtype, coeffs.device, grad)
    with _lock:
        hit = _cache.get(key)
        if hit is not None:
            refs, w, dims = hit
            if all((r is None and t is None) or (r is not None and r() is t)
                   for r, t in zip(refs, weights)):
                _cache.move_to_end(key)
                b = fold_equi_linear_bias(bias, b_s, dims.out_mv, dims.out_s, dtype)
                return Folded(w, b, dims)
            del _cache[key]
    folded = fold_equi_linear_weight(coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s, dtype)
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
        _cache[key] = (refs, folded.weight, folded.dims)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return folded
