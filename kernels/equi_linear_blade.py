"""Equivariant linear map as a blade-grouped sparse GEMM: no folded weight, 24 of 256 MACs.

The folded GEMM of `equi_linear` multiplies by a (16·in × 16·out) matrix of which each channel
pair's 16 × 16 block holds only 24 non-zeros (the 9 basis maps: five grade projections, four
left-multiplications by e0), so it does ≈ 10× the necessary multiply-adds. Here the output blades
are grouped by the maps that reach them (e.g. {e01, e02, e03} ← grade-2 projection of
{e01, e02, e03} and e0 ∧ grade-1 of {e1, e2, e3}); one program computes one group for a tile of
rows and output channels as an ordinary tensor-core GEMM whose columns are (row, blade-in-group)
pairs, reading the source blades with gather loads and the map's coefficients straight from
``coeffs (out, in, 9)``:

    y[m, o, dst] = Σ_terms scale[a] · Σ_i coeffs[o, i, a] · x[m, i, src_a(dst)]

plus, on blade 0, ``s @ w_s2mv.T`` and the bias, and one more group for ``s_out``. The grad-input
pass is the same kernel on the transposed basis (the weights read transposed through their
strides); the weight gradient is a second kernel reducing ``Σ_(m, entry) gy · x`` per map over
row chunks into per-chunk partials that are then summed (no atomics), laid out like
`_fold.unfold_partials`' result so the gradients are views of one buffer.

Cost: ``M · (24 · in · out + scalar terms)`` multiply-adds per pass, against
``M · (16·in + in_s) · (16·out + out_s)`` for the folded GEMM; the gather loads read each 64-byte
multivector row several times (once per group that touches it), from L2.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import torch
import triton
import triton.language as tl

from hpga_fast.pga import tables

from ._fold import fold_dims, grad_bounds, grad_views
from ._mv_rows import bucket, dot_f32, num_sms, tune_bench

# ---------------------------------------------------------------------------------------------
# Constants: group tables derived from the basis
# ---------------------------------------------------------------------------------------------

_INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
_SINGLE = os.environ.get("HPGA_AUTOTUNE", "1") == "0"  # see _mv_rows.SINGLE_CONFIG
_POISON = False  # tests: fill outputs with NaN before the launch

_W_MAX = 8  # slots per group / entries per map in the tables (the largest map has 6 entries)
_TAB_W = 4 + 3 * _W_MAX  # [width, n_terms, map_0, map_1, dst[W], src_0[W], src_1[W]]
_ENT_W = 1 + 2 * _W_MAX  # [n_entries, dst[W], src[W]]
_N_MAPS = 9


@functools.lru_cache(maxsize=1)
def _basis_structure():
    """(scale (9,), forward groups, transposed groups, map entries) from the basis.

    A group is (dst blades, [(map, src blades)]): every dst blade of the group is reached by the
    same maps, each from one source blade. Blade 0 is always a group of its own (the scalar
    channels and the bias enter there). Raises if the basis does not have that sparse form.
    """
    basis = tables.equi_linear_basis()  # [a, out blade, in blade]
    nz = basis != 0
    scale = np.zeros(_N_MAPS)
    for a in range(_N_MAPS):
        vals = basis[a][nz[a]]
        if not np.allclose(vals, vals[0]) or nz[a].sum(1).max() > 1:
            raise AssertionError("equi_linear_basis is not in the expected sparse form")
        scale[a] = vals[0]

    def groups(b):  # b: [a, dst, src]
        by_key: dict[tuple, list] = {}
        for dst in range(16):
            terms = [
                (a, int(np.nonzero(b[a, dst])[0][0])) for a in range(_N_MAPS) if b[a, dst].any()
            ]
            key = (dst == 0, tuple(a for a, _ in terms))
            by_key.setdefault(key, []).append((dst, terms))
        out = []
        for (_, maps), members in sorted(by_key.items(), key=lambda kv: not kv[0][0]):
            if len(maps) > 2 or len(members) > _W_MAX:
                raise AssertionError("equi_linear_basis group too large for the tables")
            srcs = [(a, [dict(t)[a] for _, t in members]) for a in maps]
            out.append(([d for d, _ in members], srcs))
        assert out[0][0] == [0], "blade 0 must be the first group"
        return out

    entries = []
    for a in range(_N_MAPS):
        dst, src = np.nonzero(nz[a])
        entries.append((dst.tolist(), src.tolist()))
    return scale, groups(nz), groups(nz.transpose(0, 2, 1)), entries


@functools.lru_cache(maxsize=16)
def _tables(device: torch.device):
    """Device tensors: (scale (9,) f32, fwd groups (G, TAB_W), bwd groups, entries (12, ENT_W))."""
    scale, fwd, bwd, entries = _basis_structure()

    def gtab(groups):
        t = np.zeros((len(groups), _TAB_W), dtype=np.int32)
        for g, (dst, terms) in enumerate(groups):
            t[g, 0], t[g, 1] = len(dst), len(terms)
            t[g, 4 : 4 + len(dst)] = dst
            for j, (a, src) in enumerate(terms):
                t[g, 2 + j] = a
                t[g, 4 + (1 + j) * _W_MAX : 4 + (1 + j) * _W_MAX + len(src)] = src
        return t

    ent = np.zeros((_N_MAPS + 3, _ENT_W), dtype=np.int32)
    for a, (dst, src) in enumerate(entries):
        ent[a, 0] = len(dst)
        ent[a, 1 : 1 + len(dst)] = dst
        ent[a, 1 + _W_MAX : 1 + _W_MAX + len(src)] = src
    ent[_N_MAPS:, 0] = 1  # s2mv, mv2s, s2s: one entry, blade 0
    f = dict(device=device)
    return (
        torch.as_tensor(np.concatenate([scale, np.ones(3)]), dtype=torch.float32, **f),
        torch.as_tensor(gtab(fwd), **f),
        torch.as_tensor(gtab(bwd), **f),
        torch.as_tensor(ent, **f),
    )


def _cfg(bc, bn, bk, warps, stages):
    return triton.Config({"BLOCK_C": bc, "BLOCK_N": bn, "BLOCK_K": bk}, num_warps=warps,
                         num_stages=stages)  # fmt: skip


# Tiles that compile without register spills for sm_90 (scripts/ptxas_report.py blade): the
# gathered operands cost one 64-bit address per element, so the larger tiles take 8 warps.
_MM_CONFIGS = [
    _cfg(64, 32, 16, 8, 3),
    _cfg(128, 32, 16, 8, 3),
    _cfg(64, 64, 16, 8, 3),
    _cfg(64, 64, 32, 8, 3),
    _cfg(128, 16, 16, 8, 3),
    _cfg(64, 16, 16, 4, 3),
    _cfg(32, 32, 16, 4, 3),
]
_MM_CONFIGS_INTERPRET = [_cfg(32, 16, 16, 4, 1)]


def _wcfg(bo, bi, br, warps, stages):
    return triton.Config({"BLOCK_O": bo, "BLOCK_I": bi, "BLOCK_R": br}, num_warps=warps,
                         num_stages=stages)  # fmt: skip


_WG_CONFIGS = [
    _wcfg(32, 32, 32, 4, 3),
    _wcfg(64, 64, 32, 8, 3),
    _wcfg(32, 32, 64, 8, 3),
    _wcfg(16, 16, 64, 4, 3),
]
_WG_CONFIGS_INTERPRET = [_wcfg(16, 16, 32, 4, 1)]


def _pruner(tile_out: str, tile_in: str):
    """Autotune pruning: no tile wider than the channel counts need (16 is tl.dot's minimum)."""

    def prune(configs, named_args, **kwargs):
        lim = {
            tile_out: max(named_args["C_OUT"], named_args["S_OUT"], 1),
            tile_in: max(named_args["C_IN"], named_args["S_IN"], 1),
        }
        lim = {k: max(16, triton.next_power_of_2(v)) for k, v in lim.items()}
        kept = [c for c in configs if all(c.kwargs[k] <= v for k, v in lim.items())]
        return kept or configs[:1]

    return prune


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


@triton.jit
def _gemm_term(acc, a_ptr, s_am, s_ac, s_ab, rows, src, col_ok, b_ptr, s_bk, s_bn, rn, n_ok,
               K, scale, PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
               BLOCK_K: tl.constexpr):
    """acc (C, N) += A (C, K) @ (scale · B (K, N)), A gathered: A[c, k] = a[rows[c], k, src[c]]."""
    rk = tl.arange(0, BLOCK_K)
    a_ptrs = a_ptr + rows[:, None] * s_am + rk[None, :] * s_ac + src[:, None] * s_ab
    b_ptrs = b_ptr + rk[:, None] * s_bk + rn[None, :] * s_bn
    for k in range(0, K, BLOCK_K):
        k_ok = (k + rk) < K
        a = tl.load(a_ptrs, mask=col_ok[:, None] & k_ok[None, :], other=0.0)
        b = tl.load(b_ptrs, mask=k_ok[:, None] & n_ok[None, :], other=0.0)
        # the map's normalisation rides on the weight tile, rounded like the folded weight
        b = (b.to(tl.float32) * scale).to(a.dtype)
        if DOT_F32:
            a = a.to(tl.float32)
            b = b.to(tl.float32)
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
        a_ptrs += BLOCK_K * s_ac
        b_ptrs += BLOCK_K * s_bk
    return acc


# ---------------------------------------------------------------------------------------------
# Forward kernel (also the grad-input kernel, on the transposed tables)
# ---------------------------------------------------------------------------------------------


@triton.autotune(
    configs=_MM_CONFIGS_INTERPRET if _INTERPRET else _MM_CONFIGS[: 1 if _SINGLE else None],
    key=["M_BUCKET", "C_IN", "S_IN", "C_OUT", "S_OUT"],
    prune_configs_by={"early_config_prune": _pruner("BLOCK_N", "BLOCK_K")},
    do_bench=tune_bench,
)
@triton.jit
def _blade_mm_kernel(
    a_ptr, as_ptr, w_ptr, wsm_ptr, wms_ptr, wss_ptr, bias_ptr, bs_ptr, y_ptr, ys_ptr,
    tab_ptr, scale_ptr,
    M, C_IN, S_IN, C_OUT, S_OUT, M_BUCKET, NG,
    s_am, s_ac, s_ab, s_asm, s_asc,
    s_wk, s_wn, s_wa, s_smk, s_smn, s_msk, s_msn, s_ssk, s_ssn,
    s_ym, s_yc, s_yb, s_ysm, s_ysc,
    HAS_SM: tl.constexpr, HAS_MS: tl.constexpr, HAS_SS: tl.constexpr, HAS_S_OUT: tl.constexpr,
    HAS_BIAS: tl.constexpr, HAS_BIAS_S: tl.constexpr,
    TAB_W: tl.constexpr, W_MAX: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr,
):
    """Program (row tile, channel tile, group g): one blade group of y, or s_out (g == NG).

    Multivector groups: columns c = (row, slot) with ``slot = c % width``; the group's terms are
    GEMMs of the gathered source blades with one map's coefficients each. Group 0 is blade 0:
    it also takes ``A_s @ W_sm`` and the bias. Group NG: ``A[:, :, 0] @ W_ms + A_s @ W_ss + b_s``.
    """
    pid_m = tl.program_id(0)
    pid_n = tl.program_id(1)
    g = tl.program_id(2)
    rc = tl.arange(0, BLOCK_C)
    rn = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    acc = tl.zeros((BLOCK_C, BLOCK_N), dtype=tl.float32)
    if g < NG:
        tab = tab_ptr + g * TAB_W
        width = tl.load(tab)
        n_terms = tl.load(tab + 1)
        rows_per = BLOCK_C // width
        row0 = pid_m * rows_per
        if (row0 < M) & (pid_n * BLOCK_N < C_OUT):
            slot = rc % width
            rows = row0 + rc // width
            col_ok = (rc < rows_per * width) & (rows < M)
            rows64 = tl.where(col_ok, rows, 0).to(tl.int64)
            n_ok = rn < C_OUT
            rn_ld = tl.where(n_ok, rn, 0)
            dst = tl.load(tab + 4 + slot, mask=col_ok, other=0)
            for t in tl.static_range(2):
                if t < n_terms:
                    a_map = tl.load(tab + 2 + t)
                    src = tl.load(tab + 4 + (1 + t) * W_MAX + slot, mask=col_ok, other=0)
                    acc = _gemm_term(
                        acc, a_ptr, s_am, s_ac, s_ab, rows64, src, col_ok,
                        w_ptr + a_map * s_wa, s_wk, s_wn, rn_ld, n_ok, C_IN,
                        tl.load(scale_ptr + a_map), PRECISION, DOT_F32, BLOCK_K,
                    )
            if HAS_SM:
                if g == 0:
                    acc = _gemm_term(
                        acc, as_ptr, s_asm, s_asc, 0, rows64, slot * 0, col_ok,
                        wsm_ptr, s_smk, s_smn, rn_ld, n_ok, S_IN, 1.0, PRECISION, DOT_F32,
                        BLOCK_K,
                    )
            if HAS_BIAS:
                if g == 0:
                    acc += tl.load(bias_ptr + rn_ld, mask=n_ok, other=0.0).to(tl.float32)[None, :]
            y_ptrs = y_ptr + rows64[:, None] * s_ym + rn[None, :] * s_yc + dst[:, None] * s_yb
            tl.store(y_ptrs, acc.to(y_ptr.dtype.element_ty), mask=col_ok[:, None] & n_ok[None, :])
    elif HAS_S_OUT:
        rows = pid_m * BLOCK_C + rc
        if (pid_m * BLOCK_C < M) & (pid_n * BLOCK_N < S_OUT):
            col_ok = rows < M
            rows64 = tl.where(col_ok, rows, 0).to(tl.int64)
            n_ok = rn < S_OUT
            rn_ld = tl.where(n_ok, rn, 0)
            zero = rc * 0
            if HAS_MS:
                acc = _gemm_term(
                    acc, a_ptr, s_am, s_ac, s_ab, rows64, zero, col_ok, wms_ptr, s_msk, s_msn,
                    rn_ld, n_ok, C_IN, 1.0, PRECISION, DOT_F32, BLOCK_K,
                )
            if HAS_SS:
                acc = _gemm_term(
                    acc, as_ptr, s_asm, s_asc, 0, rows64, zero, col_ok, wss_ptr, s_ssk, s_ssn,
                    rn_ld, n_ok, S_IN, 1.0, PRECISION, DOT_F32, BLOCK_K,
                )
            if HAS_BIAS_S:
                acc += tl.load(bs_ptr + rn_ld, mask=n_ok, other=0.0).to(tl.float32)[None, :]
            ys_ptrs = ys_ptr + rows64[:, None] * s_ysm + rn[None, :] * s_ysc
            tl.store(ys_ptrs, acc.to(ys_ptr.dtype.element_ty), mask=col_ok[:, None] & n_ok[None, :])


# ---------------------------------------------------------------------------------------------
# Backward kernel: weight gradients through per-chunk partials
# ---------------------------------------------------------------------------------------------


@triton.autotune(
    configs=_WG_CONFIGS_INTERPRET if _INTERPRET else _WG_CONFIGS[: 1 if _SINGLE else None],
    key=["M_BUCKET", "C_IN", "S_IN", "C_OUT", "S_OUT"],
    prune_configs_by={"early_config_prune": _pruner("BLOCK_O", "BLOCK_I")},
    do_bench=tune_bench,
)
@triton.jit
def _blade_wgrad_kernel(
    x_ptr, s_ptr, gy_ptr, gs_ptr, part_ptr, ent_ptr, scale_ptr,
    M, C_IN, S_IN, C_OUT, S_OUT, M_BUCKET, CHUNK, PART_STRIDE, E0, E1, E2, E3, E4,
    s_xm, s_xc, s_xb, s_sm, s_sc, s_gm, s_gc, s_gb, s_hm, s_hc,
    S_OK, GS_OK, ENT_W: tl.constexpr, W_MAX: tl.constexpr,
    PRECISION: tl.constexpr, DOT_F32: tl.constexpr,
    BLOCK_O: tl.constexpr, BLOCK_I: tl.constexpr, BLOCK_R: tl.constexpr,
):
    """Program (tile, map a, split): the (BLOCK_O, BLOCK_I) tile of map a's gradient over the
    split's CHUNK rows. a < 9: d coeffs[:, :, a] = scale_a Σ_(m, entry) gy[m, :, dst] x[m, :, src];
    a = 9, 10, 11: d w_s2mv, d w_mv2s, d w_s2s; maps 0 and 10 also sum the bias gradients."""
    pid = tl.program_id(0)
    a = tl.program_id(1)
    split = tl.program_id(2)
    # operands of this map: G (rows, o, blade) from gy, or gs for a >= 10; X (rows, i, blade)
    # from x, or s for a = 9, 11. Both sources are read through complementary masks.
    use_s = (a == 9) | (a == 11)
    use_gs = a >= 10
    n_o = tl.where(use_gs, S_OUT, C_OUT)
    n_i = tl.where(use_s, S_IN, C_IN)
    live = (((a != 9) & (a != 11)) | (S_OK != 0)) & ((a < 10) | (GS_OK != 0))
    num_i = tl.cdiv(tl.maximum(C_IN, S_IN), BLOCK_I)
    pid_o = pid // num_i
    pid_i = pid % num_i
    if live & (pid_o * BLOCK_O < n_o) & (pid_i * BLOCK_I < n_i):
        ro = pid_o * BLOCK_O + tl.arange(0, BLOCK_O)
        ri = pid_i * BLOCK_I + tl.arange(0, BLOCK_I)
        o_ok = ro < n_o
        i_ok = ri < n_i
        # the source selection as vector masks (the interpreter rejects a scalar condition
        # broadcast into a load mask)
        a_o = ro * 0 + a
        a_i = ri * 0 + a
        o_gy = o_ok & (a_o < 10)
        o_gs = o_ok & (a_o >= 10)
        i_s = i_ok & ((a_i == 9) | (a_i == 11))
        i_x = i_ok & (a_i != 9) & (a_i != 11)
        rc = tl.arange(0, BLOCK_R)
        ent = ent_ptr + a * ENT_W
        width = tl.load(ent)
        rows_per = BLOCK_R // width
        e = rc % width
        dst = tl.load(ent + 1 + e)
        src = tl.load(ent + 1 + W_MAX + e)
        want_sum = ((a == 0) | (a == 10)) & (pid_i == 0)
        acc = tl.zeros((BLOCK_O, BLOCK_I), dtype=tl.float32)
        csum = tl.zeros((BLOCK_O,), dtype=tl.float32)
        row_start = split * CHUNK
        row_end = tl.minimum(row_start + CHUNK, M)
        for r0 in range(row_start, row_end, rows_per):
            rows = r0 + rc // width
            c_ok = (rc < rows_per * width) & (rows < row_end)
            rows64 = tl.where(c_ok, rows, 0).to(tl.int64)
            gt = tl.load(
                gy_ptr + rows64[None, :] * s_gm + ro[:, None] * s_gc + dst[None, :] * s_gb,
                mask=o_gy[:, None] & c_ok[None, :], other=0.0,
            )
            gt += tl.load(
                gs_ptr + rows64[None, :] * s_hm + ro[:, None] * s_hc,
                mask=o_gs[:, None] & c_ok[None, :], other=0.0,
            )
            xt = tl.load(
                x_ptr + rows64[:, None] * s_xm + ri[None, :] * s_xc + src[:, None] * s_xb,
                mask=c_ok[:, None] & i_x[None, :], other=0.0,
            )
            xt += tl.load(
                s_ptr + rows64[:, None] * s_sm + ri[None, :] * s_sc,
                mask=c_ok[:, None] & i_s[None, :], other=0.0,
            )
            if DOT_F32:
                gt = gt.to(tl.float32)
                xt = xt.to(tl.float32)
            acc = tl.dot(gt, xt, acc, input_precision=PRECISION)
            if want_sum:
                csum += tl.sum(gt.to(tl.float32), axis=1)
        acc = acc * tl.load(scale_ptr + a)
        base = part_ptr + split.to(tl.int64) * PART_STRIDE
        # partial layout = unfold_partials' result: [coeffs (out, in, 9) | s2mv (out, in_s) |
        # mv2s (out_s, in) | s2s (out_s, in_s) | bias (out) | b_s (out_s)]
        o2 = ro[:, None]
        i2 = ri[None, :]
        off = tl.where(
            a < 9, o2 * (C_IN * 9) + i2 * 9 + a,
            tl.where(a == 9, E0 + o2 * S_IN + i2,
                     tl.where(a == 10, E1 + o2 * C_IN + i2, E2 + o2 * S_IN + i2)),
        )  # fmt: skip
        tl.store(base + off, acc, mask=o_ok[:, None] & i_ok[None, :])
        if want_sum:
            tl.store(base + tl.where(a == 0, E3, E4) + ro, csum, mask=o_ok)


# ---------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------


def _empty(shape, device, dtype):
    out = torch.empty(shape, device=device, dtype=dtype)
    if _POISON:
        out.fill_(float("nan"))
    return out


def _launch_mm(a, a_s, w, w_strides, wsm, sm_strides, wms, ms_strides, wss, ss_strides,
               bias, b_s, c_out, s_out, transposed, precision):
    """``(y (M, c_out, 16), ys (M, s_out) | None)`` from A (M, C_IN, 16) and A_s (M, S_IN)|None.

    w_strides = (k, n, map) strides of the map weight read as B[k, n]; the scalar weights'
    strides likewise (k, n). ``transposed`` selects the grad-input group table."""
    m, c_in = a.shape[0], a.shape[1]
    s_in = a_s.shape[1] if a_s is not None else 0
    dev, dtype = a.device, a.dtype
    y = _empty((m, c_out, 16), dev, dtype)
    ys = _empty((m, s_out), dev, dtype) if s_out else None
    if m == 0 or (c_out == 0 and s_out == 0):
        return y, ys
    scale, fwd, bwd, _ = _tables(dev)
    tab = bwd if transposed else fwd
    ng = tab.shape[0]
    has_sm = wsm is not None and s_in > 0
    has_ms = wms is not None and c_in > 0
    has_ss = wss is not None and s_in > 0
    wmax = int(tab[:, 0].max())
    dummy = a
    a_s_ = a_s if a_s is not None else dummy

    def grid(meta):
        n_tiles = triton.cdiv(max(c_out, s_out), meta["BLOCK_N"])
        return (triton.cdiv(m, meta["BLOCK_C"] // wmax), n_tiles, ng + (1 if s_out else 0))

    _blade_mm_kernel[grid](
        a, a_s_, w, wsm if wsm is not None else dummy, wms if wms is not None else dummy,
        wss if wss is not None else dummy, bias if bias is not None else dummy,
        b_s if b_s is not None else dummy, y, ys if ys is not None else y, tab, scale,
        m, c_in, s_in, c_out, s_out, bucket(m), ng,
        *a.stride(), *(a_s.stride() if a_s is not None else (0, 0)),
        *w_strides, *sm_strides, *ms_strides, *ss_strides,
        *y.stride(), *(ys.stride() if ys is not None else (0, 0)),
        HAS_SM=has_sm, HAS_MS=has_ms, HAS_SS=has_ss, HAS_S_OUT=s_out > 0,
        HAS_BIAS=bias is not None, HAS_BIAS_S=b_s is not None and s_out > 0,
        TAB_W=_TAB_W, W_MAX=_W_MAX, PRECISION=precision, DOT_F32=dot_f32(dtype),
    )
    return y, ys


def _launch_wgrad(x, s, gy, gs, dims, precision):
    """All six parameter gradients (float32 views of one buffer, `unfold_partials`' layout)."""
    m = x.shape[0]
    o, i, si, so = dims.out_mv, dims.in_mv, dims.in_s, dims.out_s
    bounds = grad_bounds(dims)
    dev = x.device
    # enough programs to fill the GPU: ≈ 4 waves over the 12 maps' 32 × 32 tiles
    tiles = 12 * triton.cdiv(max(o, so, 1), 32) * triton.cdiv(max(i, si, 1), 32)
    split = max(1, min(triton.cdiv(4 * num_sms(dev), tiles), triton.cdiv(m, 256),
                       (256 << 20) // max(4 * bounds[-1], 1)))  # fmt: skip
    chunk = triton.cdiv(max(m, 1), split)
    split = triton.cdiv(max(m, 1), chunk)
    part = torch.zeros((split, max(bounds[-1], 1)), device=dev, dtype=torch.float32)
    if m and bounds[-1]:
        scale, _, _, ent = _tables(dev)
        dummy = x

        def grid(meta):
            return (triton.cdiv(max(o, so, 1), meta["BLOCK_O"])
                    * triton.cdiv(max(i, si, 1), meta["BLOCK_I"]), 12, split)  # fmt: skip

        _blade_wgrad_kernel[grid](
            x, s if s is not None else dummy, gy, gs if gs is not None else gy, part, ent, scale,
            m, i, si, o, so, bucket(m), chunk, part.stride(0), *bounds[:5],
            *x.stride(), *(s.stride() if s is not None else (0, 0)),
            *gy.stride(), *(gs.stride() if gs is not None else (0, 0)),
            int(s is not None and si > 0), int(gs is not None and so > 0),
            ENT_W=_ENT_W, W_MAX=_W_MAX, PRECISION=precision, DOT_F32=dot_f32(x.dtype),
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
        c = coeffs
        y, so = _launch_mm(
            x3, s2, c, (c.stride(1), c.stride(0), c.stride(2)),
            w_s2mv, _ks(w_s2mv), w_mv2s, _ks(w_mv2s), w_s2s, _ks(w_s2s),
            bias, b_s, dims.out_mv, dims.out_s, False, precision,
        )
        ctx.save_for_backward(x3, s2, coeffs, w_s2mv, w_mv2s, w_s2s)
        ctx.dims, ctx.precision = dims, precision
        ctx.wdtypes = tuple(
            None if t is None else t.dtype for t in (coeffs, w_s2mv, w_mv2s, w_s2s, bias, b_s)
        )
        return y, so

    @staticmethod
    def backward(ctx, gy, gso):
        x3, s2, c, w_s2mv, w_mv2s, w_s2s = ctx.saved_tensors
        dims, prec = ctx.dims, ctx.precision
        need = ctx.needs_input_grad
        m = x3.shape[0]
        if gy is None:
            gy = x3.new_zeros(()).expand(m, dims.out_mv, 16)  # stride-0 view: no memory
        gy = gy.to(x3.dtype)
        gso = None if gso is None or dims.out_s == 0 else gso.to(x3.dtype)
        gx = gs = None
        if need[0] or need[1]:
            # grad-input: the same kernel on the transposed basis, every weight read transposed
            gx, gs = _launch_mm(
                gy, gso, c, (c.stride(0), c.stride(1), c.stride(2)),
                w_mv2s, _kn(w_mv2s), w_s2mv, _kn(w_s2mv), w_s2s, _kn(w_s2s),
                None, None, dims.in_mv, dims.in_s if (need[1] and s2 is not None) else 0,
                True, prec,
            )
            gx = gx if need[0] else None
            gs = gs if need[1] else None
        wgrads = [None] * 6
        if any(need[2:8]):
            full = _launch_wgrad(x3, s2, gy, gso, dims, prec)
            wgrads = [
                g.to(dt) if (dt is not None and nd) else None
                for g, dt, nd in zip(full, ctx.wdtypes, need[2:8])
            ]
        return (gx, gs, *wgrads, None, None)


# ---------------------------------------------------------------------------------------------
# Public function
# ---------------------------------------------------------------------------------------------


def equi_linear_blade(x, s, coeffs, bias=None, w_s2mv=None, w_mv2s=None, w_s2s=None, b_s=None,
                      *, precision: str = "ieee"):
    """`equi_linear.equi_linear_mixed` as blade-grouped sparse GEMMs (no folded weight).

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
