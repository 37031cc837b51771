"""One P-GATr block, forward and backward, as one Triton kernel each (one program per sequence).

The reference is ``hpga_fast.pga.layers.pgatr_block``: a pre-norm block ``x + Attn(Norm(x))``,
then ``x + Lin(GELU(Bilinear(Norm(x))))``, with the join's reference computed from the block's
input (what ``PGATrBlock`` does when it is given no reference). At hPGA-DP sizes (16 tokens, 16
multivector and 32 scalar channels) the per-op path makes ≈ 36 launches per block for a few µs of
work each; here the forward is one launch and the backward one launch plus one reduction (the
sum of the per-sequence weight gradients).

Layout
------
A program owns one sequence (``N ≤ MAX_TOKENS`` tokens, padded to ``NP`` ≥ 16 rows) and runs the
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

Not measured on a GPU yet (2026-12-18): one program per sequence runs its ≈ 250 stage-loop
iterations one after another through L2, so the kernels may be latency-bound at the 1–2 CTAs an
SM holds; profiling/README.md lists the measurement still to make.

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

from hpga_fast.pga.layers import GELU_C, NORM_EPS

from ._bilinear_generated import gp_bwd_x, gp_bwd_y, gp_fwd, join_bwd_x, join_bwd_y, join_fwd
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
_GELU_C = tl.constexpr(GELU_C)
_CUBIC = tl.constexpr(0.044715)
_INV_SQRT2 = tl.constexpr(1.0 / math.sqrt(2.0))
_INV_SQRT_2PI = tl.constexpr(1.0 / math.sqrt(2.0 * math.pi))

# the 9 basis maps' values (hpga_fast.pga.tables.equi_linear_basis): grade projections by grade,
# and the e0-maps (x ↦ e0 ∧ ⟨x⟩_k) into grades 1..4
_VG0, _VG1, _VG2 = tl.constexpr(1.0), tl.constexpr(0.5), tl.constexpr(1.0 / math.sqrt(6.0))
_VE_MID = tl.constexpr(1.0 / math.sqrt(3.0))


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
# @triton.jit helpers: tiles, blade tables
# ---------------------------------------------------------------------------------------------


@triton.jit
def _ld(ptr, sn, sc, N, C, NP: tl.constexpr, CP: tl.constexpr):
    """(NP, CP) fp32 tile of element (n, c) at ptr + n·sn + c·sc, zero outside (N, C)."""
    n = tl.arange(0, NP)
    c = tl.arange(0, CP)
    mask = (n < N)[:, None] & (c < C)[None, :]
    return tl.load(ptr + n[:, None] * sn + c[None, :] * sc, mask=mask, other=0.0).to(tl.float32)


@triton.jit
def _st(ptr, val, sn, sc, N, C, NP: tl.constexpr, CP: tl.constexpr):
    n = tl.arange(0, NP)
    c = tl.arange(0, CP)
    mask = (n < N)[:, None] & (c < C)[None, :]
    tl.store(ptr + n[:, None] * sn + c[None, :] * sc, val.to(ptr.dtype.element_ty), mask=mask)


@triton.jit
def _mat(ptr, R, K, RP: tl.constexpr, KP: tl.constexpr, TRANS: tl.constexpr):
    """A row-major (R, K) weight as an (RP, KP) tile, or its transpose (KP, RP) with TRANS."""
    if TRANS:
        k = tl.arange(0, KP)
        r = tl.arange(0, RP)
        mask = (k < K)[:, None] & (r < R)[None, :]
        return tl.load(ptr + r[None, :] * K + k[:, None], mask=mask, other=0.0).to(tl.float32)
    else:
        r = tl.arange(0, RP)
        k = tl.arange(0, KP)
        mask = (r < R)[:, None] & (k < K)[None, :]
        return tl.load(ptr + r[:, None] * K + k[None, :], mask=mask, other=0.0).to(tl.float32)


@triton.jit
def _coef(w_ptr, a, CIN, COUT, CIP: tl.constexpr, COP: tl.constexpr, TRANS: tl.constexpr):
    """coeffs[:, :, a] of a (COUT, CIN, 9) weight: (CIP, COP) transposed (TRANS) or (COP, CIP)."""
    if TRANS:
        i = tl.arange(0, CIP)
        o = tl.arange(0, COP)
        mask = (i < CIN)[:, None] & (o < COUT)[None, :]
        return tl.load(w_ptr + o[None, :] * (CIN * 9) + i[:, None] * 9 + a, mask=mask,
                       other=0.0).to(tl.float32)  # fmt: skip
    else:
        o = tl.arange(0, COP)
        i = tl.arange(0, CIP)
        mask = (o < COUT)[:, None] & (i < CIN)[None, :]
        return tl.load(w_ptr + o[:, None] * (CIN * 9) + i[None, :] * 9 + a, mask=mask,
                       other=0.0).to(tl.float32)  # fmt: skip


@triton.jit
def _vec(ptr, N, NP: tl.constexpr):
    n = tl.arange(0, NP)
    return tl.load(ptr + n, mask=n < N, other=0.0).to(tl.float32)


# The blade tables (tables.BLADES, tables.equi_linear_basis) as arithmetic on a blade index m,
# so that the stages loop over blades at run time (unrolled, the backward took minutes to compile):
#   grade: 0 | 1-4 | 5-10 | 11-14 | 15; grade-map value 1, 1/2, 1/√6, 1/2, 1
#   e0-source of a blade m with e0 (e0 ∧ src = m): 1←0, 5-7←2-4, 11-13←8-10, 15←14; its map is
#   4 + grade(m), value 1 for m ∈ {1, 15}, 1/√3 otherwise
#   the e0-free (inner-product) blades 0, 2-4, 8-10, 14 are exactly the e0-sources


@triton.jit
def _grade_of(m):
    return tl.where(m >= 1, 1, 0) + tl.where(m >= 5, 1, 0) + tl.where(m >= 11, 1, 0) + tl.where(
        m >= 15, 1, 0
    )


@triton.jit
def _vg(g):
    return tl.where((g == 1) | (g == 3), 0.5, tl.where(g == 2, _VG2, 1.0))


@triton.jit
def _is_ip(m):
    return (m == 0) | ((m >= 2) & (m <= 4)) | ((m >= 8) & (m <= 10)) | (m == 14)


@triton.jit
def _ip_blade(i):
    """The i-th inner-product blade: 0, 2, 3, 4, 8, 9, 10, 14."""
    return tl.where(i == 0, 0, tl.where(i < 4, i + 1, tl.where(i < 7, i + 4, 14)))


# ---------------------------------------------------------------------------------------------
# @triton.jit stages: forward
# ---------------------------------------------------------------------------------------------


@triton.jit
def _ln_fwd(x_ptr, xsm, xsn, xsc, s_ptr, ssn, y_ptr, ysm, ysn, ys_ptr, yssn, N, C, S, eps,
            s_eps, NP: tl.constexpr, CP: tl.constexpr, SP: tl.constexpr):  # fmt: skip
    """Equivariant norm of the mv channels, plain norm of the scalars; returns Σ x[..., 14]."""
    sq = tl.zeros((NP,), tl.float32)
    for i in range(8):
        xm = _ld(x_ptr + _ip_blade(i) * xsm, xsn, xsc, N, C, NP, CP)
        sq += tl.sum(xm * xm, axis=1)
    r = 1.0 / tl.sqrt(tl.maximum(sq / C, eps))
    for m in range(16):
        xm = _ld(x_ptr + m * xsm, xsn, xsc, N, C, NP, CP)
        _st(y_ptr + m * ysm, xm * r[:, None], ysn, 1, N, C, NP, CP)
    s = _ld(s_ptr, ssn, 1, N, S, NP, SP)
    cs = tl.arange(0, SP)
    mean = tl.sum(s, axis=1) / S
    d = tl.where((cs < S)[None, :], s - mean[:, None], 0.0)
    rs = 1.0 / tl.sqrt(tl.sum(d * d, axis=1) / S + s_eps)
    _st(ys_ptr, d * rs[:, None], yssn, 1, N, S, NP, SP)
    x14 = _ld(x_ptr + 14 * xsm, xsn, xsc, N, C, NP, CP)
    return tl.sum(tl.sum(x14, axis=1), axis=0)


@triton.jit
def _el_fwd(x_ptr, xsm, xsn, xsc, s_ptr, ssn, w_ptr, b_ptr, ws2mv_ptr, wmv2s_ptr, ws2s_ptr,
            bs_ptr, y_ptr, ysm, ysn, ysc, ys_ptr, yssn, r_ptr, rsm, rsn, rsc, rs_ptr, rssn,
            N, CIN, SIN, COUT, SOUT, HAS_SOUT: tl.constexpr, HAS_RES: tl.constexpr,
            NP: tl.constexpr, CIP: tl.constexpr, SIP: tl.constexpr, COP: tl.constexpr,
            SOP: tl.constexpr, PREC: tl.constexpr):  # fmt: skip
    """Blade-major equi-linear with scalars (+ residual): y_m = VG·x_m C_g + VE·x_src C_e."""
    s = _ld(s_ptr, ssn, 1, N, SIN, NP, SIP)
    # component 0: grade-0 map, the scalars' s2mv and the bias; the scalar outputs
    x0 = _ld(x_ptr, xsn, xsc, N, CIN, NP, CIP)
    acc = tl.dot(x0, _coef(w_ptr, 0, CIN, COUT, CIP, COP, True), input_precision=PREC)
    acc += tl.dot(s, _mat(ws2mv_ptr, COUT, SIN, COP, SIP, True), input_precision=PREC)
    acc += _vec(b_ptr, COUT, COP)[None, :]
    if HAS_RES:
        acc += _ld(r_ptr, rsn, rsc, N, COUT, NP, COP)
    _st(y_ptr, acc, ysn, ysc, N, COUT, NP, COP)
    if HAS_SOUT:
        so = tl.dot(x0, _mat(wmv2s_ptr, SOUT, CIN, SOP, CIP, True), input_precision=PREC)
        so += tl.dot(s, _mat(ws2s_ptr, SOUT, SIN, SOP, SIP, True), input_precision=PREC)
        so += _vec(bs_ptr, SOUT, SOP)[None, :]
        if HAS_RES:
            so += _ld(rs_ptr, rssn, 1, N, SOUT, NP, SOP)
        _st(ys_ptr, so, yssn, 1, N, SOUT, NP, SOP)
    for m in range(1, 16):
        g = _grade_of(m)
        xm = _ld(x_ptr + m * xsm, xsn, xsc, N, CIN, NP, CIP)
        acc = tl.dot(xm, _coef(w_ptr, g, CIN, COUT, CIP, COP, True), input_precision=PREC)
        acc = acc * _vg(g)
        if ((m >= 5) & (m <= 7)) | ((m >= 11) & (m <= 13)) | (m == 1) | (m == 15):
            one = (m == 1) | (m == 15)
            xe = _ld(x_ptr + tl.where(one, m - 1, m - 3) * xsm, xsn, xsc, N, CIN, NP, CIP)
            acc += tl.dot(xe, _coef(w_ptr, 4 + g, CIN, COUT, CIP, COP, True),
                          input_precision=PREC) * tl.where(one, 1.0, _VE_MID)  # fmt: skip
        if HAS_RES:
            acc += _ld(r_ptr + m * rsm, rsn, rsc, N, COUT, NP, COP)
        _st(y_ptr + m * ysm, acc, ysn, ysc, N, COUT, NP, COP)


@triton.jit
def _head(ptr, m, base, N, HMV, NP: tl.constexpr, W: tl.constexpr, HP: tl.constexpr):
    """Component m of one head's channels [base, base + HMV) of a blade-major (16, NP, W) region."""
    return _ld(ptr + m * (NP * W) + base, W, 1, N, HMV, NP, HP)


