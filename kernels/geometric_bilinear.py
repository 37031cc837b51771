"""GeometricBilinear: four equivariant projections, gp of the first two, join of the last two.

``z = equi_linear_mixed(x, s, coeffs, bias, w_s2mv)`` (4h channels) is one GEMM on the folded
weight ``W (16·in + in_s, 16·4h)`` of `kernels._fold` (cached per weight version); then
``out[c] = gp(z[c], z[h + c])`` for c < h and ``out[h + c] = r · join(z[2h + c], z[3h + c])``.

Pair order. Output channel c2 ∈ [0, 2h) multiplies z channels ``lo(c2) = c2 + h·[c2 ≥ h]`` and
``lo(c2) + h``. The kernels compute this index arithmetically, so W and z stay in the natural
(fold) column order and no permuted copy of the weight is needed.

Two forward paths (``fused=`` per call; by default fused below ``equi_linear._AUTO_TORCH_MACS``
multiply-adds per call, unfused above):

- fused (``_fused_fwd_kernel``): one Triton GEMM whose tile holds, for BLOCK_M rows, BLOCK_C
  output channels × (2 factors × 16 components) = BLOCK_C·32 columns of z (the B tile gathers
  those columns of W by the pair-order arithmetic); the epilogue adds the bias, splits the
  accumulator into 32 column vectors and evaluates the 192-term gp and the 81-term join in
  registers, writing only (rows, 2h, 16). When a gradient is needed it also writes z.
- unfused: ``hpga_kernels.equi_linear.equi_linear_mixed`` (cuBLAS ``addmm`` on the same folded
  weight, `UNFUSED_GEMM_IMPL`) writes z, then ``_pairs_fwd_kernel`` reads z and writes the output.

Backward (both paths): saved z -> ``_pairs_bwd_kernel`` gives grad z (gp / join backward per pair,
recomputed from z, plus per-row partials of the reference-scale gradient, reduced by a torch
sum). Fused path: then ``[gx | gs] = gz Wᵀ`` in one launch of `equi_linear`'s GEMM kernel and
``[x | s]ᵀ gz`` with its column sums (the bias gradient) in one split-K weight-gradient pass,
un-folded straight to coeffs / w_s2mv / bias by `_fold.unfold_partials`. Unfused path: the
equi-linear layer's own backward.

Why z is saved rather than recomputed: recomputing costs in the backward a GEMM launch, a read of
x and a write + read of z — the same bytes as saving z (one extra write in the forward, one read
in the backward) plus a launch and the GEMM FLOPs; saving costs memory of 2× the output
(4h·16 floats per row), small next to the layer's other activations at these channel counts.

Bytes-moved floor (fp32, M rows, K = 16·in + in_s, N = 64h): fused forward 4·M·(K + 32h)
(+ 4·M·N to save z); unfused forward 4·M·(K + 2N + 32h). hPGA-DP shape (4096 rows, in = 16, 32
scalars, h = 8): 8.9 MB fused (17.3 MB with z), 25.7 MB unfused; large (65536 rows, in = 64,
h = 32): 0.55 GB fused (1.08 GB with z), 1.62 GB unfused. The GEMM is 2·M·K·N FLOPs (1.2 GFLOP
at the hPGA-DP shape, 142 GFLOP at the large one: compute bound there unless TF32 or bf16).
"""

from __future__ import annotations

import importlib

import torch
import triton
import triton.language as tl

from ._bilinear_generated import (
    gp_bwd_x,
    gp_bwd_y,
    gp_fwd,
    join16,
    join_bwd_x,
    join_bwd_y,
    join_fwd,
    load16,
    split32,
    store16,
)
from ._common import bucket, cdiv, check_transposed_out, dot_f32, empty, tune_bench
from ._config import INTERPRET, SINGLE_CONFIG
from ._fold import (
    cached_fold_equi_linear_weight,
    cast_weight_grads,
    unfold_equi_linear_grad,
    unfold_partials,
    weight_dtypes,
)
from ._launch import launch
from ._mv_rows import needs_i64, row_configs
from .equi_linear import (
    _copy_a_transposed,
    _launch_mm,
    _launch_wgrad,
    _pad16,
    _pick_impl,
    _triton_precision,
    default_precision,
    equi_linear_mixed,
)
from .join import REF_COMPONENT, scale_rows

