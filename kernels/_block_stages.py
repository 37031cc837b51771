"""The stages of the fused P-GATr block kernels (``hpga_kernels.pgatr_block``) as ``@triton.jit``
helpers: tile loads and stores, the blade tables as index arithmetic, and each stage's forward
and backward on one sequence's blade-major workspace (the layout is described in
``pgatr_block``'s module docstring).
"""

import math

import triton
import triton.language as tl

from hpga_fast.pga.layers import GELU_C

from ._bilinear_generated import gp_bwd_x, gp_bwd_y, gp_fwd, join_bwd_x, join_bwd_y, join_fwd

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

_GELU_C = tl.constexpr(GELU_C)
_CUBIC = tl.constexpr(0.044715)
_INV_SQRT2 = tl.constexpr(1.0 / math.sqrt(2.0))
_INV_SQRT_2PI = tl.constexpr(1.0 / math.sqrt(2.0 * math.pi))

# the 9 basis maps' values (hpga_fast.pga.tables.equi_linear_basis): grade projections by grade,
# and the e0-maps (x ↦ e0 ∧ ⟨x⟩_k) into grades 1..4
_VG0, _VG1, _VG2 = tl.constexpr(1.0), tl.constexpr(0.5), tl.constexpr(1.0 / math.sqrt(6.0))
_VE_MID = tl.constexpr(1.0 / math.sqrt(3.0))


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


@triton.jit
def _ref_of(x, N, C, NP: tl.constexpr, CP: tl.constexpr):
    """The join's reference scale: mean of the block input's e123 component (x token-major)."""
    return tl.sum(tl.sum(_ld(x + 14, C * 16, 16, N, C, NP, CP), axis=1), axis=0) / (N * C)
