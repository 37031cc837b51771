"""Equivariant linear map (with scalar channels) as ONE tensor-core GEMM on the folded weight.

``[x_flat | s] @ W + b = [y_flat | s_out]`` with W the folded matrix of `kernels._fold` (see its
docstring for the block layout): the multivector map, s→mv[0], mv[0]→s and s→s are rows/columns of
the same matrix, the biases are added in the epilogue. The kernel reads x and s from their own
buffers (two K segments, no concatenation copy) and writes y and s_out to their own buffers (two
N segments, masked stores), so no cat/split copies are made around the GEMM.

Backward: ``[gx | gs] = [gy | gso] @ Wᵀ`` (the same kernel, with W read transposed through its
strides), ``dW = [x | s]ᵀ @ [gy | gso]`` split over row chunks into per-chunk partial (K, N) tiles
that are then summed (no atomics; the bias gradients are the column sums of the same tiles, taken
in the same pass), and finally the un-fold of dW back to coeffs / w_s2mv / w_mv2s / w_s2s (the
fold's autograd backward).

Operand layouts for TF32 tensor cores, which read both GEMM operands contiguous along the
reduction:

- the forward reads the fold's Wᵀ copy (N, K), written by the same fold launch; the input
  gradient reads W (K, N) itself. Read as folded, W reached the forward through 4-byte
  transposing copies; on an H100 the copy took the captured PGATr step from 3.860 to 3.606 ms
  (profiling/README.md, H100, 2026-12-15).
- the forward and input-gradient GEMMs also store their A operands transposed (``[x | s]ᵀ``,
  ``[gy | gso]ᵀ``, rows padded to 16), saved in place of x and s, so that the weight gradient
  reads both operands contiguous along its reduction (the rows). Every column block of the GEMM
  copies its share of the columns, in a loop of its own before the GEMM's
  (`_copy_a_transposed`). Same call on an H200 (2026-12-17), against row-major operands:
  captured hPGA-U training step 11.32 → 9.65 ms (9.88 ms when the first column block copied it
  all), captured PGATr fwd+bwd 2.525 → 2.044 ms (timed with the first column block copying),
  PGATr peak memory 355 → 389 MB. Stored from inside the GEMM's loop the A tiles left the
  pipelined shared-memory buffers: 2.261 ms for that PGATr step.

Bytes-moved floor (fp32, weights negligible): forward reads x, s and writes y, s_out:
``4·M·(K + N)`` bytes; hPGA shape 4096 rows × (16·16+32 → 16·16+32) ≈ 9.4 MB; large shape
65536 rows × (16·64 → 16·64) ≈ 537 MB. Backward reads x, s, gy, gso twice (grad-input and weight
grad) and writes gx, gs: ``≈ 4·M·(2K + 2N + K)`` bytes.

Two implementations, selectable per call (``impl=``): ``"triton"`` (the kernels of
``_equi_linear_gemm.py``, with their tile configs) and ``"torch"`` (``torch.addmm`` on the same
cached folded weight); ``"auto"`` (the default) picks by multiply-adds per call
(`_AUTO_TORCH_MACS`). The fold is in ``_fold.py``.
"""

from __future__ import annotations

import math

import torch
import triton

from hpga_fast.pga.layers import check_residual

from ._common import bucket, cdiv, check_transposed_out, dot_f32, empty, num_sms, tune_bench
from ._config import AUTOTUNE, INTERPRET
from ._equi_linear_gemm import (
    _MM_CONFIGS,
    _MM_CONFIGS_INTERPRET,
    _WG_CONFIGS,
    _WG_CONFIGS_INTERPRET,
    _WG_ROW_ALIGN,
    _copy_a_transposed,  # noqa: F401  (geometric_bilinear imports it from here)
    _mm_kernel,
    _wgrad_kernel,
)
from ._fold import (
    cached_fold_equi_linear_weight,
    cast_weight_grads,
    fold_dims,
    fold_equi_linear_bias,
    unfold_partials,
    upstream_grads,
    weight_dtypes,
)
from ._launch import launch

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

_IMPLS = ("triton", "torch")
_PRECISIONS = ("ieee", "tf32", "tf32x3")


# ---------------------------------------------------------------------------------------------
# Autotuned forms, and the shape rule that replaces the autotuner under HPGA_AUTOTUNE=0
# ---------------------------------------------------------------------------------------------

