"""Equivariant linear map as blade-batched GEMMs: no folded weight, ~32 of 256 MACs.

The folded GEMM of `equi_linear` multiplies by a (16·in × 16·out) matrix of which each channel
pair's 16 × 16 block holds only 24 non-zeros (the 9 basis maps: five grade projections, four
left-multiplications by e0), so it does ≈ 10× the necessary multiply-adds. Here every output
blade b is the sum of at most two terms, each a plain channel GEMM:

    y[m, :, b] = x[m, :, b] @ Wp[:, :, b]          (projection onto grade(b), Wp = scale · coeffs)
               + x[m, :, src(b)] @ We[:, :, b]     (e0-term, for the 8 blades that have one)

One program loads a tile of rows × input channels × all 16 blades once (contiguous 64-byte
rows), permutes it to (16, rows, channels) in registers and runs both terms as 16-batch
``tl.dot``s against blade-major weight tiles; the e0-term's sources are a second load of the
same (cached) rows with the blades permuted. The weights are prepared once per call by a small
kernel into ``W (2, out, in, 16)`` (projection and e0 maps per output blade, the basis
normalisation folded in): 32·in·out values instead of the folded 256·in·out. Blade 0 also
takes ``s @ w_s2mv.T`` and the bias; the scalar outputs ``x[..., 0] @ w_mv2s.T + s @ w_s2s.T``
come out of the same programs.

Backward: grad-input is the same kernel on the transposed basis (the projections are their own
transpose; the e0-term of input blade j reads the output blade e0·j, with the prepared weights
read transposed through their strides). Weight gradients: per-blade products ``gy_bᵀ x_src``
batched the same way, reduced over row chunks into per-chunk partials (no atomics) and summed
per map at the end, laid out like `_fold.unfold_partials`' result.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import torch
import triton
import triton.language as tl

from hpga_fast.pga import tables

from ._fold import (
    cast_weight_grads,
    fold_dims,
    grad_bounds,
    grad_views,
    upstream_grads,
    weight_dtypes,
)
from ._launch import launch
from ._mv_rows import bucket, cdiv, dot_f32, next_pow2, num_sms, tune_bench

# ---------------------------------------------------------------------------------------------
# Constants: per-blade tables derived from the basis
# ---------------------------------------------------------------------------------------------

_INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
_SINGLE = os.environ.get("HPGA_AUTOTUNE", "1") == "0"  # see _mv_rows.SINGLE_CONFIG
_POISON = False  # tests: fill outputs with NaN before the launch
_N_MAPS = 9


@functools.lru_cache(maxsize=1)
def _basis_structure():
    """Per-blade structure of the basis ``[a, out blade, in blade]``.

    Returns (scale (9,), pmap (16,), emap (16,), esrc (16,)): output blade b is reached by the
    projection map pmap[b] from blade b, and (emap[b] >= 0) by map emap[b] from blade esrc[b].
    Raises if the basis is not of that form (one value per map, at most two terms per blade).
    """
    basis = tables.equi_linear_basis()
    nz = basis != 0
    scale = np.zeros(_N_MAPS)
    for a in range(_N_MAPS):
        vals = basis[a][nz[a]]
        if not np.allclose(vals, vals[0]) or nz[a].sum(1).max() > 1:
            raise AssertionError("equi_linear_basis is not in the expected sparse form")
        scale[a] = vals[0]
    pmap = np.full(16, -1)
    emap = np.full(16, -1)
    esrc = np.zeros(16, dtype=np.int64)
    for b in range(16):
        for a in range(_N_MAPS):
            srcs = np.nonzero(nz[a, b])[0]
            if not len(srcs):
                continue
            if srcs[0] == b and pmap[b] < 0:
                pmap[b] = a
            elif emap[b] < 0:
                emap[b], esrc[b] = a, srcs[0]
            else:
                raise AssertionError("equi_linear_basis: more than two terms reach a blade")
    if (pmap < 0).any():
        raise AssertionError("equi_linear_basis: a blade without its grade projection")
    # the transpose keeps this form: the projections are diagonal, e0 maps one blade to one
    if len(set(esrc[emap >= 0].tolist())) != int((emap >= 0).sum()):
        raise AssertionError("equi_linear_basis: an e0 source feeds two blades")
    return scale, pmap, emap, esrc


@functools.lru_cache(maxsize=16)
def _tables(device: torch.device):
    """Device tensors: scale_ext (10,) f32 (index 9 = 0: no map), wmap (32,) i32 (the prepared
    weight's maps: 16 projections, then 16 e0-terms, 9 where none), fwd (2, 16) i32 and bwd
    (2, 16) i32 tables: row 0 the e0-term's source blade (-1: none), row 1 the blade of the
    prepared e0 weight it uses."""
    scale, pmap, emap, esrc = _basis_structure()
    fwd = np.full((2, 16), -1, dtype=np.int32)
    bwd = np.full((2, 16), -1, dtype=np.int32)
    for b in range(16):
        if emap[b] >= 0:
            fwd[0, b], fwd[1, b] = esrc[b], b
            # transposed: input blade esrc[b] receives from output blade b with the same weight
            bwd[0, esrc[b]], bwd[1, esrc[b]] = b, b
    wmap = np.concatenate([pmap, np.where(emap >= 0, emap, _N_MAPS)]).astype(np.int32)
    f = dict(device=device)
    return (
        torch.as_tensor(np.concatenate([scale, [0.0]]), dtype=torch.float32, **f),
        torch.as_tensor(wmap, **f),
        torch.as_tensor(fwd, **f),
        torch.as_tensor(bwd, **f),
    )


def _cfg(bm, bn, bk, warps, stages):
    return triton.Config({"BLOCK_M": bm, "BLOCK_N": bn, "BLOCK_K": bk}, num_warps=warps,
                         num_stages=stages)  # fmt: skip


# The 16-batch dots keep (16, rows, channels) tiles in registers and stage them through shared
# memory, 16x a plain GEMM tile: small tiles, one stage. Compiled for sm_90
# (scripts/ptxas_report.py blade, TF32): the first config of each list spills nothing
# (245 / 255 registers, 96 / 48 KB shared); the others spill under 100 bytes.
_MM_CONFIGS = [
    _cfg(32, 16, 16, 8, 1),
    _cfg(64, 16, 16, 8, 1),
    _cfg(16, 16, 16, 4, 1),
]
_MM_CONFIGS_INTERPRET = [_cfg(16, 16, 16, 4, 1)]
_WG_CONFIGS = [
    _cfg(16, 16, 16, 4, 1),
    _cfg(32, 16, 16, 8, 1),
]
_WG_CONFIGS_INTERPRET = [_cfg(16, 16, 16, 4, 1)]


def _prune(configs, named_args, **kwargs):
    """No channel tile wider than the channel counts need (16 is tl.dot's minimum)."""
    lim = {
        "BLOCK_N": max(named_args["C_OUT"], named_args["S_OUT"], 1),
        "BLOCK_K": max(named_args["C_IN"], named_args["S_IN"], 1),
    }
    lim = {k: max(16, next_pow2(v)) for k, v in lim.items()}
    kept = [c for c in configs if all(c.kwargs[k] <= v for k, v in lim.items())]
    return kept or configs[:1]


def _tuned(configs, interpret_configs):
    """The kernels' autotuner: keyed on the row bucket and channel counts, pruned by `_prune`."""
    return triton.autotune(
        configs=interpret_configs if _INTERPRET else configs[: 1 if _SINGLE else None],
        key=["M_BUCKET", "C_IN", "S_IN", "C_OUT", "S_OUT"],
        prune_configs_by={"early_config_prune": _prune},
        do_bench=tune_bench,
    )


# ---------------------------------------------------------------------------------------------
# Weight preparation kernel
# ---------------------------------------------------------------------------------------------


@triton.jit
def _prep_kernel(c_ptr, wmap_ptr, scale_ptr, w_ptr, N, sc_o, sc_i, sc_a, OUT_IN, IN,
                 BLOCK: tl.constexpr):  # fmt: skip
    """W[t, o, i, b] = scale[m] · coeffs[o, i, m] with m = wmap[16 t + b] (0 where m = 9)."""
    e = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    live = e < N
    tb = e // OUT_IN  # 16 t + b, with e = ((16 t + b) · out + o) · in + i
    r = e % OUT_IN
    o = r // IN
    i = r % IN
    m = tl.load(wmap_ptr + tb, mask=live, other=9)
    sc = tl.load(scale_ptr + m, mask=live, other=0.0)
    c = tl.load(c_ptr + o * sc_o + i * sc_i + m * sc_a, mask=live & (m < 9), other=0.0)
    t = tb // 16
    b = tb % 16
    dst = ((t * (OUT_IN // IN) + o) * IN + i) * 16 + b
    tl.store(w_ptr + dst, (c.to(tl.float32) * sc).to(w_ptr.dtype.element_ty), mask=live)


# ---------------------------------------------------------------------------------------------
# Forward kernel (also the grad-input kernel, on the transposed tables)
# ---------------------------------------------------------------------------------------------


@_tuned(_MM_CONFIGS, _MM_CONFIGS_INTERPRET)
@triton.jit
def _blade_mm_kernel(
    a_ptr, as_ptr, w_ptr, wsm_ptr, wms_ptr, wss_ptr, bias_ptr, bs_ptr, y_ptr, ys_ptr, tab_ptr,
    M, C_IN, S_IN, C_OUT, S_OUT, M_BUCKET,
    s_am, s_ac, s_ab, s_asm, s_asc,
    s_wt, s_wk, s_wn, s_smk, s_smn, s_msk, s_msn, s_ssk, s_ssn,
    s_ym, s_yc, s_yb, s_ysm, s_ysc,
    HAS_SM: tl.constexpr, HAS_MS: tl.constexpr, HAS_SS: tl.constexpr,
    HAS_BIAS: tl.constexpr, HAS_BIAS_S: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr,
):
    """Program (row tile, channel tile): all 16 blades of y (output channels < C_OUT) and the
    scalar outputs (channels < S_OUT) of BLOCK_M rows.

    W is the prepared weight read as B[t, b, k, n] = w[t·s_wt + k·s_wk + n·s_wn + b] (t = 0:
    projections, 1: e0-terms); tab row 0 = each blade's e0 source (-1: none), row 1 = the blade
    of W[1] holding that term's weights.
    """
    pid_m = tl.program_id(0)
    pid_n = tl.program_id(1)
    rm = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rm < M
    rm64 = tl.where(row_ok, rm, 0).to(tl.int64)
    rn = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    rk = tl.arange(0, BLOCK_K)
    rb = tl.arange(0, 16)
    esrc = tl.load(tab_ptr + rb)
    has_e = esrc >= 0
    esrc = tl.where(has_e, esrc, 0)
    ewb = tl.where(has_e, tl.load(tab_ptr + 16 + rb), 0)
    n_mv = rn < C_OUT
    rn_mv = tl.where(n_mv, rn, 0)
    n_s = rn < S_OUT
    rn_s = tl.where(n_s, rn, 0)
    is0 = (rb == 0)[:, None, None]

    acc = tl.zeros((16, BLOCK_M, BLOCK_N), dtype=tl.float32)
    acc_s = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
    for k in range(0, C_IN, BLOCK_K):
        kk = k + rk
        k_ok = kk < C_IN
        kk_ld = tl.where(k_ok, kk, 0)
        # (blades, rows, channels) tiles, addressed directly in that order (no register
        # permute: the loads still coalesce along the contiguous blade axis)
        x_row = a_ptr + rm64[None, :, None] * s_am + kk_ld[None, None, :] * s_ac
        x_msk = row_ok[None, :, None] & k_ok[None, None, :]
        xp = tl.load(x_row + rb[:, None, None] * s_ab, mask=x_msk, other=0.0)
        xe = tl.load(x_row + esrc[:, None, None] * s_ab, mask=x_msk & has_e[:, None, None],
                     other=0.0)  # fmt: skip
        w_off = kk_ld[None, :, None] * s_wk + rn_mv[None, None, :] * s_wn
        w_msk = k_ok[None, :, None] & n_mv[None, None, :]
        wp = tl.load(w_ptr + w_off + rb[:, None, None], mask=w_msk, other=0.0)
        we = tl.load(w_ptr + s_wt + w_off + ewb[:, None, None],
                     mask=w_msk & has_e[:, None, None], other=0.0)  # fmt: skip
        if DOT_F32:
            xp = xp.to(tl.float32)
            xe = xe.to(tl.float32)
            wp = wp.to(tl.float32)
            we = we.to(tl.float32)
        acc = tl.dot(xp, wp, acc, input_precision=PRECISION)
        acc = tl.dot(xe, we, acc, input_precision=PRECISION)
        if HAS_MS:
            # scalar outputs from blade 0 (a third load of the same cached rows)
            x0 = tl.load(a_ptr + rm64[:, None] * s_am + kk_ld[None, :] * s_ac,
                         mask=row_ok[:, None] & k_ok[None, :], other=0.0)  # fmt: skip
            wms = tl.load(wms_ptr + kk_ld[:, None] * s_msk + rn_s[None, :] * s_msn,
                          mask=k_ok[:, None] & n_s[None, :], other=0.0)  # fmt: skip
            if DOT_F32:
                x0 = x0.to(tl.float32)
                wms = wms.to(tl.float32)
            else:
                wms = wms.to(x0.dtype)
            acc_s = tl.dot(x0, wms, acc_s, input_precision=PRECISION)
    if HAS_SM or HAS_SS:
        acc_0 = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
        for k in range(0, S_IN, BLOCK_K):
            kk = k + rk
            k_ok = kk < S_IN
            kk_ld = tl.where(k_ok, kk, 0)
            sv = tl.load(as_ptr + rm64[:, None] * s_asm + kk_ld[None, :] * s_asc,
                         mask=row_ok[:, None] & k_ok[None, :], other=0.0)  # fmt: skip
            if DOT_F32:
                sv = sv.to(tl.float32)
            if HAS_SM:
                wsm = tl.load(wsm_ptr + kk_ld[:, None] * s_smk + rn_mv[None, :] * s_smn,
                              mask=k_ok[:, None] & n_mv[None, :], other=0.0)  # fmt: skip
                wsm = wsm.to(sv.dtype)
                acc_0 = tl.dot(sv, wsm, acc_0, input_precision=PRECISION)
            if HAS_SS:
                wss = tl.load(wss_ptr + kk_ld[:, None] * s_ssk + rn_s[None, :] * s_ssn,
                              mask=k_ok[:, None] & n_s[None, :], other=0.0)  # fmt: skip
                wss = wss.to(sv.dtype)
                acc_s = tl.dot(sv, wss, acc_s, input_precision=PRECISION)
        acc += tl.where(is0, acc_0[None, :, :], 0.0)
    if HAS_BIAS:
        bias = tl.load(bias_ptr + rn_mv, mask=n_mv, other=0.0).to(tl.float32)
        acc += tl.where(is0, bias[None, None, :], 0.0)
    y_ptrs = (y_ptr + rb[:, None, None] * s_yb + rm64[None, :, None] * s_ym
              + rn_mv[None, None, :] * s_yc)  # fmt: skip
    tl.store(y_ptrs, acc.to(y_ptr.dtype.element_ty),
             mask=row_ok[None, :, None] & n_mv[None, None, :])  # fmt: skip
    if HAS_MS or HAS_SS:
        if HAS_BIAS_S:
            acc_s += tl.load(bs_ptr + rn_s, mask=n_s, other=0.0).to(tl.float32)[None, :]
        ys_ptrs = ys_ptr + rm64[:, None] * s_ysm + rn_s[None, :] * s_ysc
        tl.store(ys_ptrs, acc_s.to(ys_ptr.dtype.element_ty), mask=row_ok[:, None] & n_s[None, :])


# ---------------------------------------------------------------------------------------------
# Backward kernel: weight gradients through per-chunk partials
# ---------------------------------------------------------------------------------------------


@_tuned(_WG_CONFIGS, _WG_CONFIGS_INTERPRET)
@triton.jit
def _blade_wgrad_kernel(
    x_ptr, s_ptr, gy_ptr, gs_ptr, part_ptr, tab_ptr, wmap_ptr, scale_ptr,
    M, C_IN, S_IN, C_OUT, S_OUT, M_BUCKET, CHUNK, PART_STRIDE, E0, E1, E2, E3, E4,
    s_xm, s_xc, s_xb, s_sm, s_sc, s_gm, s_gc, s_gb, s_hm, s_hc,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr,
):
    """Program (tile, which, split), over the split's CHUNK rows. which 0: d coeffs for an
    (out BLOCK_N, in BLOCK_K) tile: per blade ``gy_bᵀ x_b`` and ``gy_bᵀ x_src(b)`` (16-batch
    dots), summed per map at the end, and d bias; 1: d w_s2mv = gy_0ᵀ s; 2: d w_mv2s = gsᵀ x_0
    and d b_s; 3: d w_s2s = gsᵀ s."""
    pid = tl.program_id(0)
    which = tl.program_id(1)
    split = tl.program_id(2)
    num_i = tl.cdiv(tl.maximum(C_IN, S_IN), BLOCK_K)
    ro = (pid // num_i) * BLOCK_N + tl.arange(0, BLOCK_N)
    ri = (pid % num_i) * BLOCK_K + tl.arange(0, BLOCK_K)
    rr = tl.arange(0, BLOCK_M)
    rb = tl.arange(0, 16)
    row_start = split * CHUNK
    row_end = tl.minimum(row_start + CHUNK, M)
    base = part_ptr + split.to(tl.int64) * PART_STRIDE
    first_i = (pid % num_i) == 0
    if which == 0:
        o_ok = ro < C_OUT
        i_ok = ri < C_IN
        ro_ld = tl.where(o_ok, ro, 0)
        ri_ld = tl.where(i_ok, ri, 0)
        if (pid // num_i) * BLOCK_N < C_OUT:
            esrc = tl.load(tab_ptr + rb)
            has_e = esrc >= 0
            esrc = tl.where(has_e, esrc, 0)
            tp = tl.zeros((16, BLOCK_N, BLOCK_K), dtype=tl.float32)
            te = tl.zeros((16, BLOCK_N, BLOCK_K), dtype=tl.float32)
            csum = tl.zeros((BLOCK_N,), dtype=tl.float32)
            for r0 in range(row_start, row_end, BLOCK_M):
                rows = r0 + rr
                r_ok = rows < row_end
                rows64 = tl.where(r_ok, rows, 0).to(tl.int64)
                gt = tl.load(
                    gy_ptr + rb[:, None, None] * s_gb + ro_ld[None, :, None] * s_gc
                    + rows64[None, None, :] * s_gm,
                    mask=o_ok[None, :, None] & r_ok[None, None, :], other=0.0,
                )  # (blades, out, rows)
                x_row = x_ptr + rows64[None, :, None] * s_xm + ri_ld[None, None, :] * s_xc
                x_msk = r_ok[None, :, None] & i_ok[None, None, :]
                xp = tl.load(x_row + rb[:, None, None] * s_xb, mask=x_msk, other=0.0)
                xe = tl.load(x_row + esrc[:, None, None] * s_xb, mask=x_msk & has_e[:, None, None],
                             other=0.0)  # fmt: skip
                if DOT_F32:
                    gt = gt.to(tl.float32)
                    xp = xp.to(tl.float32)
                    xe = xe.to(tl.float32)
                tp = tl.dot(gt, xp, tp, input_precision=PRECISION)
                te = tl.dot(gt, xe, te, input_precision=PRECISION)
                if first_i:
                    g0 = tl.load(gy_ptr + rows64[None, :] * s_gm + ro_ld[:, None] * s_gc,
                                 mask=o_ok[:, None] & r_ok[None, :], other=0.0)  # fmt: skip
                    csum += tl.sum(g0.to(tl.float32), axis=1)
            # per map: Σ over its blades, times the basis normalisation
            pm = tl.load(wmap_ptr + rb)
            em = tl.load(wmap_ptr + 16 + rb)
            msk = o_ok[:, None] & i_ok[None, :]
            for a in tl.static_range(9):
                sel = ((pm == a)[:, None, None]).to(tl.float32)
                sel_e = ((em == a)[:, None, None]).to(tl.float32)
                g = tl.sum(tp * sel + te * sel_e, axis=0) * tl.load(scale_ptr + a)
                tl.store(base + ro[:, None] * (C_IN * 9) + ri[None, :] * 9 + a, g, mask=msk)
            if first_i:
                tl.store(base + E3 + ro, csum, mask=o_ok)
    else:
        # the scalar weights: one 2-D GEMM each, G (rows, o) from gy[:, :, 0] or gs, X from
        # s or x[:, :, 0]
        g_is_s = which >= 2
        x_is_s = which != 2
        n_o = tl.where(g_is_s, S_OUT, C_OUT)
        n_i = tl.where(x_is_s, S_IN, C_IN)
        o_ok = ro < n_o
        i_ok = ri < n_i
        ro_ld = tl.where(o_ok, ro, 0)
        ri_ld = tl.where(i_ok, ri, 0)
        live = ((pid // num_i) * BLOCK_N < n_o) & (((pid % num_i) * BLOCK_K < n_i) | first_i)
        if live:
            acc = tl.zeros((BLOCK_N, BLOCK_K), dtype=tl.float32)
            csum = tl.zeros((BLOCK_N,), dtype=tl.float32)
            # the selection as vector masks (the interpreter rejects a scalar in a load mask)
            sel_o = ro * 0 + which
            sel_i = ri * 0 + which
            for r0 in range(row_start, row_end, BLOCK_M):
                rows = r0 + rr
                r_ok = rows < row_end
                rows64 = tl.where(r_ok, rows, 0).to(tl.int64)
                gt = tl.load(gy_ptr + rows64[None, :] * s_gm + ro_ld[:, None] * s_gc,
                             mask=(o_ok & (sel_o < 2))[:, None] & r_ok[None, :], other=0.0)
                gt += tl.load(gs_ptr + rows64[None, :] * s_hm + ro_ld[:, None] * s_hc,
                              mask=(o_ok & (sel_o >= 2))[:, None] & r_ok[None, :], other=0.0)
                xt = tl.load(x_ptr + rows64[:, None] * s_xm + ri_ld[None, :] * s_xc,
                             mask=r_ok[:, None] & (i_ok & (sel_i == 2))[None, :], other=0.0)
                xt += tl.load(s_ptr + rows64[:, None] * s_sm + ri_ld[None, :] * s_sc,
                              mask=r_ok[:, None] & (i_ok & (sel_i != 2))[None, :], other=0.0)
                if DOT_F32:
                    gt = gt.to(tl.float32)
                    xt = xt.to(tl.float32)
                acc = tl.dot(gt, xt, acc, input_precision=PRECISION)
                csum += tl.sum(gt.to(tl.float32), axis=1)
            off = tl.where(
                which == 1, E0 + ro[:, None] * S_IN + ri[None, :],
                tl.where(which == 2, E1 + ro[:, None] * C_IN + ri[None, :],
                         E2 + ro[:, None] * S_IN + ri[None, :]),
            )  # fmt: skip
            tl.store(base + off, acc, mask=o_ok[:, None] & i_ok[None, :])
            if (which == 2) & first_i:
                tl.store(base + E4 + ro, csum, mask=o_ok)


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _empty(shape, device, dtype):
    out = torch.empty(shape, device=device, dtype=dtype)
    if _POISON:
        out.fill_(float("nan"))
    return out


def _prepare(coeffs: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The blade-major weights ``W (2, out, in, 16)`` in ``dtype`` (one launch)."""
    out_c, in_c = coeffs.shape[:2]
    scale, wmap, _, _ = _tables(coeffs.device)
    w = torch.empty((2, out_c, in_c, 16), device=coeffs.device, dtype=dtype)
    n = w.numel()
    if n:
        block = 1024
        launch(_prep_kernel, (cdiv(n, block),),
            coeffs, wmap, scale, w, n, *coeffs.stride(), out_c * in_c, in_c,
            BLOCK=block, num_warps=4,
        )
    return w


def _launch_mm(a, a_s, w, w_strides, wsm, sm_strides, wms, ms_strides, wss, ss_strides,
               bias, b_s, c_out, s_out, transposed, precision):
    """``(y (M, c_out, 16), ys (M, s_out) | None)`` from A (M, C_IN, 16) and A_s (M, S_IN)|None.

    w_strides = (t, k, n) strides of the prepared weight read as B[t, b, k, n]; the scalar
    weights' strides likewise (k, n). ``transposed`` selects the grad-input table."""
    m, c_in = a.shape[0], a.shape[1]
    s_in = a_s.shape[1] if a_s is not None else 0
    dev, dtype = a.device, a.dtype
    y = _empty((m, c_out, 16), dev, dtype)
    ys = _empty((m, s_out), dev, dtype) if s_out else None
    if m == 0 or (c_out == 0 and s_out == 0):
        return y, ys
    _, _, fwd, bwd = _tables(dev)
    has_sm = wsm is not None and s_in > 0
    has_ms = wms is not None and c_in > 0 and s_out > 0
    has_ss = wss is not None and s_in > 0 and s_out > 0
    if s_out and not (has_ms or has_ss):
        ys.zero_()  # no term reaches s_out (e.g. only a bias): the kernel writes it otherwise
        if b_s is not None:
            ys += b_s.to(dtype)
    dummy = a

    def grid(meta):
        return (cdiv(m, meta["BLOCK_M"]), cdiv(max(c_out, s_out), meta["BLOCK_N"]))

    launch(_blade_mm_kernel, grid,
        a, a_s if a_s is not None else dummy, w, wsm if wsm is not None else dummy,
        wms if wms is not None else dummy, wss if wss is not None else dummy,
        bias if bias is not None else dummy, b_s if b_s is not None else dummy,
        y, ys if ys is not None else y, bwd if transposed else fwd,
        m, c_in, s_in, c_out, s_out, bucket(m),
        *a.stride(), *(a_s.stride() if a_s is not None else (0, 0)),
        *w_strides, *sm_strides, *ms_strides, *ss_strides,
        *y.stride(), *(ys.stride() if ys is not None else (0, 0)),
        HAS_SM=has_sm, HAS_MS=has_ms, HAS_SS=has_ss,
        HAS_BIAS=bias is not None, HAS_BIAS_S=b_s is not None and (has_ms or has_ss),
        PRECISION=precision, DOT_F32=dot_f32(dtype),
    )
    return y, ys


def _launch_wgrad(x, s, gy, gs, dims, precision):
    """All six parameter gradients (float32 views of one buffer, `unfold_partials`' layout)."""
    m = x.shape[0]
    o, i, si, so = dims.out_mv, dims.in_mv, dims.in_s, dims.out_s
    bounds = grad_bounds(dims)
    dev = x.device
    # enough programs to fill the GPU: ≈ 4 waves over the 4 weight kinds' 16 × 16 tiles
    tiles = 4 * cdiv(max(o, so, 1), 16) * cdiv(max(i, si, 1), 16)
    split = max(1, min(cdiv(4 * num_sms(dev), tiles), cdiv(m, 256),
                       (256 << 20) // max(4 * bounds[-1], 1)))  # fmt: skip
    chunk = cdiv(max(m, 1), split)
    split = cdiv(max(m, 1), chunk)
    part = torch.zeros((split, max(bounds[-1], 1)), device=dev, dtype=torch.float32)
    if m and bounds[-1]:
        scale, wmap, fwd, _ = _tables(dev)
        dummy = x
        gs_ = gs if gs is not None and so > 0 else gy[:, :, 0]
        s_ = s if s is not None and si > 0 else x[:, :, 0]

        def grid(meta):
            return (cdiv(max(o, so, 1), meta["BLOCK_N"])
                    * cdiv(max(i, si, 1), meta["BLOCK_K"]), 4, split)  # fmt: skip

        launch(_blade_wgrad_kernel, grid,
            x, s_ if s_ is not None else dummy, gy, gs_, part, fwd, wmap, scale,
            m, i, si if s is not None else 0, o, so if gs is not None else 0, bucket(m), chunk,
            part.stride(0), *bounds[:5],
            *x.stride(), *s_.stride(), *gy.stride(), *gs_.stride(),
            PRECISION=precision, DOT_F32=dot_f32(x.dtype),
        )
    return grad_views(part[0] if split == 1 else part.sum(0), dims)


# ---------------------------------------------------------------------------------------------
# autograd.Function
# ---------------------------------------------------------------------------------------------


def _ks(w):  # strides of a (rows, cols) weight read as B[k = col, n = row], i.e. Wᵀ
    return (w.stride(1), w.stride(0)) if w is not None else (0, 0)


def _kn(w):  # read as B[k = row, n = col]
    return (w.stride(0), w.stride(1)) if w is not None else (0, 0)


class _BladeGemm(torch.autograd.Function):
    """(x3 (M, in, 16), s2 (M, in_s) | None, weights) -> (y (M, out, 16), s_out (M, out_s)|None)."""

    @staticmethod
    def forward(ctx, x3, s2, coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s, dims, precision):
        ctx.set_materialize_grads(False)
        w = _prepare(coeffs, x3.dtype)  # (2, out, in, 16): B[t, b, k = in, n = out]
        y, so = _launch_mm(
            x3, s2, w, (w.stride(0), w.stride(2), w.stride(1)),
            w_s2mv, _ks(w_s2mv), w_mv2s, _ks(w_mv2s), w_s2s, _ks(w_s2s),
            bias, b_s, dims.out_mv, dims.out_s, False, precision,
        )
        ctx.save_for_backward(x3, s2, w, w_s2mv, w_mv2s, w_s2s)
        ctx.dims, ctx.precision = dims, precision
        ctx.wdtypes = weight_dtypes(coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s)
        return y, so

    @staticmethod
    def backward(ctx, gy, gso):
        x3, s2, w, w_s2mv, w_mv2s, w_s2s = ctx.saved_tensors
        dims, prec = ctx.dims, ctx.precision
        need = ctx.needs_input_grad
        gy, gso = upstream_grads(gy, gso, x3, (x3.shape[0], dims.out_mv, 16), dims.out_s)
        gx = gs = None
        if need[0] or need[1]:
            # grad-input: the same kernel on the transposed table, every weight read transposed
            gx, gs = _launch_mm(
                gy, gso, w, (w.stride(0), w.stride(1), w.stride(2)),
                w_mv2s, _kn(w_mv2s), w_s2mv, _kn(w_s2mv), w_s2s, _kn(w_s2s),
                None, None, dims.in_mv, dims.in_s if (need[1] and s2 is not None) else 0,
                True, prec,
            )
            gx = gx if need[0] else None
            gs = gs if need[1] else None
        wgrads = [None] * 6
        if any(need[2:8]):
            full = _launch_wgrad(x3, s2, gy, gso, dims, prec)
            wgrads = cast_weight_grads(full, ctx.wdtypes, need[2:8])
        return (gx, gs, *wgrads, None, None)


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def equi_linear_blade(x, s, coeffs, bias=None, w_s2mv=None, w_mv2s=None, w_s2s=None, b_s=None,
                      *, precision: str = "ieee"):
    """`equi_linear.equi_linear_mixed` as blade-batched GEMMs (no folded weight).

    Parameters
    ----------
    x : (..., in, 16), fp32 / bf16 / fp16; s : (..., in_s) or None (broadcast to x's leading dims)
    coeffs : (out, in, 9); bias : (out,) or None; w_s2mv : (out, in_s) or None;
    w_mv2s : (out_s, in) or None; w_s2s : (out_s, in_s) or None; b_s : (out_s,) or None
    precision : fp32 ``tl.dot`` input precision, "ieee" | "tf32" | "tf32x3" (validated by the
        caller, `equi_linear.equi_linear_mixed`)

    Returns
    -------
    mv : (..., out, 16) in x.dtype; s_out : (..., out_s) or None
    """
    if s is None:
        w_s2mv = w_s2s = None
    if w_mv2s is None:
        w_s2s = b_s = None
    dims = fold_dims(coeffs, w_s2mv, w_mv2s, w_s2s)
    lead = x.shape[:-2]
    m = 1
    for d in lead:
        m *= d
    x3 = x.reshape(m, dims.in_mv, 16)
    s2 = None
    if dims.in_s:
        if s.shape[-1] != dims.in_s:
            raise ValueError(f"s must have shape (..., {dims.in_s}), got {tuple(s.shape)}")
        s2 = s.to(x.dtype).expand(*lead, dims.in_s).reshape(m, dims.in_s)
    y, so = _BladeGemm.apply(x3, s2, coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s, dims, precision)
    s_out = None if so is None else so.reshape(*lead, dims.out_s)
    return y.reshape(*lead, dims.out_mv, 16), s_out