@triton.jit
def _attn_logits(qkv, qkvs, qb, kb, qsb, ksb, r0, N, HMV, HS, scale, DA: tl.constexpr,
                 CAUSAL: tl.constexpr, NP: tl.constexpr, QP: tl.constexpr, QSP: tl.constexpr,
                 HP: tl.constexpr, HSP: tl.constexpr, RQ: tl.constexpr,
                 PREC: tl.constexpr):  # fmt: skip
    """Softmax probabilities (RQ, NP) of query rows [r0, r0 + RQ) of one head against every key:
    q channels at qb, k channels at kb of the q|k|v region."""
    lg = tl.zeros((RQ, NP), tl.float32)
    for i in range(8):
        m = _ip_blade(i)
        q = _hrow(qkv, m, qb, r0, N, HMV, NP, QP, HP, RQ)
        k = _head(qkv, m, kb, N, HMV, NP, QP, HP)
        lg += tl.dot(q, tl.trans(k), input_precision=PREC)
    if DA:
        q0 = _hrow(qkv, 14, qb, r0, N, HMV, NP, QP, HP, RQ)
        k0 = _head(qkv, 14, kb, N, HMV, NP, QP, HP)
        qq = tl.zeros((RQ, HP), tl.float32)
        kk = tl.zeros((NP, HP), tl.float32)
        for j in range(11, 14):
            qj = _hrow(qkv, j, qb, r0, N, HMV, NP, QP, HP, RQ)
            kj = _head(qkv, j, kb, N, HMV, NP, QP, HP)
            qq += qj * qj
            kk += kj * kj
            lg += 2.0 * tl.dot(q0 * qj, tl.trans(k0 * kj), input_precision=PREC)
        lg -= tl.dot(q0 * q0, tl.trans(kk), input_precision=PREC)
        lg -= tl.dot(qq, tl.trans(k0 * k0), input_precision=PREC)
    qs = _ld(qkvs + r0 * QSP + qsb, QSP, 1, N - r0, HS, RQ, HSP)
    ks = _ld(qkvs + ksb, QSP, 1, N, HS, NP, HSP)
    lg += tl.dot(qs, tl.trans(ks), input_precision=PREC)
    lg = lg * scale
    rows = r0 + tl.arange(0, RQ)
    keys = tl.arange(0, NP)
    ok = (keys < N)[None, :]
    if CAUSAL:
        ok = ok & (keys[None, :] <= rows[:, None])
    lg = tl.where(ok, lg, float("-inf"))
    mx = tl.max(lg, axis=1)
    p = tl.exp(lg - mx[:, None])
    return p / tl.sum(p, axis=1)[:, None]