_mm_tuned = triton.autotune(
    configs=_MM_CONFIGS_INTERPRET if INTERPRET else _MM_CONFIGS,
    # Bucketed row count: a new batch size (e.g. the masked decoder rows of hPGA-DP, which vary
    # every step) reuses the tuned config instead of re-running the autotuner.
    key=["M_BUCKET", "N1", "N2", "K1", "K2"],
    do_bench=tune_bench,
)(_mm_kernel)
_wgrad_tuned = triton.autotune(
    configs=_WG_CONFIGS_INTERPRET if INTERPRET else _WG_CONFIGS,
    key=["K1", "K2", "N1", "N2", "M_BUCKET"],
    do_bench=tune_bench,
)(_wgrad_kernel)

# Programs per SM the shape rule asks for: with K of a few hundred a program's work is short,
# so more than one wave is needed to hide its load latency.
_RULE_WAVES = 2


def rule_config(configs, programs, tile, sms: int):
    """The config with the largest output tile that still launches ``_RULE_WAVES`` programs per
    SM (the earlier one in ``configs`` on ties); if none does, the one with the most programs.

    ``programs(cfg)`` gives the grid size of a config, ``tile(cfg)`` its output-tile elements.
    This is what ``HPGA_AUTOTUNE=0`` runs instead of each kernel's first config: the first
    (largest) tile left most SMs idle at hPGA-DP sizes (a 4096-row x 288-column GEMM is 96
    programs of 128 x 128 on 132 SMs).
    """
    full = [c for c in configs if programs(c) >= _RULE_WAVES * sms]
    if full:
        return max(full, key=lambda c: (tile(c), -configs.index(c)))
    return max(configs, key=lambda c: (programs(c), -configs.index(c)))


def _mm_tile(c):
    return c.kwargs["BLOCK_M"] * c.kwargs["BLOCK_N"]


def _wgrad_tile(c):
    return c.kwargs["BLOCK_K"] * c.kwargs["BLOCK_N"]


# (configs id, grid sizes of the launch, SMs) -> rule config: eager launches at hPGA-DP sizes are
# host-bound, so the rule runs once per shape, not per call
_RULE_CACHE: dict = {}


def _launch(tuned, raw, configs, tile, grid, device, args, kwargs, shape_key):
    """Run ``tuned`` (the autotuner), or under HPGA_AUTOTUNE=0 ``raw`` with `rule_config` (the
    interpreter keeps its one small config); ``shape_key`` fixes the grid of every config."""
    if AUTOTUNE or INTERPRET:
        launch(tuned, grid, *args, **kwargs)
        return
    sms = num_sms(device)
    key = (id(configs), shape_key, sms)
    cfg = _RULE_CACHE.get(key)
    if cfg is None:
        cfg = rule_config(configs, lambda c: math.prod(grid(c.kwargs)), tile, sms)
        _RULE_CACHE[key] = cfg
    launch(raw, grid(cfg.kwargs),
        *args, **kwargs, **cfg.kwargs, num_warps=cfg.num_warps, num_stages=cfg.num_stages
    )


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _launch_mm(a1, a2, b, n1, n2, k1, k2, b_row_col_strides, bias1=None, bias2=None,
               bias1_every=16, precision="ieee", out1=None, out2=None, res1=None, res2=None,
               at_out=None):
    """``[out1 | out2] = [a1 | a2] @ B (+ biases) (+ [res1 | res2])`` with B given as (ptr
    tensor, strides); res1 (m, n1) / res2 (m, n2) any 2-D strides. ``at_out`` ((k1 + k2', m)
    with unit column stride, k2' = k2 if a2 is given else 0) receives ``[a1 | a2]ᵀ``."""
    m = a1.shape[0]
    dtype = a1.dtype
    if out1 is None:
        out1 = empty((m, n1), a1.device, dtype)
    has_c2 = n2 > 0
    if has_c2 and out2 is None:
        out2 = empty((m, n2), a1.device, dtype)
    if m == 0 or n1 + n2 == 0:
        return out1, (out2 if has_c2 else None)
    if k1 + k2 == 0:
        raise ValueError("empty reduction dimension")
    has_a2 = a2 is not None and k2 > 0
    a2_ = a2 if has_a2 else a1
    c2_ = out2 if has_c2 else out1
    has_r2 = res2 is not None and has_c2
    r1_ = res1 if res1 is not None else out1
    r2_ = res2 if has_r2 else out1
    s_bk, s_bn = b_row_col_strides

    def grid(meta):
        return (cdiv(m, meta["BLOCK_M"]) * cdiv(n1 + n2, meta["BLOCK_N"]),)

    check_transposed_out(at_out, k1 + (k2 if has_a2 else 0), m)
    args = (
        a1, a2_, b, out1, c2_,
        bias1 if bias1 is not None else out1, bias2 if bias2 is not None else out1, r1_, r2_,
        at_out if at_out is not None else out1,
        m, n1, n2, k1, k2, bucket(m),
        a1.stride(0), a1.stride(1), a2_.stride(0), a2_.stride(1),
        s_bk, s_bn,
        out1.stride(0), out1.stride(1), c2_.stride(0), c2_.stride(1),
        r1_.stride(0), r1_.stride(1), r2_.stride(0), r2_.stride(1),
        at_out.stride(0) if at_out is not None else 0,
    )
    kwargs = dict(
        HAS_A2=has_a2, HAS_C2=has_c2, WRITE_AT=at_out is not None,
        HAS_BIAS1=bias1 is not None, BIAS1_EVERY=bias1_every, HAS_BIAS2=bias2 is not None,
        HAS_R1=res1 is not None, HAS_R2=has_r2,
        PRECISION=precision, DOT_F32=dot_f32(dtype),
    )
    _launch(_mm_tuned, _mm_kernel, _MM_CONFIGS, _mm_tile, grid, a1.device, args, kwargs,
            (m, n1 + n2))  # fmt: skip
    return out1, (out2 if has_c2 else None)


