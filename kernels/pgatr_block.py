"""One P-GATr block, forward and backward, as one Triton kernel each (one program per sequence).

The reference is ``hpga_fast.pga.layers.pgatr_block``: a pre-norm block ``x + Attn(Norm(x))``,
then ``x + Lin(GELU(Bilinear(Norm(x))))``, with the join's reference computed from the block's
input (what ``PGATrBlock`` does when it is given no reference). At hPGA-DP sizes (16 tokens, 16
multivector and 32 scalar channels) the per-op path makes ≈ 36 launches per block for a few µs of
work each; here the forward is one launch and the backward one launch plus one reduction (the
sum of the per-sequence weight gradients).

Layout
------
(The stages' ``@triton.jit`` helpers are in ``_block_stages.py``.) A program owns one
sequence (``N ≤ MAX_TOKENS`` tokens, padded to ``NP`` ≥ 16 rows) and runs the
block's stages in order with a CTA barrier between them. Stage outputs go to the program's own
slice of a workspace, **blade-major** ``(16, NP, W)`` per multivector tensor (W the channel count
padded to a power of two ≥ 16), so that every stage reads one component of every channel as a
contiguous ``(NP, W)`` tile. In that form an equi-linear layer is, per output component m, one
``(NP, in) @ (in, out)`` dot with the coefficients of m's grade map plus, for components with
e0, one with the e0-map from the source component: the 9-map coefficients are read as they are,
no folded weight is built (no fold launch; 16–24 small dots instead of one dense GEMM with 90 %
structural zeros). The forward's workspace is kept for the backward (nothing is recomputed); it
is 4 bytes × ``workspace_floats`` per sequence: 0.32 MB for a 16-token hPGA-DP block, 1.34 MB
for Stack's 48-token decoder block (64-token tiles), plus a backward workspace of about the same
size while the backward runs. It is written and read by the same SM, so much of it stays in L2.
Gp / join and attention run in chunks of 16 tokens (query rows), so that their tiles do not grow
with the sequence.

Why a workspace and not registers: Triton register tensors cannot be sliced, and every stage needs
a different split of the previous one (per head, per component, per gp/join factor); a block's
state (≈ 80 K floats for one 16-token sequence) does not fit one program's registers either.

Measured on an H100 (2026-12-21, profiling/README.md): 4 blocks of 256 × 16 tokens take 2.41 ms
captured against the per-op kernels' 2.06 ms (the backward kernel alone 1.74 ms: one program per
sequence runs its ≈ 250 stage-loop iterations one after another through L2, latency-bound at the
1–2 CTAs an SM holds), and 7.59 ms eager against 29.80 ms. Hence ``train.fused_blocks`` is off
by default (training steps are captured by default) and pays off in eager steps. With TF32 dots
the 64-row tiles were wrong (see ``TF32_MAX_TOKENS``).

Backward: the stages in reverse, input gradients through the workspace; weight gradients are
per-program dots ``dyᵀ x``, each program storing its sequence's into its own row of a
``(B, gradient floats)`` buffer (≈ 0.2 MB per sequence at hPGA-DP sizes), summed over the batch
by one torch reduction and cast to the weights' dtypes. Why not atomic adds into one buffer:
their order varies between runs, so the weight gradients would differ in the last bits from run
to run; this way a step is reproducible, at the cost of that buffer's write and read. The
multi-query case sums dK / dV over the heads of a kv group inside the program.

When it applies (`fits`): scalars present, ``N ≤ MAX_TOKENS``, channel counts ≤ ``MAX_CHANNELS``
(the widest tile, the bilinear's 4C projection, then has at most 4·MAX_CHANNELS columns), the
reference computed inside. Otherwise ``PGATrBlock`` runs the per-op kernels.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch
import triton
import triton.language as tl

from hpga_fast.pga.layers import NORM_EPS

from ._block_stages import (
    _attn_bwd,
    _attn_fwd,
    _el_bwd,
    _el_fwd,
    _gelu_bwd,
    _gelu_fwd,
    _ln_bwd,
    _ln_fwd,
    _pairs_bwd,
    _pairs_fwd,
    _ref_of,
)
from ._common import empty
from ._config import INTERPRET
from ._launch import launch
from .equi_linear import default_precision

__all__ = ["BlockShape", "fits", "pgatr_block", "workspace_floats"]

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

# The fused path's limits: tokens per sequence and multivector / scalar channels per token.
# Why these: the attention holds (NP, NP) logits per head and the equi-linear stages (NP, 4C)
# tiles; 64 tokens covers hPGA-DP's decoders (16 steps × up to 3 slots on Stack), and wider
# blocks (the P-GATr-only denoiser, 64 channels) keep the per-op kernels, which tile rows and
# channels across programs.
MAX_TOKENS = 64
MAX_CHANNELS = 16
MAX_S_CHANNELS = 64
# 4 warps; the backward at 64-token tiles 8 (ptxas, sm_90, TF32, Triton 3.9, hPGA-DP's Stack
# decoder block of 48 tokens: 772 B of spill loads per thread at 4 warps, 252 B at 8;
# profiling/README.md has the table)
NUM_WARPS = 4

_S_LN_EPS = 1e-5  # F.layer_norm's default, which the reference's scalar norm uses


# ---------------------------------------------------------------------------------------------
# Shapes and workspace layout
# ---------------------------------------------------------------------------------------------


def _p(n: int) -> int:
    """Tile width of n channels: a power of two, at least 16 (tl.dot's smallest operand)."""
    return max(16, 1 << (n - 1).bit_length())


class BlockShape(NamedTuple):
    """Sizes of one block: tokens N, channels C / S, heads H (kv heads HK), per-head hmv / hs."""

    N: int
    C: int
    S: int
    H: int
    HK: int
    HMV: int
    HS: int


def _layout(sh: BlockShape) -> dict[str, int]:
    """Tile widths and workspace offsets (floats, per sequence) of the forward and backward."""
    np_ = _p(sh.N)
    parts = sh.H + 2 * sh.HK
    w = {
        "NP": np_, "CP": _p(sh.C), "SP": _p(sh.S), "QP": _p(parts * sh.HMV),
        "QSP": _p(parts * sh.HS), "OP": _p(sh.H * sh.HMV), "OSP": _p(sh.H * sh.HS),
        "HP": _p(sh.HMV), "HSP": _p(sh.HS), "ZP": _p(4 * sh.C), "YP": _p(2 * sh.C),
        "YSP": _p(2 * sh.S),
    }  # fmt: skip
    mv = lambda width: 16 * np_ * width  # noqa: E731
    fwd = [("XN1", mv(w["CP"])), ("SN1", np_ * w["SP"]), ("QKV", mv(w["QP"])),
           ("QKVS", np_ * w["QSP"]), ("PA", sh.H * np_ * np_), ("O", mv(w["OP"])),
           ("OS", np_ * w["OSP"]), ("X2", mv(w["CP"])), ("S2", np_ * w["SP"]),
           ("XN2", mv(w["CP"])), ("SN2", np_ * w["SP"]), ("Z", mv(w["ZP"])),
           ("PR", mv(w["YP"])), ("Y", mv(w["YP"])), ("YS", np_ * w["YSP"]),
           ("G", mv(w["YP"])), ("GS", np_ * w["YSP"])]  # fmt: skip
    bwd = [("DG", mv(w["YP"])), ("DGS", np_ * w["YSP"]), ("DPR", mv(w["YP"])),
           ("DSN2", np_ * w["SP"]), ("DZ", mv(w["ZP"])), ("DXN2", mv(w["CP"])),
           ("DX2", mv(w["CP"])), ("DS2", np_ * w["SP"]), ("DO", mv(w["OP"])),
           ("DOS", np_ * w["OSP"]), ("DSA", sh.H * np_ * np_), ("DQKV", mv(w["QP"])),
           ("DQKVS", np_ * w["QSP"]), ("DXN1", mv(w["CP"])), ("DSN1", np_ * w["SP"])]  # fmt: skip
    for prefix, regions in (("F_", fwd), ("B_", bwd)):
        off = 0
        for name, size in regions:
            w[prefix + name] = off
            off += size
        w[prefix + "SIZE"] = off
    return w


def workspace_floats(sh: BlockShape) -> tuple[int, int]:
    """Floats per sequence of the forward workspace (kept for the backward) and the backward's."""
    lay = _layout(sh)
    return lay["F_SIZE"], lay["B_SIZE"]


def fits(sh: BlockShape) -> bool:
    """Whether the fused kernels take this block (see the module docstring)."""
    return (
        1 <= sh.N <= MAX_TOKENS and 1 <= sh.C <= MAX_CHANNELS and 1 <= sh.S <= MAX_S_CHANNELS
        and sh.HK in (1, sh.H) and sh.H * sh.HMV <= 4 * MAX_CHANNELS
        and sh.HMV <= MAX_CHANNELS and sh.HS <= MAX_S_CHANNELS
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Forward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _block_fwd_kernel(
    x_ptr, s_ptr, y_ptr, ys_ptr, ws_ptr,
    wq, bq, q_s2mv, q_mv2s, q_s2s, q_bs, wo, bo, o_s2mv, o_mv2s, o_s2s, o_bs,
    wp, bp, p_s2mv, wt, bt, t_s2mv, t_mv2s, t_s2s, t_bs, wl, bl, l_s2mv, l_mv2s, l_s2s, l_bs,
    N, eps, s_eps, scale,
    C: tl.constexpr, S: tl.constexpr, H: tl.constexpr, HK: tl.constexpr, HMV: tl.constexpr,
    HS: tl.constexpr, DA: tl.constexpr, CAUSAL: tl.constexpr, PREC: tl.constexpr,
    NP: tl.constexpr, CP: tl.constexpr, SP: tl.constexpr, QP: tl.constexpr, QSP: tl.constexpr,
    OP: tl.constexpr, OSP: tl.constexpr, HP: tl.constexpr, HSP: tl.constexpr,
    ZP: tl.constexpr, YP: tl.constexpr, YSP: tl.constexpr,
    F_XN1: tl.constexpr, F_SN1: tl.constexpr, F_QKV: tl.constexpr, F_QKVS: tl.constexpr,
    F_PA: tl.constexpr, F_O: tl.constexpr, F_OS: tl.constexpr, F_X2: tl.constexpr,
    F_S2: tl.constexpr, F_XN2: tl.constexpr, F_SN2: tl.constexpr, F_Z: tl.constexpr,
    F_PR: tl.constexpr, F_Y: tl.constexpr, F_YS: tl.constexpr, F_G: tl.constexpr,
    F_GS: tl.constexpr, F_SIZE: tl.constexpr, PC: tl.constexpr, RC: tl.constexpr,
):  # fmt: skip
    """One sequence per program: the whole block, stage outputs in the program's workspace."""
    b = tl.program_id(0).to(tl.int64)
    x = x_ptr + b * (N * C * 16)
    xs = s_ptr + b * (N * S)
    w = ws_ptr + b * F_SIZE
    QKV_C: tl.constexpr = (H + 2 * HK) * HMV
    QKV_S: tl.constexpr = (H + 2 * HK) * HS
    # norm 1 (and the join's reference: the e123 component's mean over tokens and channels)
    ref = _ln_fwd(x, 1, C * 16, 16, xs, S, w + F_XN1, NP * CP, CP, w + F_SN1, SP, N, C, S,
                  eps, s_eps, NP, CP, SP) / (N * C)  # fmt: skip
    tl.debug_barrier()
    _el_fwd(w + F_XN1, NP * CP, CP, 1, w + F_SN1, SP, wq, bq, q_s2mv, q_mv2s, q_s2s, q_bs,
            w + F_QKV, NP * QP, QP, 1, w + F_QKVS, QSP, w, 0, 0, 0, w, 0,
            N, C, S, QKV_C, QKV_S, True, False, NP, CP, SP, QP, QSP, PREC)  # fmt: skip
    tl.debug_barrier()
    _attn_fwd(w + F_QKV, w + F_QKVS, w + F_PA, w + F_O, w + F_OS, N, H, HK, HMV, HS, scale, DA,
              CAUSAL, NP, QP, QSP, OP, OSP, HP, HSP, RC, PREC)  # fmt: skip
    tl.debug_barrier()
    # attention output projection + skip (the block input)
    _el_fwd(w + F_O, NP * OP, OP, 1, w + F_OS, OSP, wo, bo, o_s2mv, o_mv2s, o_s2s, o_bs,
            w + F_X2, NP * CP, CP, 1, w + F_S2, SP, x, 1, C * 16, 16, xs, S,
            N, H * HMV, H * HS, C, S, True, True, NP, OP, OSP, CP, SP, PREC)  # fmt: skip
    tl.debug_barrier()
    _ln_fwd(w + F_X2, NP * CP, CP, 1, w + F_S2, SP, w + F_XN2, NP * CP, CP, w + F_SN2, SP,
            N, C, S, eps, s_eps, NP, CP, SP)  # fmt: skip
    tl.debug_barrier()
    _el_fwd(w + F_XN2, NP * CP, CP, 1, w + F_SN2, SP, wp, bp, p_s2mv, wp, wp, wp,
            w + F_Z, NP * ZP, ZP, 1, w, 0, w, 0, 0, 0, w, 0,
            N, C, S, 4 * C, 1, False, False, NP, CP, SP, ZP, 16, PREC)  # fmt: skip
    tl.debug_barrier()
    _pairs_fwd(w + F_Z, w + F_PR, ref, N, C, NP, ZP, YP, PC, RC)
    tl.debug_barrier()
    _el_fwd(w + F_PR, NP * YP, YP, 1, w + F_SN2, SP, wt, bt, t_s2mv, t_mv2s, t_s2s, t_bs,
            w + F_Y, NP * YP, YP, 1, w + F_YS, YSP, w, 0, 0, 0, w, 0,
            N, 2 * C, S, 2 * C, 2 * S, True, False, NP, YP, SP, YP, YSP, PREC)  # fmt: skip
    tl.debug_barrier()
    _gelu_fwd(w + F_Y, w + F_YS, w + F_G, w + F_GS, N, 2 * C, 2 * S, NP, YP, YSP)
    tl.debug_barrier()
    # MLP output projection + skip, straight to the token-major output
    _el_fwd(w + F_G, NP * YP, YP, 1, w + F_GS, YSP, wl, bl, l_s2mv, l_mv2s, l_s2s, l_bs,
            y_ptr + b * (N * C * 16), 1, C * 16, 16, ys_ptr + b * (N * S), S,
            w + F_X2, NP * CP, CP, 1, w + F_S2, SP,
            N, 2 * C, 2 * S, C, S, True, True, NP, YP, YSP, CP, SP, PREC)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Backward kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _block_bwd_kernel(
    x_ptr, s_ptr, dy_ptr, dys_ptr, dx_ptr, dxs_ptr, ws_ptr, wb_ptr, gw_ptr,
    wq, q_s2mv, q_mv2s, q_s2s, wo, o_s2mv, o_mv2s, o_s2s, wp, p_s2mv,
    wt, t_s2mv, t_mv2s, t_s2s, wl, l_s2mv, l_mv2s, l_s2s,
    N, eps, s_eps, scale,
    C: tl.constexpr, S: tl.constexpr, H: tl.constexpr, HK: tl.constexpr, HMV: tl.constexpr,
    HS: tl.constexpr, DA: tl.constexpr, CAUSAL: tl.constexpr, PREC: tl.constexpr,
    NP: tl.constexpr, CP: tl.constexpr, SP: tl.constexpr, QP: tl.constexpr, QSP: tl.constexpr,
    OP: tl.constexpr, OSP: tl.constexpr, HP: tl.constexpr, HSP: tl.constexpr,
    ZP: tl.constexpr, YP: tl.constexpr, YSP: tl.constexpr,
    F_XN1: tl.constexpr, F_SN1: tl.constexpr, F_QKV: tl.constexpr, F_QKVS: tl.constexpr,
    F_PA: tl.constexpr, F_O: tl.constexpr, F_OS: tl.constexpr, F_X2: tl.constexpr,
    F_S2: tl.constexpr, F_XN2: tl.constexpr, F_SN2: tl.constexpr, F_Z: tl.constexpr,
    F_PR: tl.constexpr, F_Y: tl.constexpr, F_YS: tl.constexpr, F_G: tl.constexpr,
    F_GS: tl.constexpr, F_SIZE: tl.constexpr,
    B_DG: tl.constexpr, B_DGS: tl.constexpr, B_DPR: tl.constexpr, B_DSN2: tl.constexpr,
    B_DZ: tl.constexpr, B_DXN2: tl.constexpr, B_DX2: tl.constexpr, B_DS2: tl.constexpr,
    B_DO: tl.constexpr, B_DOS: tl.constexpr, B_DSA: tl.constexpr, B_DQKV: tl.constexpr,
    B_DQKVS: tl.constexpr, B_DXN1: tl.constexpr, B_DSN1: tl.constexpr, B_SIZE: tl.constexpr,
    G_WQ: tl.constexpr, G_BQ: tl.constexpr, G_QS2MV: tl.constexpr, G_QMV2S: tl.constexpr,
    G_QS2S: tl.constexpr, G_QBS: tl.constexpr, G_WO: tl.constexpr, G_BO: tl.constexpr,
    G_OS2MV: tl.constexpr, G_OMV2S: tl.constexpr, G_OS2S: tl.constexpr, G_OBS: tl.constexpr,
    G_WP: tl.constexpr, G_BP: tl.constexpr, G_PS2MV: tl.constexpr, G_WT: tl.constexpr,
    G_BT: tl.constexpr, G_TS2MV: tl.constexpr, G_TMV2S: tl.constexpr, G_TS2S: tl.constexpr,
    G_TBS: tl.constexpr, G_WL: tl.constexpr, G_BL: tl.constexpr, G_LS2MV: tl.constexpr,
    G_LMV2S: tl.constexpr, G_LS2S: tl.constexpr, G_LBS: tl.constexpr, G_SIZE: tl.constexpr,
    PC: tl.constexpr, RC: tl.constexpr,
):  # fmt: skip
    """The forward's stages in reverse for one sequence; its weight gradients into row b of the
    (B, G_SIZE) partials."""
    b = tl.program_id(0).to(tl.int64)
    x = x_ptr + b * (N * C * 16)
    xs = s_ptr + b * (N * S)
    dy = dy_ptr + b * (N * C * 16)
    dys = dys_ptr + b * (N * S)
    w = ws_ptr + b * F_SIZE
    d = wb_ptr + b * B_SIZE
    g = gw_ptr + b * G_SIZE
    QKV_C: tl.constexpr = (H + 2 * HK) * HMV
    QKV_S: tl.constexpr = (H + 2 * HK) * HS
    # MLP output projection (its skip gradient, dy itself, is added in norm 2's backward)
    _el_bwd(w + F_G, NP * YP, YP, 1, w + F_GS, YSP, wl, l_s2mv, l_mv2s, l_s2s,
            dy, 1, C * 16, 16, dys, S, d + B_DG, NP * YP, YP, 1, d + B_DGS, YSP,
            g + G_WL, g + G_BL, g + G_LS2MV, g + G_LMV2S, g + G_LS2S, g + G_LBS,
            N, 2 * C, 2 * S, C, S, True, False, NP, YP, YSP, CP, SP, PREC)  # fmt: skip
    tl.debug_barrier()
    # gated GELU: DG -> DPR's space is reused for dY (the out projection's output gradient)
    _gelu_bwd(w + F_Y, w + F_YS, d + B_DG, d + B_DGS, d + B_DPR, d + B_DGS,
              N, 2 * C, 2 * S, NP, YP, YSP)  # fmt: skip
    tl.debug_barrier()
    # bilinear output projection: dY (in DPR) -> dPR (into DG), d sn2 (first write)
    _el_bwd(w + F_PR, NP * YP, YP, 1, w + F_SN2, SP, wt, t_s2mv, t_mv2s, t_s2s,
            d + B_DPR, NP * YP, YP, 1, d + B_DGS, YSP, d + B_DG, NP * YP, YP, 1, d + B_DSN2, SP,
            g + G_WT, g + G_BT, g + G_TS2MV, g + G_TMV2S, g + G_TS2S, g + G_TBS,
            N, 2 * C, S, 2 * C, 2 * S, True, False, NP, YP, SP, YP, YSP, PREC)  # fmt: skip
    tl.debug_barrier()
    gref = _pairs_bwd(w + F_Z, d + B_DG, d + B_DZ, _ref_of(x, N, C, NP, CP), N, C, NP, ZP, YP,
                      PC, RC)  # fmt: skip
    tl.debug_barrier()
    _el_bwd(w + F_XN2, NP * CP, CP, 1, w + F_SN2, SP, wp, p_s2mv, wp, wp,
            d + B_DZ, NP * ZP, ZP, 1, d, 0, d + B_DXN2, NP * CP, CP, 1, d + B_DSN2, SP,
            g + G_WP, g + G_BP, g + G_PS2MV, g, g, g,
            N, C, S, 4 * C, 1, False, True, NP, CP, SP, ZP, 16, PREC)  # fmt: skip
    tl.debug_barrier()
    # norm 2, plus the MLP skip's gradient (dy)
    _ln_bwd(w + F_X2, NP * CP, CP, 1, w + F_S2, SP, d + B_DXN2, NP * CP, CP, d + B_DSN2, SP,
            dy, 1, C * 16, 16, dys, S, 0.0, d + B_DX2, NP * CP, CP, 1, d + B_DS2, SP,
            N, C, S, eps, s_eps, NP, CP, SP)  # fmt: skip
    tl.debug_barrier()
    _el_bwd(w + F_O, NP * OP, OP, 1, w + F_OS, OSP, wo, o_s2mv, o_mv2s, o_s2s,
            d + B_DX2, NP * CP, CP, 1, d + B_DS2, SP, d + B_DO, NP * OP, OP, 1, d + B_DOS, OSP,
            g + G_WO, g + G_BO, g + G_OS2MV, g + G_OMV2S, g + G_OS2S, g + G_OBS,
            N, H * HMV, H * HS, C, S, True, False, NP, OP, OSP, CP, SP, PREC)  # fmt: skip
    tl.debug_barrier()
    _attn_bwd(w + F_QKV, w + F_QKVS, w + F_PA, d + B_DO, d + B_DOS, d + B_DSA, d + B_DQKV,
              d + B_DQKVS, N, H, HK, HMV, HS, scale, DA, NP, QP, QSP, OP, OSP, HP, HSP, RC,
              PREC)  # fmt: skip
    tl.debug_barrier()
    _el_bwd(w + F_XN1, NP * CP, CP, 1, w + F_SN1, SP, wq, q_s2mv, q_mv2s, q_s2s,
            d + B_DQKV, NP * QP, QP, 1, d + B_DQKVS, QSP, d + B_DXN1, NP * CP, CP, 1,
            d + B_DSN1, SP, g + G_WQ, g + G_BQ, g + G_QS2MV, g + G_QMV2S, g + G_QS2S, g + G_QBS,
            N, C, S, QKV_C, QKV_S, True, False, NP, CP, SP, QP, QSP, PREC)  # fmt: skip
    tl.debug_barrier()
    # norm 1, plus the attention skip's gradient (dX2) and the reference's (mean over N·C)
    _ln_bwd(x, 1, C * 16, 16, xs, S, d + B_DXN1, NP * CP, CP, d + B_DSN1, SP,
            d + B_DX2, NP * CP, CP, 1, d + B_DS2, SP, gref / (N * C),
            dx_ptr + b * (N * C * 16), 1, C * 16, 16, dxs_ptr + b * (N * S), S,
            N, C, S, eps, s_eps, NP, CP, SP)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------

# The 27 weights of a block in kernel order: attention q|k|v ("Q") and output ("O") projections,
# the bilinear's projection ("P", no output scalars) and output ("T"), the MLP's output ("L").
_GRAD_NAMES = (
    "G_WQ", "G_BQ", "G_QS2MV", "G_QMV2S", "G_QS2S", "G_QBS",
    "G_WO", "G_BO", "G_OS2MV", "G_OMV2S", "G_OS2S", "G_OBS",
    "G_WP", "G_BP", "G_PS2MV",
    "G_WT", "G_BT", "G_TS2MV", "G_TMV2S", "G_TS2S", "G_TBS",
    "G_WL", "G_BL", "G_LS2MV", "G_LMV2S", "G_LS2S", "G_LBS",
)  # fmt: skip
# the weights the backward kernel reads (biases only enter the forward)
_BWD_WEIGHTS = (0, 2, 3, 4, 6, 8, 9, 10, 12, 14, 15, 17, 18, 19, 21, 23, 24, 25)
# gp / join chunks of PAIR_ROWS tokens × PAIR_CHUNK channels: 48 such tiles are live in the pair
# stages (their register use does not grow with the token count)
PAIR_CHUNK = 16
PAIR_ROWS = 16


@functools.lru_cache(maxsize=64)
def weight_shapes(sh: BlockShape) -> tuple[tuple[int, ...], ...]:
    """Shapes of the 27 weights (`pgatr_block`'s order) of a block of shape ``sh``."""
    c, s, qc, qs = sh.C, sh.S, (sh.H + 2 * sh.HK) * sh.HMV, (sh.H + 2 * sh.HK) * sh.HS
    oc, os_ = sh.H * sh.HMV, sh.H * sh.HS

    def layer(cin, sin, cout, sout):
        return ((cout, cin, 9), (cout,), (cout, sin), (sout, cin), (sout, sin), (sout,))

    return (
        *layer(c, s, qc, qs), *layer(oc, os_, c, s), *layer(c, s, 4 * c, 0)[:3],
        *layer(2 * c, s, 2 * c, 2 * s), *layer(2 * c, 2 * s, c, s),
    )  # fmt: skip


@functools.lru_cache(maxsize=64)
def _grad_offsets(sh: BlockShape) -> tuple[dict[str, int], int]:
    off, out = 0, {}
    for name, shape in zip(_GRAD_NAMES, weight_shapes(sh), strict=True):
        out[name] = off
        off += math.prod(shape)
    return out, off


# Sequences longer than this run their dots in exact fp32 even where TF32 is asked for: with TF32
# dots the 64-row tiles (33-64 tokens, e.g. Stack's 48-token decoder) faulted on an H100 (illegal
# memory access at 256 sequences) and gave a wrong dx at 73 sequences (8.8e-2 relative), while
# 16-32 tokens with TF32 and 48 tokens exact passed (H100 / H200, Triton 3.6.0, 2026-12-21).
TF32_MAX_TOKENS = 32


def _precision(sh: BlockShape, dtype: torch.dtype, device: torch.device) -> str:
    if sh.N > TF32_MAX_TOKENS or INTERPRET:
        return "ieee"
    # every dot here takes fp32 operands (the workspace is fp32): bf16 / fp16 inputs run TF32
    if dtype == torch.float32:
        return default_precision(dtype, device)
    return "tf32"


@functools.lru_cache(maxsize=64)
def _kernel_kwargs(sh: BlockShape, distance_aware: bool, causal: bool, prec: str,
                   backward: bool) -> dict:  # fmt: skip
    """The constexprs of the forward (or backward) kernel: sizes, tile widths, offsets (cached:
    an eager step launches each block's kernels once, and this is pure host work)."""
    lay = _layout(sh)
    kw = {k: v for k, v in lay.items() if backward or not k.startswith("B_")}
    kw.update(C=sh.C, S=sh.S, H=sh.H, HK=sh.HK, HMV=sh.HMV, HS=sh.HS, DA=distance_aware,
              CAUSAL=causal, PREC=prec, PC=PAIR_CHUNK, RC=PAIR_ROWS,
              num_warps=8 if backward and lay["NP"] >= 64 else NUM_WARPS)  # fmt: skip
    if backward:
        goff, gsize = _grad_offsets(sh)
        kw.update(goff, G_SIZE=gsize)
    return kw


def _scale(sh: BlockShape, distance_aware: bool) -> float:
    return 1.0 / math.sqrt(8 * sh.HMV + (5 * sh.HMV if distance_aware else 0) + sh.HS)


def _forward(x, s, weights, sh, distance_aware, causal, eps):
    """x (B, N, C, 16), s (B, N, S) contiguous -> y, ys and the workspace (B, F_SIZE)."""
    bsz = x.shape[0]
    kw = _kernel_kwargs(sh, distance_aware, causal, _precision(sh, x.dtype, x.device), False)
    ws = torch.empty((bsz, kw["F_SIZE"]), device=x.device, dtype=torch.float32)
    y = empty(x.shape, x.device, x.dtype)
    ys = empty(s.shape, s.device, s.dtype)
    if bsz:
        launch(_block_fwd_kernel, (bsz,), x, s, y, ys, ws, *weights, sh.N, float(eps),
               _S_LN_EPS, _scale(sh, distance_aware), **kw)  # fmt: skip
    return y, ys, ws


def _backward(x, s, dy, dys, ws, weights, sh, distance_aware, causal, eps):
    bsz = x.shape[0]
    kw = _kernel_kwargs(sh, distance_aware, causal, _precision(sh, x.dtype, x.device), True)
    goff, gsize = _grad_offsets(sh)
    dx = empty(x.shape, x.device, x.dtype)
    dxs = empty(s.shape, s.device, s.dtype)
    if bsz:
        wb = torch.empty((bsz, kw["B_SIZE"]), device=x.device, dtype=torch.float32)
        # every program writes its whole row: no zero fill
        part = empty((bsz, gsize), x.device, torch.float32)
        launch(_block_bwd_kernel, (bsz,), x, s, dy, dys, dx, dxs, ws, wb, part,
               *(weights[i] for i in _BWD_WEIGHTS), sh.N, float(eps), _S_LN_EPS,
               _scale(sh, distance_aware), **kw)  # fmt: skip
        gw = part.sum(dim=0)  # a fixed-order reduction: the same gradients in every run
    else:
        gw = torch.zeros(gsize, device=x.device, dtype=torch.float32)
    grads = []
    for name, shape, wt in zip(_GRAD_NAMES, weight_shapes(sh), weights, strict=True):
        o = goff[name]
        grads.append(gw[o : o + math.prod(shape)].view(shape).to(wt.dtype))
    return dx, dxs, grads


class _BlockFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, s, cfg, *weights):
        sh, distance_aware, causal, eps = cfg
        y, ys, ws = _forward(x, s, weights, sh, distance_aware, causal, eps)
        ctx.cfg = cfg
        ctx.save_for_backward(x, s, ws, *weights)
        return y, ys

    @staticmethod
    def backward(ctx, dy, dys):
        x, s, ws, *weights = ctx.saved_tensors
        sh, distance_aware, causal, eps = ctx.cfg
        dy = torch.zeros_like(x) if dy is None else dy.contiguous()
        dys = torch.zeros_like(s) if dys is None else dys.contiguous()
        dx, dxs, grads = _backward(x, s, dy, dys, ws, weights, sh, distance_aware, causal, eps)
        need = ctx.needs_input_grad
        grads = [g if need[3 + i] else None for i, g in enumerate(grads)]
        return (dx if need[0] else None, dxs if need[1] else None, None, *grads)


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def block_shape(mv: torch.Tensor, s: torch.Tensor | None, num_heads: int, kv_heads: int,
                weights) -> BlockShape:  # fmt: skip
    """The `BlockShape` of ``pgatr_block``'s arguments (per-head widths from the q|k|v weight)."""
    n, c = mv.shape[-3], mv.shape[-2]
    sc = 0 if s is None else s.shape[-1]
    parts = num_heads + 2 * kv_heads
    return BlockShape(n, c, sc, num_heads, kv_heads, weights[0].shape[0] // parts,
                      weights[3].shape[0] // parts)  # fmt: skip


def pgatr_block(
    mv: torch.Tensor,
    s: torch.Tensor,
    weights,
    num_heads: int,
    kv_heads: int,
    distance_aware: bool = False,
    causal: bool = False,
    eps: float = NORM_EPS,
):
    """One pre-norm P-GATr block (``hpga_fast.pga.layers.pgatr_block``) as two fused kernels.

    Parameters
    ----------
    mv : (..., N, C, 16), fp32 / bf16 / fp16; s : (..., N, S), same dtype
    weights : the block's 27 weights, in the order of ``hpga_fast.pga.layers.pgatr_block``
        (`weight_shapes` gives their shapes)
    num_heads, kv_heads : attention heads H and kv heads (1 or H)
    distance_aware, causal : attention options; eps : the equivariant norms' clamp

    Returns
    -------
    mv : (..., N, C, 16); s : (..., N, S), in the inputs' dtype
    """
    if s is None:
        raise ValueError("the fused P-GATr block needs scalar channels, got s=None")
    if mv.ndim < 3 or mv.shape[-1] != 16 or s.shape[:-1] != mv.shape[:-2]:
        raise ValueError(f"pgatr_block expects mv (..., N, C, 16) and s (..., N, S), got "
                         f"{tuple(mv.shape)} and {tuple(s.shape)}")  # fmt: skip
    if len(weights) != len(_GRAD_NAMES):
        raise ValueError(f"pgatr_block takes {len(_GRAD_NAMES)} weights, got {len(weights)}")
    sh = block_shape(mv, s, num_heads, kv_heads, weights)
    for i, (w, shape) in enumerate(zip(weights, weight_shapes(sh), strict=True)):
        if tuple(w.shape) != shape:
            raise ValueError(f"weight {i} ({_GRAD_NAMES[i][2:]}) must have shape {shape}, got "
                             f"{tuple(w.shape)}")  # fmt: skip
    if not fits(sh):
        raise ValueError(f"the fused P-GATr block does not take {sh} (see pgatr_block.fits)")
    lead = mv.shape[:-3]
    x = mv.reshape(-1, *mv.shape[-3:]).contiguous()
    s2 = s.to(mv.dtype).reshape(-1, *s.shape[-2:]).contiguous()
    weights = tuple(w.contiguous() for w in weights)
    y, ys = _BlockFn.apply(x, s2, (sh, bool(distance_aware), bool(causal), float(eps)), *weights)
    return y.reshape(*lead, *y.shape[1:]), ys.reshape(*lead, *ys.shape[1:])