@triton.jit
def _hrow(ptr, m, base, r0, N, HMV, NP: tl.constexpr, W: tl.constexpr, HP: tl.constexpr,
          RQ: tl.constexpr):  # fmt: skip
    """Rows [r0, r0 + RQ) of `_head` (zero past N)."""
    return _ld(ptr + m * (NP * W) + r0 * W + base, W, 1, N - r0, HMV, RQ, HP)


@triton.jit
def _attn_fwd(qkv, qkvs, pa, o, os_, N, H, HK, HMV, HS, scale, DA: tl.constexpr,
              CAUSAL: tl.constexpr, NP: tl.constexpr, QP: tl.constexpr, QSP: tl.constexpr,
              OP: tl.constexpr, OSP: tl.constexpr, HP: tl.constexpr, HSP: tl.constexpr,
              RQ: tl.constexpr, PREC: tl.constexpr):  # fmt: skip
    """Per head and chunk of RQ query rows (the (RQ, NP) tiles keep 64-token sequences in
    registers): probabilities into pa (H, NP, NP), outputs into o / os_."""
    g = H // HK
    for h in range(H):
        kh = h // g
        qb = h * HMV
        vb = (H + HK + kh) * HMV
        for r0 in range(0, N, RQ):
            p = _attn_logits(qkv, qkvs, qb, (H + kh) * HMV, h * HS, (H + kh) * HS, r0, N, HMV,
                             HS, scale, DA, CAUSAL, NP, QP, QSP, HP, HSP, RQ, PREC)  # fmt: skip
            _st(pa + h * NP * NP + r0 * NP, p, NP, 1, N - r0, NP, RQ, NP)
            for m in range(16):
                v = _head(qkv, m, vb, N, HMV, NP, QP, HP)
                _st(o + m * NP * OP + r0 * OP + qb, tl.dot(p, v, input_precision=PREC), OP, 1,
                    N - r0, HMV, RQ, HP)  # fmt: skip
            vs = _ld(qkvs + (H + HK + kh) * HS, QSP, 1, N, HS, NP, HSP)
            _st(os_ + r0 * OSP + h * HS, tl.dot(p, vs, input_precision=PREC), OSP, 1, N - r0, HS,
                RQ, HSP)  # fmt: skip