def _split_rows(m: int, k: int, n: int, device: torch.device) -> tuple[int, int]:
    """Row chunk and number of splits for the weight gradient: enough programs to fill the GPU
    (≈ 4 waves of 64×64 tiles), chunks of whole 128-row blocks, partial buffer ≤ 256 MiB."""
    tiles = cdiv(k, 64) * cdiv(n, 64)
    target = max(1, cdiv(4 * num_sms(device), tiles))
    max_split_mem = max(1, (256 << 20) // (4 * k * n))
    split = max(1, min(target, cdiv(m, _WG_ROW_ALIGN), max_split_mem))
    chunk = cdiv(cdiv(m, split), _WG_ROW_ALIGN) * _WG_ROW_ALIGN
    return chunk, cdiv(m, chunk)


def _pad16(m: int) -> int:
    # row stride of the transposed copies: a multiple of 16 elements keeps every row 16-byte
    # aligned, so the weight gradient's loads along the rows stay vectorised
    return cdiv(m, 16) * 16


def _launch_wgrad(a1, a2, g1, g2, k1, k2, n1, n2, precision="ieee"):
    """Per-split partials ``part (SPLIT, K + 1, N)`` fp32: ``Σ_split part[:, :K] = [a1|a2]ᵀ
    [g1|g2]`` and ``Σ_split part[:, K]`` = column sums of [g1|g2] (see `_fold.unfold_partials`)."""
    m = a1.shape[0]
    k, n = k1 + k2, n1 + n2
    dev = a1.device
    if m == 0:
        return torch.zeros((1, k + 1, n), device=dev, dtype=torch.float32)
    chunk, split = _split_rows(m, k, n, dev)
    part = empty((split, k + 1, n), dev, torch.float32)
    has_a2 = a2 is not None and k2 > 0
    has_g2 = g2 is not None and n2 > 0
    a2_ = a2 if has_a2 else a1
    g2_ = g2 if has_g2 else g1

    def grid(meta):
        return (cdiv(k, meta["BLOCK_K"]) * cdiv(n, meta["BLOCK_N"]), split)

    args = (
        a1, a2_, g1, g2_, part,
        m, k1, k2, n1, n2, chunk, bucket(m),
        a1.stride(0), a1.stride(1), a2_.stride(0), a2_.stride(1),
        g1.stride(0), g1.stride(1), g2_.stride(0), g2_.stride(1),
    )
    kwargs = dict(HAS_A2=has_a2, HAS_G2=has_g2, PRECISION=precision, DOT_F32=dot_f32(a1.dtype))
    _launch(_wgrad_tuned, _wgrad_kernel, _WG_CONFIGS, _wgrad_tile, grid, dev, args, kwargs,
            (k, n, split))  # fmt: skip
    return part


# ---------------------------------------------------------------------------------------------
# autograd.Function
# ---------------------------------------------------------------------------------------------


class _FoldedGemm(torch.autograd.Function):
    """(x2 (M, K1), s2 (M, K2)|None, the raw weights, their folded W (K, N) without history,
    residuals r2 (M, N1) | None, rs2 (M, N2) | None) -> (y2 (M, N1), s_out (M, N2) | None);
    backward returns the raw weights' gradients (and the residuals': the upstream ones)."""

    @staticmethod
    def forward(ctx, x2, s2, coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s, w, dims, precision,
                r2, rs2, wt):  # fmt: skip
        ctx.set_materialize_grads(False)
        k1, k2 = 16 * dims.in_mv, dims.in_s
        n1, n2 = 16 * dims.out_mv, dims.out_s
        # wt: Wᵀ stored (N, K), read as B (K, N) with the reduction dimension contiguous
        b, b_strides = wt, (wt.stride(1), wt.stride(0))
        # k-major weight gradient: the forward also writes [x | s]ᵀ, saved in place of x and s
        # (not when no weight gradient can follow, nor for an empty batch)
        m = x2.shape[0]
        kmajor = m > 0 and any(ctx.needs_input_grad[2:8])
        xt = None
        if kmajor:
            kx = k1 + (k2 if s2 is not None else 0)
            xt = empty((kx, _pad16(m)), x2.device, x2.dtype)
        y2, so = _launch_mm(
            x2, s2, b, n1, n2, k1, k2, b_strides,
            bias1=bias, bias2=b_s if n2 else None, precision=precision, res1=r2, res2=rs2,
            at_out=xt,
        )
        if kmajor:
            ctx.save_for_backward(xt, None, w)
        else:
            ctx.save_for_backward(x2, s2, w)
        ctx.kmajor, ctx.m = kmajor, m
        ctx.dims, ctx.precision = dims, precision
        ctx.wdtypes = weight_dtypes(coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s)
        return y2, so

    @staticmethod
    def backward(ctx, gy, gso):
        x2, s2, w = ctx.saved_tensors  # under ctx.kmajor: ([x | s]ᵀ (Kx, M padded), None, W)
        dims, prec, m = ctx.dims, ctx.precision, ctx.m
        k1, k2 = 16 * dims.in_mv, dims.in_s
        n1, n2 = 16 * dims.out_mv, dims.out_s
        need = ctx.needs_input_grad
        g_res = (gy if need[11] else None, gso if need[12] else None)  # d(y + r)/dr = 1
        gy, gso = upstream_grads(gy, gso, x2, (m, n1), n2)
        need_w = any(need[2:8])
        gyt = None
        if ctx.kmajor and (need[0] or need[1]):
            # the input-gradient GEMM reads [gy | gso] anyway: it also writes them transposed
            gyt = empty((n1 + (n2 if gso is not None else 0), _pad16(m)), gy.device, gy.dtype)
        gx = gs = None
        if need[0] or need[1]:
            # [gx | gs] = [gy | gso] @ Wᵀ: W read transposed through its strides.
            gx, gs = _launch_mm(
                gy, gso, w, k1, k2, n1, n2 if gso is not None else 0,
                (w.stride(1), w.stride(0)), precision=prec, at_out=gyt,
            )
            gx = gx if need[0] else None
            gs = gs if need[1] else None
        wgrads = [None] * 6
        if need_w:
            if not ctx.kmajor:  # (an empty batch: the partial is zeros, nothing launches)
                part = _launch_wgrad(x2, s2, gy, gso, k1, k2, n1, n2, precision=prec)
            else:
                # operands contiguous along the rows: (M, ·) views with unit row stride; rows
                # of an absent source (no s given, gso unused) count as zeros
                kx, xtv = x2.shape[0], x2[:, :m].T
                if gyt is not None:
                    ny = gyt.shape[0]
                    part = _launch_wgrad(xtv, None, gyt[:, :m].T, None, kx, k1 + k2 - kx, ny,
                                         n1 + n2 - ny, precision=prec)  # fmt: skip
                else:
                    part = _launch_wgrad(xtv, None, gy, gso, kx, k1 + k2 - kx, n1, n2,
                                         precision=prec)  # fmt: skip
            full = unfold_partials(part, dims)
            wgrads = cast_weight_grads(full, ctx.wdtypes, need[2:8])
        return (gx, gs, *wgrads, None, None, None, *g_res, None)


# ---------------------------------------------------------------------------------------------
# Public functions
# ---------------------------------------------------------------------------------------------


# Measured on an H100 (torch 2.11, triton 3.6, TF32 on; profiling/variants-h100.json): the
# Triton GEMM wins fwd+bwd at hPGA-DP shapes (4096 rows x 288 -> 288: 1.0 vs 1.55 ms) and cuBLAS
# wins at large ones (65536 rows x 1056 -> 1056: 3.1 vs 6.4 ms). "auto" splits between the two
# by multiply-adds per call.
_AUTO_TORCH_MACS = 4e9


def _pick_impl(impl: str | None, macs: float = 0.0) -> str:
    impl = impl or "auto"
    if impl == "auto":
        return "torch" if macs >= _AUTO_TORCH_MACS else "triton"
    if impl not in _IMPLS:
        raise ValueError(f"impl must be one of {_IMPLS} or 'auto', got {impl!r}")
    return impl


def default_precision(dtype: torch.dtype, device: torch.device) -> str:
    """``tl.dot`` input precision for fp32 inputs: TF32 on a CUDA device when
    ``torch.backends.cuda.matmul.allow_tf32`` is on (`hpga_fast.ops.set_fp32_precision`, the
    trainer's ``fp32_precision``), else exact ``ieee``; a call's ``precision=`` overrides it.
    (bf16/fp16 inputs use tensor cores regardless; the interpreter always runs ``ieee``.)"""
    if (
        dtype == torch.float32
        and device.type == "cuda"
        and not INTERPRET
        and torch.backends.cuda.matmul.allow_tf32
    ):
        return "tf32"
    return "ieee"


def _triton_precision(precision: str | None, x: torch.Tensor) -> str:
    prec = precision or default_precision(x.dtype, x.device)
    if prec not in _PRECISIONS:
        raise ValueError(f"precision must be one of {_PRECISIONS}, got {prec!r}")
    if x.dtype != torch.float32 and not INTERPRET:
        # Only fp32 operands read the precision; Triton's own default keeps bf16/fp16 dots on
        # the MMA path (the interpreter runs its upcast fp32 dot exactly: "ieee").
        prec = "tf32"
    return prec


def _check_inputs(x, s, coeffs):
    if not isinstance(x, torch.Tensor) or x.ndim < 2 or x.shape[-1] != 16:
        raise ValueError(f"x must have shape (..., in, 16), got {tuple(getattr(x, 'shape', ()))}")
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9:
        raise ValueError(f"coeffs must have shape (out, in, 9), got {tuple(coeffs.shape)}")
    if x.shape[-2] != coeffs.shape[1]:
        raise ValueError(
            f"x must have shape (..., {coeffs.shape[1]}, 16) to match coeffs "
            f"{tuple(coeffs.shape)}, got {tuple(x.shape)}"
        )
    if x.dtype not in (torch.float32, torch.bfloat16, torch.float16):
        raise TypeError(f"the triton equi_linear supports fp32/bf16/fp16 inputs, got {x.dtype}")


def equi_linear_mixed(
    x: torch.Tensor,
    s: torch.Tensor | None,
    coeffs: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
    w_mv2s: torch.Tensor | None = None,
    w_s2s: torch.Tensor | None = None,
    b_s: torch.Tensor | None = None,
    *,
    residual: tuple[torch.Tensor, torch.Tensor | None] | None = None,
    impl: str | None = None,
    precision: str | None = None,
):
    """Equivariant linear map with scalar channels, as one GEMM on the cached folded weight.

    Same semantics as ``hpga_fast.pga.layers.equi_linear_mixed``:
    ``mv_out = equi_linear(x, coeffs, bias)`` plus ``s @ w_s2mv.T`` on component 0;
    ``s_out = x[..., 0] @ w_mv2s.T + s @ w_s2s.T + b_s`` (None when ``w_mv2s`` is None).

    Parameters
    ----------
    x : (..., in, 16), fp32 / bf16 / fp16
    s : (..., in_s) or None (broadcast to x's leading dims; cast to x.dtype)
    coeffs : (out, in, 9); bias : (out,) or None
    w_s2mv : (out, in_s) or None; w_mv2s : (out_s, in) or None; w_s2s : (out_s, in_s) or None;
    b_s : (out_s,) or None
    residual : (r_mv (..., out, 16), r_s (..., out_s) or None) or None, added to the outputs in
        the GEMM's epilogue (r_s exactly when there are output scalars)
    impl : "auto" (default; by multiply-adds, see ``_AUTO_TORCH_MACS``), "triton" or "torch"
        (``torch.addmm`` on the cached folded weight)
    precision : fp32 ``tl.dot`` precision, "ieee" | "tf32" | "tf32x3"; default `default_precision`

    Returns
    -------
    mv : (..., out, 16) in x.dtype; s_out : (..., out_s) or None
    """
    _check_inputs(x, s, coeffs)
    check_residual(residual, w_mv2s is not None)
    if s is None:
        w_s2mv = w_s2s = None
    if w_mv2s is None:
        w_s2s = b_s = None
    lead = x.shape[:-2]
    dims = fold_dims(coeffs, w_s2mv, w_mv2s, w_s2s)
    m = 1
    for d in lead:
        m *= d
    x2 = x.reshape(m, 16 * dims.in_mv)
    s2 = None
    if dims.in_s:
        if s.shape[-1] != dims.in_s:
            raise ValueError(f"s must have shape (..., {dims.in_s}), got {tuple(s.shape)}")
        s2 = s.to(x.dtype).expand(*lead, dims.in_s).reshape(m, dims.in_s)
    k1, n1 = 16 * dims.in_mv, 16 * dims.out_mv
    impl = _pick_impl(impl, m * (k1 + dims.in_s) * (n1 + dims.out_s))
    # torch: autograd runs through the fold; triton: the GEMM's backward returns the parameter
    # gradients itself, so the cache holds a plain tensor.
    folded = cached_fold_equi_linear_weight(
        coeffs, None, w_s2mv, w_mv2s, w_s2s, None, dtype=x.dtype, differentiable=impl == "torch",
        with_t=impl == "triton",
    )
    w = folded.weight
    if impl == "torch":
        bvec = fold_equi_linear_bias(bias, b_s, dims.out_mv, dims.out_s, x.dtype)
        y = x2 @ w[:k1] if bvec is None else torch.addmm(bvec, x2, w[:k1])
        if s2 is not None:
            y = torch.addmm(y, s2, w[k1:])
        y2 = y[:, :n1]
        so = y[:, n1:] if dims.out_s else None
        if residual is not None:
            y2 = y2 + _residual_rows(residual[0], (*lead, dims.out_mv, 16), m, n1)
            if so is not None:
                so = so + _residual_rows(residual[1], (*lead, dims.out_s), m, dims.out_s)
    else:
        r2 = rs2 = None
        if residual is not None:
            r2 = _residual_rows(residual[0], (*lead, dims.out_mv, 16), m, n1)
            if dims.out_s:
                rs2 = _residual_rows(residual[1], (*lead, dims.out_s), m, dims.out_s)
        y2, so = _FoldedGemm.apply(
            x2, s2, coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s, w, dims,
            _triton_precision(precision, x), r2, rs2, folded.weight_t,
        )
    mv = y2.reshape(*lead, dims.out_mv, 16)
    s_out = None if so is None else so.reshape(*lead, dims.out_s)
    return mv, s_out


def _residual_rows(r: torch.Tensor, shape: tuple, m: int, n: int) -> torch.Tensor:
    """The residual as the (m, n) row matrix the GEMM epilogue reads (a view where possible)."""
    if tuple(r.shape) != tuple(shape):
        raise ValueError(f"residual must have shape {tuple(shape)}, got {tuple(r.shape)}")
    return r.reshape(m, n)


def equi_linear(
    x: torch.Tensor,
    coeffs: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    impl: str | None = None,
    precision: str | None = None,
) -> torch.Tensor:
    """Equivariant linear map over channels (``hpga_fast.pga.functional.equi_linear``).

    Parameters
    ----------
    x : (..., in, 16); coeffs : (out, in, 9); bias : (out,) or None (on component 0)
    impl, precision : see `equi_linear_mixed`

    Returns
    -------
    (..., out, 16) in x.dtype
    """
    return equi_linear_mixed(x, None, coeffs, bias, impl=impl, precision=precision)[0]