# the module itself (the package's ``equi_linear`` attribute is the function of that name)
_equi_linear = importlib.import_module(f"{__package__}.equi_linear")

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------


# The default path (``fused=None``): fused below equi_linear's cuBLAS threshold of multiply-adds
# per call, unfused above it. The fused GEMM is a Triton GEMM like equi_linear's, which cuBLAS
# beats at large sizes; on an H100 the fused forward of the P-GATr-only denoiser (16384 rows x
# 1152 -> 4096, 77 GMAC) ran at 52 TFLOP/s in TF32, 2.95 ms per call, and the unfused path took
# that step from 107 to 92 ms (profiling/README.md, 2026-12-15).
UNFUSED_GEMM_IMPL = "torch"  # the unfused path's projection GEMM: cuBLAS on the folded weight
LOAD_TILE = True  # row load strategy of the pair kernels (see geometric_product.LOAD_TILE)


def _gcfg(bm, bc, bk, warps, stages):
    return triton.Config(
        {"BLOCK_M": bm, "BLOCK_C": bc, "BLOCK_K": bk}, num_warps=warps, num_stages=stages
    )


# BLOCK_C output channels -> BLOCK_C·32 accumulator columns. Register budget: the epilogue holds
# 32 inputs + 32 products per (row, channel), so BLOCK_M·BLOCK_C ≤ 256 per 4 warps.
_GEMM_CONFIGS = [
    _gcfg(64, 2, 32, 4, 3),
    _gcfg(64, 4, 32, 8, 3),
    _gcfg(128, 2, 32, 8, 3),
    _gcfg(32, 4, 32, 4, 3),
    _gcfg(64, 1, 64, 4, 3),
    _gcfg(128, 1, 32, 4, 4),
    _gcfg(32, 2, 64, 4, 4),
]
# BLOCK_C = 4 so that CPU tests cover channel blocks padded past 2h and straddling gp | join
_GEMM_CONFIGS_INTERPRET = [_gcfg(32, 4, 32, 4, 1)]

_PAIR_CONFIGS = row_configs(blocks=(64, 128, 256, 512))

# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@triton.autotune(
    configs=_GEMM_CONFIGS_INTERPRET if INTERPRET else _GEMM_CONFIGS[: 1 if SINGLE_CONFIG else None],
    key=["M_BUCKET", "K1", "K2", "H", "SAVE_Z"],
    do_bench=tune_bench,
)
@triton.jit
def _fused_fwd_kernel(
    x_ptr, s_ptr, w_ptr, b_ptr, r_ptr, o_ptr, z_ptr, at_ptr,
    M, M_BUCKET, K1, K2, H, sxm, ssm, swk, swn, sr, RDIV, sat,
    HAS_S: tl.constexpr, HAS_BIAS: tl.constexpr, SAVE_Z: tl.constexpr, WRITE_AT: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr, I64: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_K: tl.constexpr,
):  # fmt: skip
    """out[rows, c2] = gp | r·join of the two pair factors of ``[x | s] @ W + b``, in-register.

    WRITE_AT: the programs also store their [x | s] rows, transposed, into ``AT (K1 + K2, M)``
    (row stride ``sat``) for the k-major weight gradient (see `equi_linear`), each channel
    block its share of the columns, as in `equi_linear._mm_kernel`."""
    BN: tl.constexpr = BLOCK_C * 32
    BR: tl.constexpr = BLOCK_M * BLOCK_C
    pid_m = tl.program_id(0)
    pid_c = tl.program_id(1)
    if I64:
        rows = pid_m.to(tl.int64) * BLOCK_M + tl.arange(0, BLOCK_M)
    else:
        rows = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    rmask = rows < M
    # accumulator column j -> (pair channel c2, factor f, component m) -> z / W column
    j = tl.arange(0, BN)
    c2 = pid_c * BLOCK_C + j // 32
    zc = c2 + ((j // 16) % 2) * H + tl.where(c2 >= H, H, 0)
    ncol = zc * 16 + j % 16
    cmask = c2 < 2 * H
    ak = tl.arange(0, BLOCK_K)

    acc = tl.zeros((BLOCK_M, BN), dtype=tl.float32)
    if WRITE_AT:
        n_c = tl.cdiv(2 * H, BLOCK_C)
        _copy_a_transposed(x_ptr, sxm, 1, K1, s_ptr, ssm, 1, K2, HAS_S, rows, rmask, pid_c,
                           n_c, at_ptr, sat, BLOCK_K)  # fmt: skip
    for k0 in range(0, K1, BLOCK_K):
        kk = k0 + ak
        kmask = kk < K1
        a = tl.load(
            x_ptr + rows[:, None] * sxm + kk[None, :],
            mask=rmask[:, None] & kmask[None, :], other=0.0,
        )  # fmt: skip
        b = tl.load(
            w_ptr + kk[:, None] * swk + ncol[None, :] * swn,
            mask=kmask[:, None] & cmask[None, :], other=0.0,
        )  # fmt: skip
        if DOT_F32:
            a = a.to(tl.float32)
            b = b.to(tl.float32)
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
    if HAS_S:
        for k0 in range(0, K2, BLOCK_K):
            kk = k0 + ak
            kmask = kk < K2
            a = tl.load(
                s_ptr + rows[:, None] * ssm + kk[None, :],
                mask=rmask[:, None] & kmask[None, :], other=0.0,
            )  # fmt: skip
            b = tl.load(
                w_ptr + (K1 + kk)[:, None] * swk + ncol[None, :] * swn,
                mask=kmask[:, None] & cmask[None, :], other=0.0,
            )  # fmt: skip
            if DOT_F32:
                a = a.to(tl.float32)
                b = b.to(tl.float32)
            acc = tl.dot(a, b, acc, input_precision=PRECISION)
    if HAS_BIAS:
        # the raw (4h,) bias, on component 0 of each projection channel (no folded copy)
        on0 = cmask & ((ncol % 16) == 0)
        acc += tl.load(b_ptr + ncol // 16, mask=on0, other=0.0).to(tl.float32)[None, :]
    if SAVE_Z:
        tl.store(
            z_ptr + rows[:, None] * (64 * H) + ncol[None, :],
            acc.to(z_ptr.dtype.element_ty),
            mask=rmask[:, None] & cmask[None, :],
        )

    # Epilogue: one (row, channel) pair per element of the flattened [BLOCK_M·BLOCK_C] vectors.
    (
        l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
    ) = split32(tl.reshape(acc, (BR, 32)), BR)  # fmt: skip
    (p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14, p15) = gp_fwd(
        l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
    )  # fmt: skip
    (q0, q1, q2, q3, q4, q5, q6, q7, q8, q9, q10, q11, q12, q13, q14, q15) = join_fwd(
        l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
    )  # fmt: skip
    # one scale per group of RDIV rows (the block's reference is per sequence)
    sc = tl.load(r_ptr + (rows // RDIV) * sr, mask=rmask, other=0.0).to(tl.float32)
    sc = tl.reshape(tl.broadcast_to(sc[:, None], (BLOCK_M, BLOCK_C)), (BR,))
    ch = pid_c * BLOCK_C + tl.arange(0, BLOCK_C)
    is_gp = tl.reshape(tl.broadcast_to((ch < H)[None, :], (BLOCK_M, BLOCK_C)), (BR,))
    out = join16(
        tl.where(is_gp, p0, sc * q0), tl.where(is_gp, p1, sc * q1),
        tl.where(is_gp, p2, sc * q2), tl.where(is_gp, p3, sc * q3),
        tl.where(is_gp, p4, sc * q4), tl.where(is_gp, p5, sc * q5),
        tl.where(is_gp, p6, sc * q6), tl.where(is_gp, p7, sc * q7),
        tl.where(is_gp, p8, sc * q8), tl.where(is_gp, p9, sc * q9),
        tl.where(is_gp, p10, sc * q10), tl.where(is_gp, p11, sc * q11),
        tl.where(is_gp, p12, sc * q12), tl.where(is_gp, p13, sc * q13),
        tl.where(is_gp, p14, sc * q14), tl.where(is_gp, p15, sc * q15),
        BR,
    )  # fmt: skip
    out = tl.reshape(out, (BLOCK_M, BLOCK_C * 16))
    oc = pid_c * (BLOCK_C * 16) + tl.arange(0, BLOCK_C * 16)
    tl.store(
        o_ptr + rows[:, None] * (32 * H) + oc[None, :],
        out.to(o_ptr.dtype.element_ty),
        mask=rmask[:, None] & (oc < 32 * H)[None, :],
    )


@triton.autotune(configs=_PAIR_CONFIGS, key=["M_BUCKET", "H", "TILE"], do_bench=tune_bench)
@triton.jit
def _pairs_fwd_kernel(
    z_ptr, r_ptr, o_ptr, M, M_BUCKET, H, szm, sr, RDIV,
    TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """out[rows, c2] from z (rows, 4h, 16): one pair channel c2 = program_id(1) per program."""
    pid = tl.program_id(0)
    c2 = tl.program_id(1)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    mask = rows < M
    lo = tl.where(c2 >= H, c2 + H, c2)
    (l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15) = load16(
        z_ptr + lo * 16, rows, mask, szm, 1, BLOCK, TILE
    )
    (r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15) = load16(
        z_ptr + (lo + H) * 16, rows, mask, szm, 1, BLOCK, TILE
    )
    if c2 < H:
        (o0, o1, o2, o3, o4, o5, o6, o7, o8, o9, o10, o11, o12, o13, o14, o15) = gp_fwd(
            l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
            r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
        )  # fmt: skip
    else:
        sc = tl.load(r_ptr + (rows // RDIV) * sr, mask=mask, other=0.0).to(tl.float32)
        (o0, o1, o2, o3, o4, o5, o6, o7, o8, o9, o10, o11, o12, o13, o14, o15) = join_fwd(
            l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
            r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
        )  # fmt: skip
        o0, o1, o2, o3 = sc * o0, sc * o1, sc * o2, sc * o3
        o4, o5, o6, o7 = sc * o4, sc * o5, sc * o6, sc * o7
        o8, o9, o10, o11 = sc * o8, sc * o9, sc * o10, sc * o11
        o12, o13, o14, o15 = sc * o12, sc * o13, sc * o14, sc * o15
    store16(
        o_ptr + c2 * 16, rows, mask, 32 * H, 1,
        o0, o1, o2, o3, o4, o5, o6, o7, o8, o9, o10, o11, o12, o13, o14, o15,
        BLOCK, TILE,
    )  # fmt: skip


@triton.autotune(
    configs=_PAIR_CONFIGS,
    key=["M_BUCKET", "H", "NEED_R", "TILE"],
    do_bench=tune_bench,
)
@triton.jit
def _pairs_bwd_kernel(
    z_ptr, r_ptr, g_ptr, gz_ptr, gr_ptr, M, M_BUCKET, H, szm, sr, RDIV, sgm, sgc,
    NEED_R: tl.constexpr, TILE: tl.constexpr, I64: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    """grad z (rows, 4h, 16) of one pair channel per program, and the scale partials (h, rows)."""
    pid = tl.program_id(0)
    c2 = tl.program_id(1)
    if I64:
        rows = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        rows = pid * BLOCK + tl.arange(0, BLOCK)
    mask = rows < M
    lo = tl.where(c2 >= H, c2 + H, c2)
    (g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15) = load16(
        g_ptr + c2 * 16 * sgc, rows, mask, sgm, sgc, BLOCK, TILE
    )
    (l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15) = load16(
        z_ptr + lo * 16, rows, mask, szm, 1, BLOCK, TILE
    )
    (r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15) = load16(
        z_ptr + (lo + H) * 16, rows, mask, szm, 1, BLOCK, TILE
    )
    if c2 < H:
        (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15) = gp_bwd_x(
            r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
        (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15) = gp_bwd_y(
            l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
    else:
        sc = tl.load(r_ptr + (rows // RDIV) * sr, mask=mask, other=0.0).to(tl.float32)
        (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15) = join_bwd_x(
            r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
        (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15) = join_bwd_y(
            l0, l1, l2, l3, l4, l5, l6, l7, l8, l9, l10, l11, l12, l13, l14, l15,
            g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15,
        )  # fmt: skip
        if NEED_R:
            # Σ_o g[o]·J[o] = Σ_j l[j]·Jx(g)[j] (bilinearity): 16 FMAs, no forward recompute
            part = (
                l0 * a0 + l1 * a1 + l2 * a2 + l3 * a3 + l4 * a4 + l5 * a5 + l6 * a6 + l7 * a7
                + l8 * a8 + l9 * a9 + l10 * a10 + l11 * a11 + l12 * a12 + l13 * a13
                + l14 * a14 + l15 * a15
            )
            tl.store(gr_ptr + (c2 - H) * M + rows, part, mask=mask)
        a0, a1, a2, a3 = sc * a0, sc * a1, sc * a2, sc * a3
        a4, a5, a6, a7 = sc * a4, sc * a5, sc * a6, sc * a7
        a8, a9, a10, a11 = sc * a8, sc * a9, sc * a10, sc * a11
        a12, a13, a14, a15 = sc * a12, sc * a13, sc * a14, sc * a15
        b0, b1, b2, b3 = sc * b0, sc * b1, sc * b2, sc * b3
        b4, b5, b6, b7 = sc * b4, sc * b5, sc * b6, sc * b7
        b8, b9, b10, b11 = sc * b8, sc * b9, sc * b10, sc * b11
        b12, b13, b14, b15 = sc * b12, sc * b13, sc * b14, sc * b15
    store16(
        gz_ptr + lo * 16, rows, mask, 64 * H, 1,
        a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15,
        BLOCK, TILE,
    )  # fmt: skip
    store16(
        gz_ptr + (lo + H) * 16, rows, mask, 64 * H, 1,
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13, b14, b15,
        BLOCK, TILE,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _precision(dtype: torch.dtype, device: torch.device) -> str:
    return default_precision(dtype, device)


def fused_forward(
    x2, s2, w, bias, r1, h: int, save_z: bool, precision: str | None = None, rdiv: int = 1,
    at_out=None,
):
    """``out (M, 32h)`` and, if ``save_z``, ``z (M, 64h)`` of the fused GEMM + gp/join
    (``bias (4h,)`` or None: on component 0 of each projection channel; ``r1 (M / rdiv,)``:
    one join scale per group of rdiv rows). ``at_out`` ((K1 + K2, ≥ M), unit column stride)
    receives ``[x2 | s2]ᵀ``."""
    m, k1 = x2.shape
    k2 = 0 if s2 is None else s2.shape[1]
    out = empty((m, 32 * h), x2.device, x2.dtype)
    z = empty((m, 64 * h), x2.device, x2.dtype) if save_z else None
    if m == 0:
        return out, z
    # W (K, N) through its strides: Wᵀ (N, K) storage read transposed (the reduction dimension
    # contiguous, which TF32 wgmma wants; see equi_linear)
    if w.stride(0) != 1 and w.stride(1) != 1:
        w = w.contiguous()
    precision = precision or _precision(x2.dtype, x2.device)
    i64 = needs_i64(m, x2.stride(0), 64 * h, r1.stride(0))

    def grid(meta):
        return (cdiv(m, meta["BLOCK_M"]), cdiv(2 * h, meta["BLOCK_C"]))

    check_transposed_out(at_out, k1 + k2, m)
    launch(_fused_fwd_kernel, grid,
        x2, x2 if s2 is None else s2, w, w if bias is None else bias, r1, out,
        out if z is None else z, out if at_out is None else at_out,
        m, bucket(m), k1, k2, h, x2.stride(0), 0 if s2 is None else s2.stride(0),
        w.stride(0), w.stride(1), r1.stride(0), rdiv, 0 if at_out is None else at_out.stride(0),
        HAS_S=s2 is not None, HAS_BIAS=bias is not None, SAVE_Z=save_z,
        WRITE_AT=at_out is not None,
        PRECISION=precision, DOT_F32=dot_f32(x2.dtype), I64=i64,
    )  # fmt: skip
    return out, z


def pairs_forward(z2, r1, h: int, tile: bool | None = None, rdiv: int = 1):
    """``out (M, 32h)`` from the projections ``z2 (M, 64h)`` (component stride 1)."""
    m = z2.shape[0]
    out = empty((m, 32 * h), z2.device, z2.dtype)
    if m == 0:
        return out
    tile = LOAD_TILE if tile is None else tile

    def grid(meta):
        return (cdiv(m, meta["BLOCK"]), 2 * h)

    launch(_pairs_fwd_kernel, grid,
        z2, r1, out, m, bucket(m), h, z2.stride(0), r1.stride(0), rdiv,
        TILE=tile, I64=needs_i64(m, z2.stride(0), 64 * h, r1.stride(0)),
    )  # fmt: skip
    return out


def pairs_backward(z2, r1, g2, h: int, need_r: bool, tile: bool | None = None, rdiv: int = 1):
    """``(gz (M, 64h), gr (h, M) float32 partials or None)`` from ``g2 (M, 32h)``."""
    m = z2.shape[0]
    gz = empty((m, 64 * h), z2.device, z2.dtype)
    gr = empty((h, m), z2.device, torch.float32) if need_r else None
    if m == 0:
        return gz, gr
    tile = LOAD_TILE if tile is None else tile

    def grid(meta):
        return (cdiv(m, meta["BLOCK"]), 2 * h)

    launch(_pairs_bwd_kernel, grid,
        z2, r1, g2, gz, gz if gr is None else gr, m, bucket(m), h,
        z2.stride(0), r1.stride(0), rdiv, g2.stride(0), g2.stride(1),
        NEED_R=need_r, TILE=tile,
        I64=needs_i64(m, z2.stride(0), g2.stride(0), 64 * h, r1.stride(0)),
    )  # fmt: skip
    return gz, gr


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------


def _sum_scale_partials(gr, rdiv: int, dtype):
    """The join scales' gradient (M / rdiv,) from the (h, M) per-row partials, in one sum."""
    if rdiv > 1:
        return gr.view(gr.shape[0], -1, rdiv).sum((0, 2)).to(dtype)
    return gr.sum(0).to(dtype)


def scale_groups(reference: torch.Tensor, batch: torch.Size):
    """``(r1, rdiv)``: ``reference[..., 14]`` as one scale per group of ``rdiv`` consecutive rows of
    ``batch``. A per-sequence reference (..., 1, 16) of a (..., N) batch stays a view with
    rdiv = N (no broadcast copy, one gradient sum); any other shape goes through ``scale_rows``."""
    r = reference[..., REF_COMPONENT]
    if len(batch) >= 1 and batch[-1] > 1 and tuple(r.shape) == (*batch[:-1], 1):
        return r.reshape(-1), batch[-1]
    return scale_rows(reference, batch), 1


class PairsFunction(torch.autograd.Function):
    """``out = [gp(z_l, z_r) | r·join(z_l, z_r)]`` over pair channels of ``z2 (M, 64h)``."""

    @staticmethod
    def forward(ctx, z2, r1, h: int, rdiv: int = 1):
        if z2.stride(1) != 1:
            z2 = z2.contiguous()
        ctx.save_for_backward(z2, r1)
        ctx.h, ctx.tile, ctx.rdiv = h, LOAD_TILE, rdiv
        return pairs_forward(z2, r1, h, ctx.tile, rdiv)

    @staticmethod
    def backward(ctx, g):
        z2, r1 = ctx.saved_tensors
        need_z, need_r = ctx.needs_input_grad[:2]
        gz, gr = pairs_backward(z2, r1, g.to(z2.dtype), ctx.h, need_r, ctx.tile, ctx.rdiv)
        gr1 = _sum_scale_partials(gr, ctx.rdiv, r1.dtype) if need_r else None
        return (gz if need_z else None), gr1, None, None


class FusedBilinearFunction(torch.autograd.Function):
    """Fused GEMM + gp/join forward on the folded weight W (no autograd history); backward
    through the saved projections z, returning the raw weights' gradients itself.

    (x2 (M, 16·in), s2 (M, in_s) | None, coeffs, w_s2mv, bias, r1, W, h, dims) -> out."""

    @staticmethod
    def forward(ctx, x2, s2, coeffs, w_s2mv, bias, r1, w, h: int, dims, rdiv, wt):
        # forward runs under no_grad: ask autograd whether a backward can follow
        save_z = any(ctx.needs_input_grad[:6])
        b = None if bias is None else bias.to(x2.dtype)
        # wt: Wᵀ stored (N, K); its .T is W (K, N) with the reduction dimension contiguous
        wf = wt.T
        m, k1 = x2.shape
        k2 = 0 if s2 is None else s2.shape[1]
        # k-major weight gradient (triton backward only): [x | s]ᵀ saved in place of x and s
        kmajor = (m > 0 and any(ctx.needs_input_grad[2:5])
                  and _pick_impl(None, m * (k1 + k2) * 64 * h) != "torch")  # fmt: skip
        xt = empty((k1 + k2, _pad16(m)), x2.device, x2.dtype) if kmajor else None
        out, z = fused_forward(x2, s2, wf, b, r1, h, save_z=save_z, rdiv=rdiv, at_out=xt)
        if kmajor:
            ctx.save_for_backward(xt, None, w, z, r1)
        else:
            ctx.save_for_backward(x2, s2, w, z, r1)
        ctx.kmajor, ctx.m, ctx.k12 = kmajor, m, (k1, k2)
        ctx.h, ctx.tile, ctx.dims, ctx.rdiv = h, LOAD_TILE, dims, rdiv
        ctx.wdtypes = weight_dtypes(coeffs, w_s2mv, bias)
        return out

    @staticmethod
    def backward(ctx, g):
        x2, s2, w, z, r1 = ctx.saved_tensors  # under ctx.kmajor: ([x | s]ᵀ, None, ...)
        need_x, need_s, need_c, need_w, need_b, need_r = ctx.needs_input_grad[:6]
        dims, m, (k1, k2) = ctx.dims, ctx.m, ctx.k12
        gz, gr = pairs_backward(z, r1, g.to(z.dtype), ctx.h, need_r, ctx.tile, ctx.rdiv)
        n = gz.shape[1]
        need_gi = need_x or (need_s and k2 > 0)
        need_wg = need_c or need_w or need_b
        gx = gs = dc = dw = db = None
        if _pick_impl(None, m * (k1 + k2) * n) == "torch":  # (never under ctx.kmajor)
            # large GEMMs: cuBLAS (the rule and threshold of equi_linear's "auto")
            if need_gi:
                gxs = gz @ w.T
                gx, gs = gxs[:, :k1], (gxs[:, k1:] if s2 is not None else None)
            if need_wg:
                dwf = x2.T @ gz if s2 is None else torch.cat([x2.T @ gz, s2.T @ gz], dim=0)
                dc, dw, _, _ = unfold_equi_linear_grad(dwf, dims, (need_c, need_w, False, False))
                db = gz[:, ::16].sum(0) if need_b else None
        else:
            prec = _triton_precision(None, x2)
            # k-major: the input-gradient GEMM also writes gzᵀ for the weight gradient
            gzt = empty((n, _pad16(m)), gz.device, gz.dtype) if ctx.kmajor and need_gi else None
            if need_gi:
                # [gx | gs] = gz @ Wᵀ in one launch (W read transposed through its strides)
                gx, gs = _launch_mm(gz, None, w, k1, k2, n, 0, (w.stride(1), w.stride(0)),
                                    precision=prec, at_out=gzt)  # fmt: skip
            if need_wg:
                # [x | s]ᵀ gz and its column sums through per-chunk partials, then the un-fold
                if ctx.kmajor:
                    g2 = gz if gzt is None else gzt[:, :m].T
                    part = _launch_wgrad(x2[:, :m].T, None, g2, None, k1 + k2, 0, n, 0,
                                         precision=prec)  # fmt: skip
                else:
                    part = _launch_wgrad(x2, s2, gz, None, k1, k2, n, 0, precision=prec)
                dc, dw, _, _, db, _ = unfold_partials(part, dims)
        grads = cast_weight_grads((dc, dw, db), ctx.wdtypes, (need_c, need_w, need_b))
        gr1 = _sum_scale_partials(gr, ctx.rdiv, r1.dtype) if need_r else None
        return (gx if need_x else None, gs if need_s else None, *grads, gr1, None, None, None, None,
                None)


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def geometric_bilinear(
    x: torch.Tensor,
    s: torch.Tensor | None,
    coeffs: torch.Tensor,
    reference: torch.Tensor,
    bias: torch.Tensor | None = None,
    w_s2mv: torch.Tensor | None = None,
    *,
    fused: bool | None = None,
) -> torch.Tensor:
    """Four equivariant projections; geometric product of the first two, join of the last two.

    Same math as ``hpga_fast.pga.layers.geometric_bilinear``.

    Parameters
    ----------
    x : (..., in, 16)
        float32 / bfloat16 / float16.
    s : (..., in_s) or None
        Scalar channels (used only with ``w_s2mv``; broadcast to x's leading dims).
    coeffs : (4h, in, 9)
        Channels [0:h] / [h:2h] the gp's left / right factors, [2h:3h] / [3h:4h] the join's.
    reference : (..., 16)
        Broadcastable to ``x[..., 0, :]``; its e123 component scales the join.
    bias : (4h,) or None
        On component 0 of each projection.
    w_s2mv : (4h, in_s) or None
    fused : bool or None
        True: GEMM with gp/join in its epilogue (one Triton kernel); False: cuBLAS GEMM on the
        folded weight, then the gp/join pair kernel. None (the default): fused below
        ``equi_linear``'s cuBLAS threshold of multiply-adds per call.

    Returns
    -------
    (..., 2h, 16)
        ``cat(gp(l, r), join(jl, jr, reference))`` over channels, in x.dtype. Differentiable in
        x, s, coeffs, reference, bias and w_s2mv.
    """
    if x.ndim < 2 or x.shape[-1] != 16:
        raise ValueError(f"x must have shape (..., in, 16), got {tuple(x.shape)}")
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9 or coeffs.shape[0] % 4:
        raise ValueError(f"coeffs must have shape (4h, in, 9), got {tuple(coeffs.shape)}")
    if x.shape[-2] != coeffs.shape[1]:
        raise ValueError(
            f"x must have shape (..., {coeffs.shape[1]}, 16) to match coeffs "
            f"{tuple(coeffs.shape)}, got {tuple(x.shape)}"
        )
    if x.dtype not in (torch.float32, torch.bfloat16, torch.float16):
        raise TypeError(f"the triton geometric_bilinear takes fp32/bf16/fp16 x, got {x.dtype}")
    if reference.ndim < 1 or reference.shape[-1] != 16:
        raise ValueError(f"reference must have shape (..., 16), got {tuple(reference.shape)}")
    h = coeffs.shape[0] // 4
    lead = x.shape[:-2]
    m = 1
    for d in lead:
        m *= d
    if fused is None:
        k = 16 * coeffs.shape[1] + (0 if s is None or w_s2mv is None else w_s2mv.shape[1])
        # read through the module: one threshold for both ops (tests patch it there)
        fused = m * k * 64 * h < _equi_linear._AUTO_TORCH_MACS
    r1, rdiv = scale_groups(reference, lead)
    if s is None:
        w_s2mv = None
    if not fused:
        z, _ = equi_linear_mixed(x, s, coeffs, bias, w_s2mv, impl=UNFUSED_GEMM_IMPL)
        out = PairsFunction.apply(z.reshape(m, 64 * h), r1, h, rdiv)
        return out.view(*lead, 2 * h, 16)
    x2 = x.reshape(m, 16 * coeffs.shape[1])
    s2 = None
    if w_s2mv is not None:
        if s.shape[-1] != w_s2mv.shape[1]:
            raise ValueError(f"s must have shape (..., {w_s2mv.shape[1]}), got {tuple(s.shape)}")
        s2 = s.to(x.dtype).expand(*lead, s.shape[-1]).reshape(m, s.shape[-1])
    # the weight is folded without autograd history: the backward returns the raw weights'
    # gradients itself (one wgrad pass + one un-fold launch)
    folded = cached_fold_equi_linear_weight(
        coeffs, None, w_s2mv, dtype=x.dtype, differentiable=False, with_t=True
    )
    out = FusedBilinearFunction.apply(
        x2, s2, coeffs, w_s2mv, bias, r1, folded.weight, h, folded.dims, rdiv, folded.weight_t
    )
    return out.view(*lead, 2 * h, 16)