@triton.jit
def _pairs_fwd(z, pr, ref, N, C, NP: tl.constexpr, ZP: tl.constexpr, YP: tl.constexpr,
               PC: tl.constexpr, RC: tl.constexpr):  # fmt: skip
    """pr[:, :C] = gp(z[:, :C], z[:, C:2C]); pr[:, C:] = ref · join(z[:, 2C:3C], z[:, 3C:]),
    in (RC rows × PC channels) chunks: 48 such tiles are live at once."""
    ms = NP * ZP
    for r0 in range(0, N, RC):
        rn = N - r0
        zr = z + r0 * ZP
        pp = pr + r0 * YP
        for c0 in range(0, C, PC):
            cn = C - c0
            l = _ld16(zr + c0, ms, ZP, rn, cn, RC, PC)
            r = _ld16(zr + C + c0, ms, ZP, rn, cn, RC, PC)
            o = gp_fwd(
            l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7], l[8], l[9], l[10], l[11], l[12],
            l[13], l[14], l[15], r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9],
            r[10], r[11], r[12], r[13], r[14], r[15],
            )  # fmt: skip
            _st16(pp + c0, o, NP * YP, YP, rn, cn, RC, PC, 1.0)
        for c0 in range(0, C, PC):
            cn = C - c0
            l = _ld16(zr + 2 * C + c0, ms, ZP, rn, cn, RC, PC)
            r = _ld16(zr + 3 * C + c0, ms, ZP, rn, cn, RC, PC)
            o = join_fwd(
            l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7], l[8], l[9], l[10], l[11], l[12],
            l[13], l[14], l[15], r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9],
            r[10], r[11], r[12], r[13], r[14], r[15],
            )  # fmt: skip
            _st16(pp + C + c0, o, NP * YP, YP, rn, cn, RC, PC, ref)


@triton.jit
def _st16(ptr, t, ms, sn, N, C, NP: tl.constexpr, CP: tl.constexpr, scale):
    """Store the 16 components of tuple t, each times scale, to a blade-major region."""
    for m in tl.static_range(16):
        _st(ptr + m * ms, t[m] * scale, sn, 1, N, C, NP, CP)


@triton.jit
def _gelu_fwd(y, ys, g, gs, N, C2, S2, NP: tl.constexpr, YP: tl.constexpr, YSP: tl.constexpr):
    x0 = _ld(y, YP, 1, N, C2, NP, YP)
    gate = tl.sigmoid((x0 + x0 * x0 * x0 * _CUBIC) * _GELU_C)
    for m in range(16):
        xm = _ld(y + m * NP * YP, YP, 1, N, C2, NP, YP)
        _st(g + m * NP * YP, xm * gate, YP, 1, N, C2, NP, YP)
    s = _ld(ys, YSP, 1, N, S2, NP, YSP)
    _st(gs, 0.5 * s * (1.0 + tl.math.erf(s * _INV_SQRT2)), YSP, 1, N, S2, NP, YSP)


# ---------------------------------------------------------------------------------------------
# @triton.jit stages: backward
# ---------------------------------------------------------------------------------------------


@triton.jit
def _store_tile(ptr, val, s0, s1, R, K, RP: tl.constexpr, KP: tl.constexpr):
    """ptr[r·s0 + k·s1] = val[r, k] over the (R, K) corner of an (RP, KP) tile."""
    r = tl.arange(0, RP)
    k = tl.arange(0, KP)
    mask = (r < R)[:, None] & (k < K)[None, :]
    tl.store(ptr + r[:, None] * s0 + k[None, :] * s1, val, mask=mask)


