"""The Triton GEMM kernels of the equivariant linear map (``hpga_kernels.equi_linear``, whose
module docstring describes the operand layouts): the folded GEMM (forward and input gradient),
the weight gradient through per-chunk partials, the transposing copy of the A operand, and their
autotune configs. The launchers, the autotuned forms and the shape rule are in ``equi_linear``.
"""

import triton
import triton.language as tl

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------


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
                     stride_atk, BLOCK_K: tl.constexpr):  # fmt: skip
    """``AT[K_OFF + k, rows] = SRC[rows, k]`` for ``K_LO <= k < K_HI``: part of one row block of
    a GEMM's A operand stored transposed, in a loop of its own. Stored from inside the GEMM's
    main loop instead, the A tiles left the pipelined shared-memory buffers for registers
    (offline for sm_90: less shared memory at every pipelined config), and on an H200
    ``_mm_kernel`` took 1.13 ms per PGATr step with those stores against 0.57 ms without
    (profiling/README.md, 2026-12-15 to 12-17)."""
    rk = tl.arange(0, BLOCK_K)
    rows64 = rows.to(tl.int64)
    src = src_ptr + rows64[:, None] * stride_m
    kk = K_LO + rk
    ok = row_ok[:, None] & (kk < K_HI)[None, :]
    for _ in range(K_LO, K_HI, BLOCK_K):
        kn = kk + BLOCK_K
        okn = row_ok[:, None] & (kn < K_HI)[None, :]
        a = tl.load(src + kk[None, :] * stride_k, mask=ok, other=0.0)
        tl.store(at_ptr + (K_OFF + kk)[None, :].to(tl.int64) * stride_atk + rows64[:, None], a,
                 mask=ok)  # fmt: skip
        kk = kn
        ok = okn


@triton.jit
def _copy_a_transposed(a1_ptr, s_a1m, s_a1k, K1, a2_ptr, s_a2m, s_a2k, K2, HAS_A2: tl.constexpr,
                       rows, row_ok, part, parts, at_ptr, stride_atk,
                       BLOCK_K: tl.constexpr):  # fmt: skip
    """``AT = [A1 | A2]ᵀ`` for one row block: share ``part`` of ``parts`` of the ``K1 + K2``
    columns, in whole ``BLOCK_K`` steps (a ``part`` past the last share copies nothing). The
    GEMMs give each of their ``parts`` column blocks one share: the first column block copying
    it all made the other programs wait for it at the tail of the launch."""
    share = tl.cdiv(tl.cdiv(K1 + K2, BLOCK_K), parts) * BLOCK_K
    lo = part * share
    hi = tl.minimum(lo + share, K1 + K2)
    _copy_transposed(a1_ptr, s_a1m, s_a1k, tl.minimum(lo, K1), tl.minimum(hi, K1), 0, rows,
                     row_ok, at_ptr, stride_atk, BLOCK_K)  # fmt: skip
    if HAS_A2:
        _copy_transposed(a2_ptr, s_a2m, s_a2k, tl.maximum(lo - K1, 0), tl.maximum(hi - K1, 0), K1,
                         rows, row_ok, at_ptr, stride_atk, BLOCK_K)  # fmt: skip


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
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr, GROUP_M: tl.constexpr,
):
    """C = [A1 | A2] @ B (+ bias), C split column-wise into C1 (N1 cols) and C2 (N2 cols).

    B has K1 + K2 rows: rows [0, K1) multiply A1, rows [K1, K1 + K2) multiply A2. Bias1 (if any)
    is added to columns ``j < N1`` with ``j % BIAS1_EVERY == 0`` from ``bias1[j // BIAS1_EVERY]``;
    bias2 to the C2 columns. R1 / R2 (if any; (M, N1) / (M, N2), any strides) are added to C1 /
    C2: the skip connection of a pre-norm block, without a separate add kernel.

    WRITE_AT: the programs also store their A row block, transposed, into ``AT (K1 + K2, M)``
    (row stride ``stride_atk``): the weight gradient then reads its operands contiguous along
    its reduction (the rows), as TF32 ``wgmma`` wants. They do so in a loop before the GEMM's,
    each column block its share of the columns (`_copy_a_transposed`).
    """
    N = N1 + N2
    pid = tl.program_id(0)
    num_pid_m = tl.cdiv(M, BLOCK_M)
    num_pid_n = tl.cdiv(N, BLOCK_N)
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
        _copy_a_transposed(a1_ptr, stride_a1m, stride_a1k, K1, a2_ptr, stride_a2m, stride_a2k, K2,
                           HAS_A2, rm, rm < M, pid_n, num_pid_n, at_ptr, stride_atk,
                           BLOCK_K)  # fmt: skip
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
    per PGATr step (H100, 2026-12-15). A pre-transposed (reduction-contiguous)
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
