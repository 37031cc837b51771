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
reduction: the forward reads the fold's Wᵀ copy (``HPGA_FOLD_TRANSPOSED``, default on), the
input gradient reads W itself; ``HPGA_WGRAD_KMAJOR`` (default on) has the forward and the
input-gradient GEMMs store their A operands transposed for the weight gradient.

Bytes-moved floor (fp32, weights negligible): forward reads x, s and writes y, s_out:
``4·M·(K + N)`` bytes; hPGA shape 4096 rows × (16·16+32 → 16·16+32) ≈ 9.4 MB; large shape
65536 rows × (16·64 → 16·64) ≈ 537 MB. Backward reads x, s, gy, gso twice (grad-input and weight
grad) and writes gx, gs: ``≈ 4·M·(2K + 2N + K)`` bytes.

Three implementations, selectable per call (``impl=``) or by ``HPGA_EQUI_LINEAR_IMPL``:
``"triton"`` (default; the kernels below) and ``"torch"`` (``torch.addmm`` on the same cached
folded weight), and ``"blade"`` (`equi_linear_blade`: 16-blade batched GEMMs on blade-major
weights, ≈ 8× fewer multiply-adds, opt-in until measured) so the GPU benchmark can pick per shape.
"""

from __future__ import annotations

import math
import os

import torch
import triton
import triton.language as tl

from hpga_fast.pga.layers import check_residual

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
from ._mv_rows import bucket, cdiv, check_transposed_out, dot_f32, env_choice, num_sms, tune_bench
from .equi_linear_blade import equi_linear_blade

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

_INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
_SINGLE = os.environ.get("HPGA_AUTOTUNE", "1") == "0"  # see _mv_rows.SINGLE_CONFIG
_IMPLS = ("triton", "torch", "blade")
_PRECISIONS = ("ieee", "tf32", "tf32x3")
# Test hook: when True the launchers fill every buffer they allocate with NaN before the launch,
# so an element the kernels fail to write shows up as NaN in the equivalence tests.
_POISON = False


def _cfg(bm, bn, bk, warps, stages, group=8):
    return triton.Config(
        {"BLOCK_M": bm, "BLOCK_N": bn, "BLOCK_K": bk, "GROUP_M": group},
        num_warps=warps,
        num_stages=stages,
    )


# A handful of standard Hopper/Ampere GEMM tiles; the autotuner picks per (M, N, K) key. The
# interpreter gets one config so that CPU tests stay fast.
_MM_CONFIGS = [
    _cfg(128, 128, 32, 8, 3),
    _cfg(128, 128, 64, 8, 3),
    _cfg(128, 64, 32, 4, 4),
    _cfg(64, 128, 32, 4, 4),
    _cfg(128, 256, 32, 8, 3),
    _cfg(64, 64, 32, 4, 4),
    _cfg(64, 64, 64, 4, 3),
    _cfg(32, 64, 32, 4, 4),
]
_MM_CONFIGS_INTERPRET = [_cfg(64, 64, 32, 4, 1)]

# Weight-gradient tiles: (BLOCK_K, BLOCK_N) output tile, BLOCK_M rows per step of the reduction.
# BLOCK_M must divide _WG_ROW_ALIGN so that the row chunks of the split are whole blocks.
_WG_ROW_ALIGN = 128


def _wcfg(bk, bn, bm, warps, stages):
    return triton.Config({"BLOCK_K": bk, "BLOCK_N": bn, "BLOCK_M": bm}, num_warps=warps,
                         num_stages=stages)


_WG_CONFIGS = [
    _wcfg(128, 128, 32, 8, 3),
    _wcfg(128, 128, 64, 8, 3),
    _wcfg(64, 128, 32, 4, 4),
    _wcfg(128, 64, 32, 4, 4),
    _wcfg(64, 64, 64, 4, 3),
    _wcfg(64, 64, 32, 4, 4),
]
_WG_CONFIGS_INTERPRET = [_wcfg(64, 64, 64, 4, 1)]


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


@triton.jit
def _copy_transposed(src_ptr, stride_m, stride_k, K_LO, K_HI, K_OFF, rows, row_ok, at_ptr,
                     stride_atk, BLOCK_K: tl.constexpr, PREFETCH: tl.constexpr):  # fmt: skip
    """``AT[K_OFF + k, rows] = SRC[rows, k]`` for ``K_LO <= k < K_HI``: part of one row block of
    a GEMM's A operand stored transposed, in a loop of its own. Stored from inside the GEMM's
    main loop instead, the A tiles left the pipelined shared-memory buffers for registers
    (offline for sm_90: less shared memory at every pipelined config), and on an H200
    ``_mm_kernel`` took 1.13 ms per PGATr step with those stores against 0.57 ms without
    (profiling/README.md, sessions 12-14).

    PREFETCH (`at_prefetch`): each step loads the next tile before it transposes and stores
    its own. Without it a step's plain global loads (no ``cp.async`` here) must land before its
    shared-memory transpose starts, one load latency per step; with it one tile is always in
    flight, for more registers (sm_90: about +8 at 64 × 64 × 32, +60 at 64 × 64 × 64)."""
    rk = tl.arange(0, BLOCK_K)
    rows64 = rows.to(tl.int64)
    src = src_ptr + rows64[:, None] * stride_m
    kk = K_LO + rk
    ok = row_ok[:, None] & (kk < K_HI)[None, :]
    if PREFETCH:
        a = tl.load(src + kk[None, :] * stride_k, mask=ok, other=0.0)
    for _ in range(K_LO, K_HI, BLOCK_K):
        kn = kk + BLOCK_K
        okn = row_ok[:, None] & (kn < K_HI)[None, :]
        if PREFETCH:
            # (past K_HI every lane is masked: no traffic)
            an = tl.load(src + kn[None, :] * stride_k, mask=okn, other=0.0)
        else:
            a = tl.load(src + kk[None, :] * stride_k, mask=ok, other=0.0)
        tl.store(at_ptr + (K_OFF + kk)[None, :].to(tl.int64) * stride_atk + rows64[:, None], a,
                 mask=ok)  # fmt: skip
        if PREFETCH:
            a = an
        kk = kn
        ok = okn


@triton.jit
def _copy_a_transposed(a1_ptr, s_a1m, s_a1k, K1, a2_ptr, s_a2m, s_a2k, K2, HAS_A2: tl.constexpr,
                       rows, row_ok, part, parts, at_ptr, stride_atk, BLOCK_K: tl.constexpr,
                       PREFETCH: tl.constexpr):  # fmt: skip
    """``AT = [A1 | A2]ᵀ`` for one row block: share ``part`` of ``parts`` of the ``K1 + K2``
    columns, in whole ``BLOCK_K`` steps (a ``part`` past the last share copies nothing)."""
    share = tl.cdiv(tl.cdiv(K1 + K2, BLOCK_K), parts) * BLOCK_K
    lo = part * share
    hi = tl.minimum(lo + share, K1 + K2)
    _copy_transposed(a1_ptr, s_a1m, s_a1k, tl.minimum(lo, K1), tl.minimum(hi, K1), 0, rows,
                     row_ok, at_ptr, stride_atk, BLOCK_K, PREFETCH)  # fmt: skip
    if HAS_A2:
        _copy_transposed(a2_ptr, s_a2m, s_a2k, tl.maximum(lo - K1, 0), tl.maximum(hi - K1, 0), K1,
                         rows, row_ok, at_ptr, stride_atk, BLOCK_K, PREFETCH)  # fmt: skip


@triton.jit
def _copy_share(pid_n, num_pid_n, has_side, AT_SPLIT: tl.constexpr):
    """(part, parts) of the transposed copy for a GEMM program of column block ``pid_n`` of
    ``num_pid_n`` (see `at_split`): 1, the first column block copies it all; 2, every column
    block its share; 3, nothing where side programs (``has_side``) do it, else as 2."""
    part = pid_n
    parts = num_pid_n
    if AT_SPLIT == 1:
        parts = 1
    if AT_SPLIT == 3:
        if has_side:
            part = num_pid_n
    return part, parts


# ---------------------------------------------------------------------------------------------
# Forward kernel (also the grad-input kernel of the backward)
# ---------------------------------------------------------------------------------------------


@triton.jit
def _mm_kernel(
    a1_ptr, a2_ptr, b_ptr, c1_ptr, c2_ptr, bias1_ptr, bias2_ptr, r1_ptr, r2_ptr, at_ptr,
    M, N1, N2, K1, K2, M_BUCKET,
    stride_a1m, stride_a1k, stride_a2m, stride_a2k,
    stride_bk, stride_bn,
    stride_c1m, stride_c1n, stride_c2m, stride_c2n,
    stride_r1m, stride_r1n, stride_r2m, stride_r2n, stride_atk,
    HAS_A2: tl.constexpr, HAS_C2: tl.constexpr, WRITE_AT: tl.constexpr,
    HAS_BIAS1: tl.constexpr, BIAS1_EVERY: tl.constexpr, HAS_BIAS2: tl.constexpr,
    HAS_R1: tl.constexpr, HAS_R2: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr, AT_SPLIT: tl.constexpr,
    AT_PREFETCH: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr, GROUP_M: tl.constexpr,
):
    """C = [A1 | A2] @ B (+ bias), C split column-wise into C1 (N1 cols) and C2 (N2 cols).

    B has K1 + K2 rows: rows [0, K1) multiply A1, rows [K1, K1 + K2) multiply A2. Bias1 (if any)
    is added to columns ``j < N1`` with ``j % BIAS1_EVERY == 0`` from ``bias1[j // BIAS1_EVERY]``;
    bias2 to the C2 columns. R1 / R2 (if any; (M, N1) / (M, N2), any strides) are added to C1 /
    C2: the skip connection of a pre-norm block, without a separate add kernel.

    WRITE_AT: the programs also store their A row block, transposed, into ``AT (K1 + K2, M)``
    (row stride ``stride_atk``): the weight gradient then reads its operands contiguous along
    its reduction (the rows), as TF32 ``wgmma`` wants. They do so in a loop before the GEMM's
    (`_copy_a_transposed`; which programs copy: `_copy_share`, `at_split`). With AT_SPLIT 3 the
    grid may end in side programs, one per row block, that copy and do no GEMM work.
    AT_PREFETCH: the copy keeps the next tile's loads in flight (`at_prefetch`).
    """
    N = N1 + N2
    pid = tl.program_id(0)
    num_pid_m = tl.cdiv(M, BLOCK_M)
    num_pid_n = tl.cdiv(N, BLOCK_N)
    n_gemm = num_pid_m * num_pid_n
    if WRITE_AT and AT_SPLIT == 3:
        # a side program (launched past the GEMM's, see side_programs): one row block's copy
        if pid >= n_gemm:
            rs = (pid - n_gemm) * BLOCK_M + tl.arange(0, BLOCK_M)
            _copy_a_transposed(a1_ptr, stride_a1m, stride_a1k, K1, a2_ptr, stride_a2m,
                               stride_a2k, K2, HAS_A2, rs, rs < M, 0, 1, at_ptr, stride_atk,
                               BLOCK_K, AT_PREFETCH)  # fmt: skip
            return
    # Grouped program order: GROUP_M row blocks share the same B column panels in L2.
    num_pid_in_group = GROUP_M * num_pid_n
    group_id = pid // num_pid_in_group
    first_pid_m = group_id * GROUP_M
    group_size_m = tl.minimum(num_pid_m - first_pid_m, GROUP_M)
    pid_m = first_pid_m + ((pid % num_pid_in_group) % group_size_m)
    pid_n = (pid % num_pid_in_group) // group_size_m

    rm = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    rn = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    rk = tl.arange(0, BLOCK_K)
    # Out-of-range rows/cols are clamped (wrapped) for the loads and masked at the store, which
    # keeps the M/N loads unmasked and vectorisable.
    rm_ld = (rm % M).to(tl.int64)
    rn_ld = rn % N

    acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
    a_ptrs = a1_ptr + rm_ld[:, None] * stride_a1m + rk[None, :] * stride_a1k
    b_ptrs = b_ptr + rk[:, None] * stride_bk + rn_ld[None, :] * stride_bn
    if WRITE_AT:
        part, parts = _copy_share(pid_n, num_pid_n, tl.num_programs(0) > n_gemm, AT_SPLIT)
        _copy_a_transposed(a1_ptr, stride_a1m, stride_a1k, K1, a2_ptr, stride_a2m, stride_a2k, K2,
                           HAS_A2, rm, rm < M, part, parts, at_ptr, stride_atk,
                           BLOCK_K, AT_PREFETCH)  # fmt: skip
    for k in range(0, K1, BLOCK_K):
        k_ok = (k + rk) < K1
        a = tl.load(a_ptrs, mask=k_ok[None, :], other=0.0)
        b = tl.load(b_ptrs, mask=k_ok[:, None], other=0.0)
        if DOT_F32:
            a = a.to(tl.float32)
            b = b.to(tl.float32)
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
        a_ptrs += BLOCK_K * stride_a1k
        b_ptrs += BLOCK_K * stride_bk
    if HAS_A2:
        a_ptrs = a2_ptr + rm_ld[:, None] * stride_a2m + rk[None, :] * stride_a2k
        b_ptrs = b_ptr + (K1 + rk)[:, None] * stride_bk + rn_ld[None, :] * stride_bn
        for k in range(0, K2, BLOCK_K):
            k_ok = (k + rk) < K2
            a = tl.load(a_ptrs, mask=k_ok[None, :], other=0.0)
            b = tl.load(b_ptrs, mask=k_ok[:, None], other=0.0)
            if DOT_F32:
                a = a.to(tl.float32)
                b = b.to(tl.float32)
            acc = tl.dot(a, b, acc, input_precision=PRECISION)
            a_ptrs += BLOCK_K * stride_a2k
            b_ptrs += BLOCK_K * stride_bk

    # Epilogue: biases and residuals, then the two masked stores.
    in1 = rn < N1
    in2 = (rn >= N1) & (rn < N)
    rm64 = rm.to(tl.int64)
    row_ok = rm < M
    if HAS_BIAS1:
        is_b = in1 & ((rn % BIAS1_EVERY) == 0)
        bias1 = tl.load(bias1_ptr + rn // BIAS1_EVERY, mask=is_b, other=0.0)
        acc += bias1.to(tl.float32)[None, :]
    if HAS_BIAS2:
        bias2 = tl.load(bias2_ptr + (rn - N1), mask=in2, other=0.0)
        acc += bias2.to(tl.float32)[None, :]
    if HAS_R1:
        r1 = tl.load(
            r1_ptr + rm64[:, None] * stride_r1m + rn[None, :] * stride_r1n,
            mask=row_ok[:, None] & in1[None, :], other=0.0,
        )
        acc += r1.to(tl.float32)
    if HAS_R2:
        r2 = tl.load(
            r2_ptr + rm64[:, None] * stride_r2m + (rn - N1)[None, :] * stride_r2n,
            mask=row_ok[:, None] & in2[None, :], other=0.0,
        )
        acc += r2.to(tl.float32)
    c1_ptrs = c1_ptr + rm64[:, None] * stride_c1m + rn[None, :] * stride_c1n
    tl.store(c1_ptrs, acc.to(c1_ptr.dtype.element_ty), mask=row_ok[:, None] & in1[None, :])
    if HAS_C2:
        c2_ptrs = c2_ptr + rm64[:, None] * stride_c2m + (rn - N1)[None, :] * stride_c2n
        tl.store(c2_ptrs, acc.to(c2_ptr.dtype.element_ty), mask=row_ok[:, None] & in2[None, :])


# ---------------------------------------------------------------------------------------------
# Backward kernel: weight gradient through per-chunk partials (plus bias column sums)
# ---------------------------------------------------------------------------------------------


@triton.jit
def _wgrad_kernel(
    a1_ptr, a2_ptr, g1_ptr, g2_ptr, part_ptr,
    M, K1, K2, N1, N2, CHUNK, M_BUCKET,
    stride_a1m, stride_a1k, stride_a2m, stride_a2k,
    stride_g1m, stride_g1n, stride_g2m, stride_g2n,
    HAS_A2: tl.constexpr, HAS_G2: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_K: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr,
):
    """part[split, :K] = [A1 | A2][rows]ᵀ @ [G1 | G2][rows] over the split's CHUNK rows, and
    part[split, K] = the column sums of [G1 | G2] over those rows (the bias gradients).

    Program (tile, split): tile indexes a (BLOCK_K, BLOCK_N) block of the (K, N) result; the
    programs of the first K tile also write the column sums (row K of the (K + 1, N) partial).

    Both operands are row-major along the reduction (rows), which TF32 ``wgmma`` cannot read
    from shared memory untransposed. Here the tiles go through registers (vector loads, the
    x|s boundary summed in), which on an H100 beat a variant whose tiles never straddle and are
    copied straight into shared memory by 4-byte transposing async copies: 1.37 against 2.32 ms
    per PGATr step (profiling/README.md, session 11). A pre-transposed (reduction-contiguous)
    layout measured 0.51 ms: the ceiling for this GEMM.
    """
    K = K1 + K2
    N = N1 + N2
    pid = tl.program_id(0)
    split = tl.program_id(1)
    num_pid_n = tl.cdiv(N, BLOCK_N)
    pid_k = pid // num_pid_n
    pid_n = pid % num_pid_n

    rk = pid_k * BLOCK_K + tl.arange(0, BLOCK_K)
    rn = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    rr = tl.arange(0, BLOCK_M)
    k1_ok = rk < K1
    k2_ok = (rk >= K1) & (rk < K)
    n1_ok = rn < N1
    n2_ok = (rn >= N1) & (rn < N)

    acc = tl.zeros((BLOCK_K, BLOCK_N), dtype=tl.float32)
    csum = tl.zeros((BLOCK_N,), dtype=tl.float32)
    row_start = split * CHUNK
    row_end = tl.minimum(row_start + CHUNK, M)
    for m in range(row_start, row_end, BLOCK_M):
        rows = m + rr
        r_ok = rows < row_end
        rows64 = rows.to(tl.int64)
        # Aᵀ tile (BLOCK_K, BLOCK_M); a tile straddling the x|s boundary reads both sources.
        at = tl.load(
            a1_ptr + rows64[None, :] * stride_a1m + rk[:, None] * stride_a1k,
            mask=k1_ok[:, None] & r_ok[None, :], other=0.0,
        )
        if HAS_A2:
            at += tl.load(
                a2_ptr + rows64[None, :] * stride_a2m + (rk - K1)[:, None] * stride_a2k,
                mask=k2_ok[:, None] & r_ok[None, :], other=0.0,
            )
        g = tl.load(
            g1_ptr + rows64[:, None] * stride_g1m + rn[None, :] * stride_g1n,
            mask=r_ok[:, None] & n1_ok[None, :], other=0.0,
        )
        if HAS_G2:
            g += tl.load(
                g2_ptr + rows64[:, None] * stride_g2m + (rn - N1)[None, :] * stride_g2n,
                mask=r_ok[:, None] & n2_ok[None, :], other=0.0,
            )
        if DOT_F32:
            at = at.to(tl.float32)
            g = g.to(tl.float32)
        acc = tl.dot(at, g, acc, input_precision=PRECISION)
        if pid_k == 0:
            csum += tl.sum(g.to(tl.float32), axis=0)

    base = split.to(tl.int64) * (K + 1) * N
    p_ptrs = part_ptr + base + rk[:, None] * N + rn[None, :]
    tl.store(p_ptrs, acc, mask=(rk < K)[:, None] & (rn < N)[None, :])
    if pid_k == 0:
        tl.store(part_ptr + base + K * N + rn, csum, mask=rn < N)


# ---------------------------------------------------------------------------------------------
# Autotuned forms, and the shape rule that replaces the autotuner under HPGA_AUTOTUNE=0
# ---------------------------------------------------------------------------------------------

_mm_tuned = triton.autotune(
    configs=_MM_CONFIGS_INTERPRET if _INTERPRET else _MM_CONFIGS,
    # Bucketed row count: a new batch size (e.g. the masked decoder rows of hPGA-DP, which vary
    # every step) reuses the tuned config instead of re-running the autotuner.
    key=["M_BUCKET", "N1", "N2", "K1", "K2"],
    do_bench=tune_bench,
)(_mm_kernel)
_wgrad_tuned = triton.autotune(
    configs=_WG_CONFIGS_INTERPRET if _INTERPRET else _WG_CONFIGS,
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


def _launch(tuned, raw, configs, tile, grid, device, args, kwargs, shape_key, work_grid=None):
    """Run ``tuned`` (the autotuner), or under HPGA_AUTOTUNE=0 ``raw`` with `rule_config` (the
    interpreter keeps its one small config); ``shape_key`` fixes the grid of every config.
    ``work_grid`` (default ``grid``) is what the rule counts: the GEMM's programs, without the
    side programs of ``HPGA_AT_SPLIT=3``."""
    if not _SINGLE or _INTERPRET:
        launch(tuned, grid, *args, **kwargs)
        return
    sms = num_sms(device)
    key = (id(configs), shape_key, sms)
    cfg = _RULE_CACHE.get(key)
    if cfg is None:
        cfg = rule_config(configs, lambda c: math.prod((work_grid or grid)(c.kwargs)), tile, sms)
        _RULE_CACHE[key] = cfg
    launch(raw, grid(cfg.kwargs),
        *args, **kwargs, **cfg.kwargs, num_warps=cfg.num_warps, num_stages=cfg.num_stages
    )


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _empty(shape, device, dtype):
    out = torch.empty(shape, device=device, dtype=dtype)
    if _POISON:
        out.fill_(float("nan"))
    return out


def _launch_mm(a1, a2, b, n1, n2, k1, k2, b_row_col_strides, bias1=None, bias2=None,
               bias1_every=16, precision="ieee", out1=None, out2=None, res1=None, res2=None,
               at_out=None):
    """``[out1 | out2] = [a1 | a2] @ B (+ biases) (+ [res1 | res2])`` with B given as (ptr
    tensor, strides); res1 (m, n1) / res2 (m, n2) any 2-D strides. ``at_out`` ((k1 + k2', m)
    with unit column stride, k2' = k2 if a2 is given else 0) receives ``[a1 | a2]ᵀ``."""
    m = a1.shape[0]
    dtype = a1.dtype
    if out1 is None:
        out1 = _empty((m, n1), a1.device, dtype)
    has_c2 = n2 > 0
    if has_c2 and out2 is None:
        out2 = _empty((m, n2), a1.device, dtype)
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

    split, side_sms, prefetch = copy_split(at_out, a1.device)

    def gemm_grid(meta):
        return (cdiv(m, meta["BLOCK_M"]) * cdiv(n1 + n2, meta["BLOCK_N"]),)

    def grid(meta):
        (n_gemm,) = gemm_grid(meta)
        return (n_gemm + side_programs(n_gemm, cdiv(m, meta["BLOCK_M"]), side_sms),)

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
        PRECISION=precision, DOT_F32=dot_f32(dtype), AT_SPLIT=split, AT_PREFETCH=prefetch,
    )
    _launch(_mm_tuned, _mm_kernel, _MM_CONFIGS, _mm_tile, grid, a1.device, args, kwargs,
            (m, n1 + n2), work_grid=gemm_grid)  # fmt: skip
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


def _wgrad_impl() -> str:
    return env_choice("HPGA_WGRAD_IMPL", ("triton", "torch"), "triton")


def _fold_transposed() -> bool:
    """``HPGA_FOLD_TRANSPOSED`` (default 1): the fold also writes Wᵀ (N, K), and the forward
    GEMMs (equi-linear's, the fused bilinear's) read it; 0 reads W (K, N) everywhere.

    TF32 ``wgmma`` wants its B operand with the reduction dimension contiguous. W (K, N), as the
    fold writes it, gives that to the input-gradient GEMM (``gy @ Wᵀ``) but not to the forward
    (``x @ W``), which then loads B through 4-byte transposing copies. On an H100 the copy took
    the captured PGATr step from 3.860 to 3.606 ms (profiling/README.md, session 11).
    """
    return env_choice("HPGA_FOLD_TRANSPOSED", ("0", "1"), "1") == "1"


def _wgrad_kmajor() -> bool:
    """``HPGA_WGRAD_KMAJOR`` (default 1): the forward and input-gradient GEMMs also write their A
    operands transposed (``[x | s]ᵀ``, ``[gy | gso]ᵀ``), so that the weight gradient reads both
    operands contiguous along its reduction. Its row-major operands are what TF32 ``wgmma``
    cannot read without a transpose. Same call on an H200 (profiling/README.md, session 14):
    captured PGATr fwd+bwd 2.525 ms with 0, 2.044 ms with 1 (`at_split` 1); captured hPGA-U
    training step 11.32 → 9.65 ms (`at_split` 2). Memory: [x | s]ᵀ is saved instead of x and s,
    padded to 16 rows, and the upstream copy is extra (PGATr peak 355 → 389 MB). 0 keeps the
    row-major operands.
    """
    return env_choice("HPGA_WGRAD_KMAJOR", ("0", "1"), "1") == "1"


def at_split() -> int:
    """``HPGA_AT_SPLIT`` (default 2; it matters only under ``HPGA_WGRAD_KMAJOR=1``): which
    programs of a GEMM that also stores its A operand transposed (the k-major weight gradient's
    copies) do the copying, in a loop of their own before the GEMM's loop. 2: every column block
    its share of the columns; 1: the programs of the first column block all of it, so that they
    do about twice the work of the others; 3: side programs launched past the GEMM's, on SMs
    it leaves idle, copy whole row blocks while the GEMM runs (`side_programs`; where the GEMM's
    grid leaves too few idle, as 2). Same call on an H200 (session 14): captured hPGA-U
    step 9.88 ms with 1, 9.65 ms with 2; the captured PGATr step was timed with 1 only (2.044
    ms). Storing each tile from inside the GEMM's loop instead (session 12's layout, since
    removed) took the A tiles out of the pipelined shared-memory buffers: 2.261 ms for that
    PGATr step."""
    return int(env_choice("HPGA_AT_SPLIT", ("1", "2", "3"), "2"))


def side_programs(n_gemm: int, row_blocks: int, sms: int) -> int:
    """Side programs for ``HPGA_AT_SPLIT=3``: one per row block when a GEMM's ``n_gemm``
    programs leave that many of the card's ``sms`` SMs idle (a 4096-row × 288-column GEMM is 96
    programs of 128 × 128 on 132 SMs), so that the copies run beside the GEMM instead of before
    it; else 0, and the GEMM's programs share the copy out as with 2."""
    return row_blocks if n_gemm + row_blocks <= sms else 0


def at_prefetch() -> bool:
    """``HPGA_AT_PREFETCH`` (default 0; it matters only under ``HPGA_WGRAD_KMAJOR=1``): 1 makes
    the transposed copies load each next tile before storing the current one, so that a load
    is in flight while the tile goes through shared memory (`_copy_transposed`). Compiled for
    sm_90 the copy's loads are plain synchronous ones, so without it each step waits one
    global-load latency (profiling/README.md, session 15). Costs registers; not yet timed."""
    return env_choice("HPGA_AT_PREFETCH", ("0", "1"), "0") == "1"


def copy_split(at_out: torch.Tensor | None, device: torch.device) -> tuple[int, int, bool]:
    """(`at_split`, the SMs `side_programs` may fill, `at_prefetch`) for a GEMM launch that
    writes ``at_out`` (None: no transposed copy). The SM count is 0, so no side programs, unless
    the split is 3 and there is a copy to make; without a copy the prefetch is off, so that the
    GEMM compiles once whatever the setting."""
    split, prefetch = at_split(), at_prefetch()  # (both checked, copy or not)
    if at_out is None:
        return split, 0, False
    return split, (num_sms(device) if split == 3 else 0), prefetch


def _pad16(m: int) -> int:
    # row stride of the transposed copies: a multiple of 16 elements keeps every row 16-byte
    # aligned, so the weight gradient's loads along the rows stay vectorised
    return cdiv(m, 16) * 16


def _wgrad_torch(a1, a2, g1, g2, k1, k2, n1, n2):
    """The same (1, K + 1, N) partial as the Triton kernel, from cuBLAS: one ``mm`` per block of
    [a1 | a2]ᵀ [g1 | g2] written into its place, and the column sums (separate reductions:
    on an H100 they and cuBLAS's split-K reductions cancelled its faster GEMMs, see
    profiling/README.md, session 10). Precision follows torch's matmul setting."""
    k, n = k1 + k2, n1 + n2
    part = torch.empty((1, k + 1, n), device=a1.device, dtype=torch.float32)
    rows = [(a1, 0, k1)] + ([(a2, k1, k)] if a2 is not None and k2 > 0 else [])
    cols = [(g1, 0, n1)] + ([(g2, n1, n)] if g2 is not None and n2 > 0 else [])
    for a, r0, r1 in rows:
        for g, c0, c1 in cols:
            torch.mm(a.T.float(), g.float(), out=part[0, r0:r1, c0:c1])
    for g, c0, c1 in cols:
        torch.sum(g.float(), 0, out=part[0, k, c0:c1])
    return part


def _launch_wgrad(a1, a2, g1, g2, k1, k2, n1, n2, precision="ieee"):
    """Per-split partials ``part (SPLIT, K + 1, N)`` fp32: ``Σ_split part[:, :K] = [a1|a2]ᵀ
    [g1|g2]`` and ``Σ_split part[:, K]`` = column sums of [g1|g2] (see `_fold.unfold_partials`)."""
    m = a1.shape[0]
    k, n = k1 + k2, n1 + n2
    dev = a1.device
    if m == 0:
        return torch.zeros((1, k + 1, n), device=dev, dtype=torch.float32)
    if _wgrad_impl() == "torch":
        return _wgrad_torch(a1, a2, g1, g2, k1, k2, n1, n2)
    chunk, split = _split_rows(m, k, n, dev)
    part = _empty((split, k + 1, n), dev, torch.float32)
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
                r2=None, rs2=None, wt=None):  # fmt: skip
        ctx.set_materialize_grads(False)
        k1, k2 = 16 * dims.in_mv, dims.in_s
        n1, n2 = 16 * dims.out_mv, dims.out_s
        # wt: Wᵀ stored (N, K), read as B (K, N) with the reduction dimension contiguous
        b, b_strides = (w, (w.stride(0), w.stride(1))) if wt is None else (
            wt, (wt.stride(1), wt.stride(0)))
        # k-major weight gradient: the forward also writes [x | s]ᵀ, saved in place of x and s
        m = x2.shape[0]
        kmajor = _wgrad_kmajor() and m > 0 and any(ctx.needs_input_grad[2:8])
        xt = None
        if kmajor:
            kx = k1 + (k2 if s2 is not None else 0)
            xt = _empty((kx, _pad16(m)), x2.device, x2.dtype)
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
            gyt = _empty((n1 + (n2 if gso is not None else 0), _pad16(m)), gy.device, gy.dtype)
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
            if not ctx.kmajor:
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
    impl = impl or os.environ.get("HPGA_EQUI_LINEAR_IMPL") or "auto"
    if impl == "auto":
        return "torch" if macs >= _AUTO_TORCH_MACS else "triton"
    if impl not in _IMPLS:
        raise ValueError(f"impl must be one of {_IMPLS} or 'auto', got {impl!r}")
    return impl


def default_precision(dtype: torch.dtype, device: torch.device) -> str:
    """``tl.dot`` input precision for fp32 inputs: ``HPGA_FP32_PRECISION`` if set, else TF32 on a
    CUDA device only when ``torch.backends.cuda.matmul.allow_tf32`` is on, else exact ``ieee``.
    (bf16/fp16 inputs use tensor cores regardless; the interpreter always runs ``ieee``.)"""
    env = os.environ.get("HPGA_FP32_PRECISION")
    if env:
        if env not in _PRECISIONS:
            raise ValueError(f"HPGA_FP32_PRECISION must be one of {_PRECISIONS}, got {env!r}")
        return env
    if (
        dtype == torch.float32
        and device.type == "cuda"
        and not _INTERPRET
        and torch.backends.cuda.matmul.allow_tf32
    ):
        return "tf32"
    return "ieee"


def _triton_precision(precision: str | None, x: torch.Tensor) -> str:
    prec = precision or default_precision(x.dtype, x.device)
    if prec not in _PRECISIONS:
        raise ValueError(f"precision must be one of {_PRECISIONS}, got {prec!r}")
    if x.dtype != torch.float32 and not _INTERPRET:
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
    impl : "auto" (default; by multiply-adds, see ``_AUTO_TORCH_MACS``), "triton", "torch"
        (``torch.addmm`` on the cached folded weight) or "blade" (`equi_linear_blade`:
        16-blade batched GEMMs, no folded weight); default from ``HPGA_EQUI_LINEAR_IMPL``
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
    if impl == "blade":
        mv, s_out = equi_linear_blade(
            x, s, coeffs, bias, w_s2mv, w_mv2s, w_s2s, b_s,
            precision=_triton_precision(precision, x),
        )
        if residual is not None:
            mv = mv + residual[0]
            s_out = None if s_out is None else s_out + residual[1]
        return mv, s_out
    # torch: autograd runs through the fold; triton: the GEMM's backward returns the parameter
    # gradients itself, so the cache holds a plain tensor.
    folded = cached_fold_equi_linear_weight(
        coeffs, None, w_s2mv, w_mv2s, w_s2s, None, dtype=x.dtype, differentiable=impl == "torch",
        with_t=impl == "triton" and _fold_transposed(),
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