@triton.jit
def _el_bwd(x_ptr, xsm, xsn, xsc, s_ptr, ssn, w_ptr, ws2mv_ptr, wmv2s_ptr, ws2s_ptr,
            dy_ptr, dysm, dysn, dysc, dys_ptr, dyssn, dx_ptr, dxsm, dxsn, dxsc, ds_ptr, dssn,
            gw_ptr, gb_ptr, gs2mv_ptr, gmv2s_ptr, gs2s_ptr, gbs_ptr,
            N, CIN, SIN, COUT, SOUT, HAS_SOUT: tl.constexpr, DS_ADD: tl.constexpr,
            NP: tl.constexpr, CIP: tl.constexpr, SIP: tl.constexpr, COP: tl.constexpr,
            SOP: tl.constexpr, PREC: tl.constexpr):  # fmt: skip
    """Input gradients (dx blade-major, ds; DS_ADD adds to ds already there) and the weight
    gradients of this sequence (each weight element stored once) of `_el_fwd` for output
    gradients dy, dys."""
    s = _ld(s_ptr, ssn, 1, N, SIN, NP, SIP)
    x0 = _ld(x_ptr, xsn, xsc, N, CIN, NP, CIP)
    dy0 = _ld(dy_ptr, dysn, dysc, N, COUT, NP, COP)
    if HAS_SOUT:
        dys = _ld(dys_ptr, dyssn, 1, N, SOUT, NP, SOP)
    # input gradients: component mi of x feeds output mi (grade map) and, e0-free, e0 ∧ mi;
    # component 0 also the scalar outputs (and maps to e0 with value 1)
    dx = tl.dot(dy0, _coef(w_ptr, 0, CIN, COUT, CIP, COP, False), input_precision=PREC)
    dy1 = _ld(dy_ptr + dysm, dysn, dysc, N, COUT, NP, COP)
    dx += tl.dot(dy1, _coef(w_ptr, 5, CIN, COUT, CIP, COP, False), input_precision=PREC)
    if HAS_SOUT:
        dx += tl.dot(dys, _mat(wmv2s_ptr, SOUT, CIN, SOP, CIP, False), input_precision=PREC)
    _st(dx_ptr, dx, dxsn, dxsc, N, CIN, NP, CIP)
    for mi in range(1, 16):
        g = _grade_of(mi)
        dym = _ld(dy_ptr + mi * dysm, dysn, dysc, N, COUT, NP, COP)
        dx = tl.dot(dym, _coef(w_ptr, g, CIN, COUT, CIP, COP, False), input_precision=PREC)
        dx = dx * _vg(g)
        if _is_ip(mi):
            one = mi == 14
            dye = _ld(dy_ptr + tl.where(one, mi + 1, mi + 3) * dysm, dysn, dysc, N, COUT, NP,
                      COP)  # fmt: skip
            dx += tl.dot(dye, _coef(w_ptr, 5 + g, CIN, COUT, CIP, COP, False),
                         input_precision=PREC) * tl.where(one, 1.0, _VE_MID)  # fmt: skip
        _st(dx_ptr + mi * dxsm, dx, dxsn, dxsc, N, CIN, NP, CIP)
    ds = tl.dot(dy0, _mat(ws2mv_ptr, COUT, SIN, COP, SIP, False), input_precision=PREC)
    if HAS_SOUT:
        ds += tl.dot(dys, _mat(ws2s_ptr, SOUT, SIN, SOP, SIP, False), input_precision=PREC)
    if DS_ADD:
        ds += _ld(ds_ptr, dssn, 1, N, SIN, NP, SIP)
    _st(ds_ptr, ds, dssn, 1, N, SIN, NP, SIP)
    # weight gradients: dC[o, i, a] = value_a · Σ over the output blades m of map a of dy_mᵀ x
    for g in range(5):
        # grade g's blades [lo, hi): 0 | 1-4 | 5-10 | 11-14 | 15
        lo = tl.where(g == 0, 0, tl.where(g == 1, 1, tl.where(g == 2, 5, tl.where(g == 3, 11, 15))))
        hi = tl.where(g == 4, 16, tl.where(g == 3, 15, tl.where(g == 2, 11, 4 * g + 1)))
        acc = tl.zeros((COP, CIP), tl.float32)
        for m in range(lo, hi):
            dym = _ld(dy_ptr + m * dysm, dysn, dysc, N, COUT, NP, COP)
            xm = _ld(x_ptr + m * xsm, xsn, xsc, N, CIN, NP, CIP)
            acc += tl.dot(tl.trans(dym), xm, input_precision=PREC)
        _store_tile(gw_ptr + g, acc * _vg(g), CIN * 9, 9, COUT, CIN, COP, CIP)
    for e in range(4):
        # e0-map 5 + e: outputs of grade e + 1 that contain e0, from blade m - off
        one = (e == 0) | (e == 3)
        lo = tl.where(e == 0, 1, tl.where(e == 1, 5, tl.where(e == 2, 11, 15)))
        off = tl.where(one, 1, 3)
        acc = tl.zeros((COP, CIP), tl.float32)
        for m in range(lo, lo + off):
            dym = _ld(dy_ptr + m * dysm, dysn, dysc, N, COUT, NP, COP)
            xe = _ld(x_ptr + (m - off) * xsm, xsn, xsc, N, CIN, NP, CIP)
            acc += tl.dot(tl.trans(dym), xe, input_precision=PREC)
        _store_tile(gw_ptr + 5 + e, acc * tl.where(one, 1.0, _VE_MID), CIN * 9, 9, COUT, CIN,
                     COP, CIP)  # fmt: skip
    dyt = tl.trans(dy0)
    o = tl.arange(0, COP)
    tl.store(gb_ptr + o, tl.sum(dy0, axis=0), mask=o < COUT)
    _store_tile(gs2mv_ptr, tl.dot(dyt, s, input_precision=PREC), SIN, 1, COUT, SIN, COP, SIP)
    if HAS_SOUT:
        dyst = tl.trans(dys)
        _store_tile(gmv2s_ptr, tl.dot(dyst, x0, input_precision=PREC), CIN, 1, SOUT, CIN, SOP,
                     CIP)  # fmt: skip
        _store_tile(gs2s_ptr, tl.dot(dyst, s, input_precision=PREC), SIN, 1, SOUT, SIN, SOP,
                     SIP)  # fmt: skip
        so = tl.arange(0, SOP)
        tl.store(gbs_ptr + so, tl.sum(dys, axis=0), mask=so < SOUT)


@triton.jit
def _ln_bwd(x_ptr, xsm, xsn, xsc, s_ptr, ssn, dy_ptr, dysm, dysn, dys_ptr, dyssn,
            ax_ptr, axsm, axsn, axsc, as_ptr, assn, gref, dx_ptr, dxsm, dxsn, dxsc,
            ds_ptr, dssn, N, C, S, eps, s_eps, NP: tl.constexpr, CP: tl.constexpr,
            SP: tl.constexpr):  # fmt: skip
    """dx = norm backward(dy) + ax (+ gref on component 14), ds likewise; dy blade-major."""
    sq = tl.zeros((NP,), tl.float32)
    dot = tl.zeros((NP,), tl.float32)
    for m in range(16):
        xm = _ld(x_ptr + m * xsm, xsn, xsc, N, C, NP, CP)
        dot += tl.sum(_ld(dy_ptr + m * dysm, dysn, 1, N, C, NP, CP) * xm, axis=1)
    for i in range(8):
        xm = _ld(x_ptr + _ip_blade(i) * xsm, xsn, xsc, N, C, NP, CP)
        sq += tl.sum(xm * xm, axis=1)
    q = sq / C
    r = 1.0 / tl.sqrt(tl.maximum(q, eps))
    # d r / d q = -r³/2 where the clamp is inactive, d q / d x = 2 x / C on e0-free components
    coef = tl.where(q >= eps, r * r * r * dot / C, 0.0)
    for m in range(16):
        xm = _ld(x_ptr + m * xsm, xsn, xsc, N, C, NP, CP)
        dx = _ld(dy_ptr + m * dysm, dysn, 1, N, C, NP, CP) * r[:, None]
        dx -= tl.where(_is_ip(m), coef, 0.0)[:, None] * xm
        dx += _ld(ax_ptr + m * axsm, axsn, axsc, N, C, NP, CP)
        dx += tl.where(m == 14, gref, 0.0)
        _st(dx_ptr + m * dxsm, dx, dxsn, dxsc, N, C, NP, CP)
    s = _ld(s_ptr, ssn, 1, N, S, NP, SP)
    gs = _ld(dys_ptr, dyssn, 1, N, S, NP, SP)
    cs = tl.arange(0, SP)
    mean = tl.sum(s, axis=1) / S
    d = tl.where((cs < S)[None, :], s - mean[:, None], 0.0)
    rs = 1.0 / tl.sqrt(tl.sum(d * d, axis=1) / S + s_eps)
    sh = d * rs[:, None]
    mg = tl.sum(gs, axis=1) / S
    mgs = tl.sum(gs * sh, axis=1) / S
    ds = rs[:, None] * (gs - mg[:, None] - sh * mgs[:, None])
    ds += _ld(as_ptr, assn, 1, N, S, NP, SP)
    _st(ds_ptr, ds, dssn, 1, N, S, NP, SP)


@triton.jit
def _gelu_bwd(y, ys, dg, dgs, dy, dys, N, C2, S2, NP: tl.constexpr, YP: tl.constexpr,
              YSP: tl.constexpr):  # fmt: skip
    """dy of the gated GELU (blade-major); dys may alias dgs (elementwise, same layout)."""
    ms = NP * YP
    x0 = _ld(y, YP, 1, N, C2, NP, YP)
    sig = tl.sigmoid((x0 + x0 * x0 * x0 * _CUBIC) * _GELU_C)
    dot = tl.zeros((NP, YP), tl.float32)
    for m in range(16):
        dot += _ld(dg + m * ms, YP, 1, N, C2, NP, YP) * _ld(y + m * ms, YP, 1, N, C2, NP, YP)
    d0 = dot * sig * (1.0 - sig) * _GELU_C * (1.0 + x0 * x0 * (3.0 * _CUBIC))
    _st(dy, _ld(dg, YP, 1, N, C2, NP, YP) * sig + d0, YP, 1, N, C2, NP, YP)
    for m in range(1, 16):
        _st(dy + m * ms, _ld(dg + m * ms, YP, 1, N, C2, NP, YP) * sig, YP, 1, N, C2, NP, YP)
    s = _ld(ys, YSP, 1, N, S2, NP, YSP)
    g = _ld(dgs, YSP, 1, N, S2, NP, YSP)
    cdf = 0.5 * (1.0 + tl.math.erf(s * _INV_SQRT2))
    pdf = tl.exp(-0.5 * s * s) * _INV_SQRT_2PI
    _st(dys, g * (cdf + s * pdf), YSP, 1, N, S2, NP, YSP)


@triton.jit
def _ld16(ptr, ms, sn, N, C, NP: tl.constexpr, CP: tl.constexpr):
    """The 16 components (a tuple of (NP, CP) tiles) of a blade-major region."""
    return (
        _ld(ptr, sn, 1, N, C, NP, CP), _ld(ptr + ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 2 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 3 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 4 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 5 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 6 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 7 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 8 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 9 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 10 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 11 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 12 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 13 * ms, sn, 1, N, C, NP, CP),
        _ld(ptr + 14 * ms, sn, 1, N, C, NP, CP), _ld(ptr + 15 * ms, sn, 1, N, C, NP, CP),
    )  # fmt: skip


@triton.jit
def _pairs_bwd(z, dpr, dz, ref, N, C, NP: tl.constexpr, ZP: tl.constexpr, YP: tl.constexpr,
               PC: tl.constexpr, RC: tl.constexpr):  # fmt: skip
    """dz of `_pairs_fwd` for dpr; returns Σ dpr_join · join (the reference's gradient)."""
    ms = NP * ZP
    gref = tl.zeros((RC, PC), tl.float32)
    for r0 in range(0, N, RC):
        rn = N - r0
        zr = z + r0 * ZP
        dzr = dz + r0 * ZP
        gr = dpr + r0 * YP
        for c0 in range(0, C, PC):
            cn = C - c0
            l = _ld16(zr + c0, ms, ZP, rn, cn, RC, PC)
            r = _ld16(zr + C + c0, ms, ZP, rn, cn, RC, PC)
            g = _ld16(gr + c0, NP * YP, YP, rn, cn, RC, PC)
            a = gp_bwd_x(
            r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11], r[12],
            r[13], r[14], r[15], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9],
            g[10], g[11], g[12], g[13], g[14], g[15],
            )  # fmt: skip
            _st16(dzr + c0, a, ms, ZP, rn, cn, RC, PC, 1.0)
            b = gp_bwd_y(
            l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7], l[8], l[9], l[10], l[11], l[12],
            l[13], l[14], l[15], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9],
            g[10], g[11], g[12], g[13], g[14], g[15],
            )  # fmt: skip
            _st16(dzr + C + c0, b, ms, ZP, rn, cn, RC, PC, 1.0)
        for c0 in range(0, C, PC):
            cn = C - c0
            l = _ld16(zr + 2 * C + c0, ms, ZP, rn, cn, RC, PC)
            r = _ld16(zr + 3 * C + c0, ms, ZP, rn, cn, RC, PC)
            g = _ld16(gr + C + c0, NP * YP, YP, rn, cn, RC, PC)
            a = join_bwd_x(
            r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11], r[12],
            r[13], r[14], r[15], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9],
            g[10], g[11], g[12], g[13], g[14], g[15],
            )  # fmt: skip
            # Σ_o g[o]·J[o] = Σ_j l[j]·Jx(g)[j] (bilinearity): no forward recompute
            for m in tl.static_range(16):
                gref += l[m] * a[m]
            _st16(dzr + 2 * C + c0, a, ms, ZP, rn, cn, RC, PC, ref)
            b = join_bwd_y(
            l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7], l[8], l[9], l[10], l[11], l[12],
            l[13], l[14], l[15], g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9],
            g[10], g[11], g[12], g[13], g[14], g[15],
            )  # fmt: skip
            _st16(dzr + 3 * C + c0, b, ms, ZP, rn, cn, RC, PC, ref)
    return tl.sum(tl.sum(gref, axis=1), axis=0)


@triton.jit
def _attn_bwd(qkv, qkvs, pa, do, dos, dsa, dqkv, dqkvs, N, H, HK, HMV, HS, scale,
              DA: tl.constexpr, NP: tl.constexpr, QP: tl.constexpr, QSP: tl.constexpr,
              OP: tl.constexpr, OSP: tl.constexpr, HP: tl.constexpr, HSP: tl.constexpr,
              RQ: tl.constexpr, PREC: tl.constexpr):  # fmt: skip
    """dq, dk, dv (blade-major, into dqkv / dqkvs) from dO, in chunks of RQ query rows; dS of
    every head goes through dsa.

    Features (per channel): the 8 inner-product components, and with DA
    ``q₀² | ‖q‖² | 2q₀q_j`` against ``−‖k‖² | −k₀² | k₀k_j`` (q₀ = e123, q_j = e0ij)."""
    G = H // HK
    qms = NP * QP
    # dS = P ∘ (dP − rowsum(P ∘ dP)) per head, times the logit scale
    for h in range(H):
        kh = h // G
        vb = (H + HK + kh) * HMV
        for r0 in range(0, N, RQ):
            rn = N - r0
            p = _ld(pa + h * NP * NP + r0 * NP, NP, 1, rn, NP, RQ, NP)
            dp = tl.zeros((RQ, NP), tl.float32)
            for m in range(16):
                dom = _hrow(do, m, h * HMV, r0, N, HMV, NP, OP, HP, RQ)
                dp += tl.dot(dom, tl.trans(_head(qkv, m, vb, N, HMV, NP, QP, HP)),
                             input_precision=PREC)  # fmt: skip
            dosh = _ld(dos + r0 * OSP + h * HS, OSP, 1, rn, HS, RQ, HSP)
            vs = _ld(qkvs + (H + HK + kh) * HS, QSP, 1, N, HS, NP, HSP)
            dp += tl.dot(dosh, tl.trans(vs), input_precision=PREC)
            ds = p * (dp - tl.sum(p * dp, axis=1)[:, None]) * scale
            _st(dsa + h * NP * NP + r0 * NP, ds, NP, 1, rn, NP, RQ, NP)
    tl.debug_barrier()
    zero = tl.zeros((RQ, HP), tl.float32)
    for h in range(H):
        # dq of head h, row chunk by row chunk
        kh = h // G
        qb = h * HMV
        kb = (H + kh) * HMV
        k0 = _head(qkv, 14, kb, N, HMV, NP, QP, HP)
        for r0 in range(0, N, RQ):
            rn = N - r0
            ds = _ld(dsa + h * NP * NP + r0 * NP, NP, 1, rn, NP, RQ, NP)
            dq_at = dqkv + r0 * QP + qb
            for i in range(7):  # inner-product blades but e123
                m = _ip_blade(i)
                dq = tl.dot(ds, _head(qkv, m, kb, N, HMV, NP, QP, HP), input_precision=PREC)
                _st(dq_at + m * qms, dq, QP, 1, rn, HMV, RQ, HP)
            for i in range(5):  # no feature: e0, e01-e03, e0123
                m = tl.where(i == 0, 1, tl.where(i == 4, 15, i + 4))
                _st(dq_at + m * qms, zero, QP, 1, rn, HMV, RQ, HP)
            q0 = _hrow(qkv, 14, qb, r0, N, HMV, NP, QP, HP, RQ)
            dq0 = tl.dot(ds, k0, input_precision=PREC)
            if DA:
                kk = tl.zeros((NP, HP), tl.float32)
                for j in range(11, 14):
                    kj = _head(qkv, j, kb, N, HMV, NP, QP, HP)
                    kk += kj * kj
                dfb = tl.dot(ds, -(k0 * k0), input_precision=PREC)
                dq0 += 2.0 * q0 * tl.dot(ds, -kk, input_precision=PREC)
                for j in range(11, 14):
                    qj = _hrow(qkv, j, qb, r0, N, HMV, NP, QP, HP, RQ)
                    kj = _head(qkv, j, kb, N, HMV, NP, QP, HP)
                    dfj = tl.dot(ds, k0 * kj, input_precision=PREC)
                    dq0 += 2.0 * qj * dfj
                    _st(dq_at + j * qms, 2.0 * qj * dfb + 2.0 * q0 * dfj, QP, 1, rn, HMV, RQ, HP)
            else:
                for j in range(11, 14):
                    _st(dq_at + j * qms, zero, QP, 1, rn, HMV, RQ, HP)
            _st(dq_at + 14 * qms, dq0, QP, 1, rn, HMV, RQ, HP)
            ks = _ld(qkvs + (H + kh) * HS, QSP, 1, N, HS, NP, HSP)
            _st(dqkvs + r0 * QSP + h * HS, tl.dot(ds, ks, input_precision=PREC), QSP, 1, rn, HS,
                RQ, HSP)  # fmt: skip
    zk = tl.zeros((NP, HP), tl.float32)
    for kh in range(HK):
        # dk, dv of kv head kh: sums over the G query heads that share it and their row chunks
        kb = (H + kh) * HMV
        vb = (H + HK + kh) * HMV
        k0 = _head(qkv, 14, kb, N, HMV, NP, QP, HP)
        for m in range(16):
            dv = tl.zeros((NP, HP), tl.float32)
            for g in range(G):
                h = kh * G + g
                for r0 in range(0, N, RQ):
                    p = _ld(pa + h * NP * NP + r0 * NP, NP, 1, N - r0, NP, RQ, NP)
                    dom = _hrow(do, m, h * HMV, r0, N, HMV, NP, OP, HP, RQ)
                    dv += tl.dot(tl.trans(p), dom, input_precision=PREC)
            _st(dqkv + m * qms + vb, dv, QP, 1, N, HMV, NP, HP)
        for i in range(8):
            m = _ip_blade(i)
            dk = tl.zeros((NP, HP), tl.float32)
            for g in range(G):
                h = kh * G + g
                for r0 in range(0, N, RQ):
                    dst = tl.trans(_ld(dsa + h * NP * NP + r0 * NP, NP, 1, N - r0, NP, RQ, NP))
                    dk += tl.dot(dst, _hrow(qkv, m, h * HMV, r0, N, HMV, NP, QP, HP, RQ),
                                 input_precision=PREC)  # fmt: skip
                    if DA:
                        if m == 14:
                            q0 = _hrow(qkv, 14, h * HMV, r0, N, HMV, NP, QP, HP, RQ)
                            qq = tl.zeros((RQ, HP), tl.float32)
                            for j in range(11, 14):
                                qj = _hrow(qkv, j, h * HMV, r0, N, HMV, NP, QP, HP, RQ)
                                qq += qj * qj
                                kj = _head(qkv, j, kb, N, HMV, NP, QP, HP)
                                dk += kj * tl.dot(dst, 2.0 * q0 * qj, input_precision=PREC)
                            dk += -2.0 * k0 * tl.dot(dst, qq, input_precision=PREC)
            _st(dqkv + m * qms + kb, dk, QP, 1, N, HMV, NP, HP)
        for i in range(5):
            m = tl.where(i == 0, 1, tl.where(i == 4, 15, i + 4))
            _st(dqkv + m * qms + kb, zk, QP, 1, N, HMV, NP, HP)
        for j in range(11, 14):
            dk = tl.zeros((NP, HP), tl.float32)
            if DA:
                kj = _head(qkv, j, kb, N, HMV, NP, QP, HP)
                for g in range(G):
                    h = kh * G + g
                    for r0 in range(0, N, RQ):
                        dst = tl.trans(_ld(dsa + h * NP * NP + r0 * NP, NP, 1, N - r0, NP, RQ,
                                           NP))  # fmt: skip
                        q0 = _hrow(qkv, 14, h * HMV, r0, N, HMV, NP, QP, HP, RQ)
                        qj = _hrow(qkv, j, h * HMV, r0, N, HMV, NP, QP, HP, RQ)
                        dk += -2.0 * kj * tl.dot(dst, q0 * q0, input_precision=PREC)
                        dk += k0 * tl.dot(dst, 2.0 * q0 * qj, input_precision=PREC)
            _st(dqkv + j * qms + kb, dk, QP, 1, N, HMV, NP, HP)
        dks = tl.zeros((NP, HSP), tl.float32)
        dvs = tl.zeros((NP, HSP), tl.float32)
        for g in range(G):
            h = kh * G + g
            for r0 in range(0, N, RQ):
                rn = N - r0
                ds = _ld(dsa + h * NP * NP + r0 * NP, NP, 1, rn, NP, RQ, NP)
                p = _ld(pa + h * NP * NP + r0 * NP, NP, 1, rn, NP, RQ, NP)
                qs = _ld(qkvs + r0 * QSP + h * HS, QSP, 1, rn, HS, RQ, HSP)
                dks += tl.dot(tl.trans(ds), qs, input_precision=PREC)
                dosh = _ld(dos + r0 * OSP + h * HS, OSP, 1, rn, HS, RQ, HSP)
                dvs += tl.dot(tl.trans(p), dosh, input_precision=PREC)
        _st(dqkvs + (H + kh) * HS, dks, QSP, 1, N, HS, NP, HSP)
        _st(dqkvs + (H + HK + kh) * HS, dvs, QSP, 1, N, HS, NP, HSP)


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


@triton.jit
def _ref_of(x, N, C, NP: tl.constexpr, CP: tl.constexpr):
    """The join's reference scale: mean of the block input's e123 component (x token-major)."""
    return tl.sum(tl.sum(_ld(x + 14, C * 16, 16, N, C, NP, CP), axis=1), axis=0) / (N * C)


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


def _precision(dtype: torch.dtype, device: torch.device) -> str:
    # every dot here takes fp32 operands (the workspace is fp32): bf16 / fp16 inputs run TF32
    if dtype == torch.float32:
        return default_precision(dtype, device)
    return "ieee" if INTERPRET else "tf32"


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
    kw = _kernel_kwargs(sh, distance_aware, causal, _precision(x.dtype, x.device), False)
    ws = torch.empty((bsz, kw["F_SIZE"]), device=x.device, dtype=torch.float32)
    y = empty(x.shape, x.device, x.dtype)
    ys = empty(s.shape, s.device, s.dtype)
    if bsz:
        launch(_block_fwd_kernel, (bsz,), x, s, y, ys, ws, *weights, sh.N, float(eps),
               _S_LN_EPS, _scale(sh, distance_aware), **kw)  # fmt: skip
    return y, ys, ws


def _backward(x, s, dy, dys, ws, weights, sh, distance_aware, causal, eps):
    bsz = x.shape[0]
    kw = _kernel_kwargs(sh, distance_aware, causal, _precision(x.dtype, x.device), True)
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
