"""The backward kernels of the GATr attention (``hpga_kernels.attention``; launched by
``attention._backward``): the fused one (one program per kv group, whole sequences) and the
split ones (kernel A writes P and dS, then dK/dV and dQ); the design is in that module's
docstring."""

import triton
import triton.language as tl

from ._attention_stages import (
    _KEY,
    _allowed,
    _configs,
    _features_grad,
    _flat_offsets,
    _keys,
    _load_feats,
    _logits,
    _mv_offsets,
    _prune,
    _rows,
)
from ._common import tune_bench


# ----------------------------------------------------------------------------------------------
# backward kernels
# ----------------------------------------------------------------------------------------------
@triton.autotune(
    configs=_configs(),
    key=_KEY,
    prune_configs_by={"early_config_prune": _prune},
    do_bench=tune_bench,
)
@triton.jit
def _attn_bwd_kernel(
    Q, K, V, QS, KS, VS, O, OS, DO, DOS, LSE, P, DS,
    DQ, DK, DV, DQS, DKS, DVS,
    sq_b, sq_h, sq_n, sk_b, sk_h, sk_n, sv_b, sv_h, sv_n,
    sqs_b, sqs_h, sqs_n, sks_b, sks_h, sks_n, svs_b, svs_h, svs_n,
    so_b, so_h, so_n, sos_b, sos_h, sos_n, sdo_b, sdo_h, sdo_n, sdos_b, sdos_h, sdos_n,
    sdq_b, sdq_h, sdq_n, sdk_b, sdk_h, sdk_n, sdv_b, sdv_h, sdv_n,
    sdqs_b, sdqs_h, sdqs_n, sdks_b, sdks_h, sdks_n, sdvs_b, sdvs_h, sdvs_n,
    HK, G, N, R, M, C, CV, S, SV, qk_scale, scale,
    DA: tl.constexpr, CAUSAL: tl.constexpr, HAS_S: tl.constexpr, HAS_VS: tl.constexpr,
    SINGLE_KV: tl.constexpr, FUSED: tl.constexpr, BLOCK_R: tl.constexpr,
    BLOCK_M: tl.constexpr, S_PAD: tl.constexpr, SV_PAD: tl.constexpr, DOT_PREC: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_CV: tl.constexpr,
):  # fmt: skip
    """Recompute P, form dS. FUSED (one row block, one key block): also dV, dQ, dK in place;
    otherwise write P and dS for `_attn_bwd_dkdv_kernel` / `_attn_bwd_dq_kernel`.

    Gradients DQ/DK/DV/... are (B, H|Hk, N|M, ·) buffers with the given (b, h, n) strides and
    contiguous tails.
    """
    pid_g = tl.program_id(0)
    pid_r = tl.program_id(1)
    r, n, rmask, q_off = _rows(pid_g, pid_r, HK, G, N, R, sq_b, sq_h, sq_n, BLOCK_R)
    _u10_0, _u10_1, _u10_2, qs_off = _rows(pid_g, pid_r, HK, G, N, R, sqs_b, sqs_h, sqs_n, BLOCK_R)
    _u11_0, _u11_1, _u11_2, do_off = _rows(pid_g, pid_r, HK, G, N, R, sdo_b, sdo_h, sdo_n, BLOCK_R)
    _u12_0, _u12_1, _u12_2, dos_off = _rows(
        pid_g, pid_r, HK, G, N, R, sdos_b, sdos_h, sdos_n, BLOCK_R
    )
    _u13_0, _u13_1, _u13_2, dq_off = _rows(
        pid_g, pid_r, HK, G, N, R, sdq_b, sdq_h, sdq_n, BLOCK_R
    )
    _u14_0, _u14_1, _u14_2, dqs_off = _rows(
        pid_g, pid_r, HK, G, N, R, sdqs_b, sdqs_h, sdqs_n, BLOCK_R
    )
    lse = tl.load(LSE + pid_g * R + r, mask=rmask, other=0.0)

    if not SINGLE_KV:
        # delta = rowsum(dO ∘ O), needed before the first key block's dS.
        _u15_0, _u15_1, _u15_2, o_off = _rows(pid_g, pid_r, HK, G, N, R, so_b, so_h, so_n, BLOCK_R)
        _u16_0, _u16_1, _u16_2, os_off = _rows(
            pid_g, pid_r, HK, G, N, R, sos_b, sos_h, sos_n, BLOCK_R
        )
        delta = tl.zeros((BLOCK_R,), dtype=tl.float32)
        for cv0 in range(0, CV, BLOCK_CV):
            oo, om = _flat_offsets(o_off, rmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            o = tl.load(O + oo, mask=om, other=0.0).to(tl.float32)
            oo, om = _flat_offsets(do_off, rmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            do = tl.load(DO + oo, mask=om, other=0.0).to(tl.float32)
            delta += tl.sum(o * do, axis=1)
        if HAS_VS:
            oso, osm = _flat_offsets(os_off, rmask, 0, SV, SV_PAD)
            o_s = tl.load(OS + oso, mask=osm, other=0.0).to(tl.float32)
            oso, osm = _flat_offsets(dos_off, rmask, 0, SV, SV_PAD)
            do_s = tl.load(DOS + oso, mask=osm, other=0.0).to(tl.float32)
            delta += tl.sum(o_s * do_s, axis=1)

    for start in range(0, M, BLOCK_M):
        m, kmask, k_off = _keys(pid_g, start, HK, M, sk_b, sk_h, sk_n, BLOCK_M)
        _u17_0, _u17_1, ks_off = _keys(pid_g, start, HK, M, sks_b, sks_h, sks_n, BLOCK_M)
        _u18_0, _u18_1, v_off = _keys(pid_g, start, HK, M, sv_b, sv_h, sv_n, BLOCK_M)
        _u19_0, _u19_1, vs_off = _keys(pid_g, start, HK, M, svs_b, svs_h, svs_n, BLOCK_M)
        s = _logits(Q, K, QS, KS, q_off, rmask, k_off, kmask, qs_off, ks_off, C, S,
                    DA, HAS_S, BLOCK_R, BLOCK_M, BLOCK_C, S_PAD, DOT_PREC)  # fmt: skip
        ok = _allowed(n, m, kmask, CAUSAL) & rmask[:, None]
        p = tl.where(ok, tl.exp2(s * qk_scale - lse[:, None]), 0.0)
        # dP = dO · Vᵀ streamed over value chunks (fused: dV = Pᵀ dO in the same pass).
        dp = tl.zeros((BLOCK_R, BLOCK_M), dtype=tl.float32)
        if FUSED:
            _u20_0, _u20_1, dk_off = _keys(pid_g, start, HK, M, sdk_b, sdk_h, sdk_n, BLOCK_M)
            _u21_0, _u21_1, dv_off = _keys(pid_g, start, HK, M, sdv_b, sdv_h, sdv_n, BLOCK_M)
            _u22_0, _u22_1, dks_off = _keys(pid_g, start, HK, M, sdks_b, sdks_h, sdks_n, BLOCK_M)
            _u23_0, _u23_1, dvs_off = _keys(pid_g, start, HK, M, sdvs_b, sdvs_h, sdvs_n, BLOCK_M)
        for cv0 in range(0, CV, BLOCK_CV):
            vo, vm = _flat_offsets(v_off, kmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            v = tl.load(V + vo, mask=vm, other=0.0).to(tl.float32)
            oo, om = _flat_offsets(do_off, rmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            do = tl.load(DO + oo, mask=om, other=0.0).to(tl.float32)
            dp += tl.dot(do, tl.trans(v), input_precision=DOT_PREC)
            if FUSED:
                dv = tl.dot(tl.trans(p), do, input_precision=DOT_PREC)
                dvo, _ = _flat_offsets(dv_off, kmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
                tl.store(DV + dvo, dv.to(DV.dtype.element_ty), mask=vm)
        if HAS_VS:
            vso, vsm = _flat_offsets(vs_off, kmask, 0, SV, SV_PAD)
            vs = tl.load(VS + vso, mask=vsm, other=0.0).to(tl.float32)
            oso, osm = _flat_offsets(dos_off, rmask, 0, SV, SV_PAD)
            dos = tl.load(DOS + oso, mask=osm, other=0.0).to(tl.float32)
            dp += tl.dot(dos, tl.trans(vs), input_precision=DOT_PREC)
            if FUSED:
                dvs = tl.dot(tl.trans(p), dos, input_precision=DOT_PREC)
                dvo, _ = _flat_offsets(dvs_off, kmask, 0, SV, SV_PAD)
                tl.store(DVS + dvo, dvs.to(DVS.dtype.element_ty), mask=vsm)
        if SINGLE_KV:
            delta = tl.sum(p * dp, axis=1)
        ds = p * (dp - delta[:, None]) * scale
        if FUSED:
            for c0 in range(0, C, BLOCK_C):
                qf, q3 = _load_feats(Q, q_off, rmask, c0, C, True, DA, BLOCK_R, BLOCK_C)
                kf, k3 = _load_feats(K, k_off, kmask, c0, C, False, DA, BLOCK_M, BLOCK_C)
                dqf = tl.dot(ds, kf, input_precision=DOT_PREC)
                dkf = tl.dot(tl.trans(ds), qf, input_precision=DOT_PREC)
                dq = _features_grad(q3, tl.reshape(dqf, (BLOCK_R, BLOCK_C, 16)), True, DA)
                dk = _features_grad(k3, tl.reshape(dkf, (BLOCK_M, BLOCK_C, 16)), False, DA)
                qo, qm = _mv_offsets(dq_off, rmask, c0, C, BLOCK_C)
                tl.store(DQ + qo, dq.to(DQ.dtype.element_ty), mask=qm)
                ko, km = _mv_offsets(dk_off, kmask, c0, C, BLOCK_C)
                tl.store(DK + ko, dk.to(DK.dtype.element_ty), mask=km)
            if HAS_S:
                o, msk = _flat_offsets(qs_off, rmask, 0, S, S_PAD)
                qs = tl.load(QS + o, mask=msk, other=0.0).to(tl.float32)
                o2, msk2 = _flat_offsets(ks_off, kmask, 0, S, S_PAD)
                ks = tl.load(KS + o2, mask=msk2, other=0.0).to(tl.float32)
                dqs = tl.dot(ds, ks, input_precision=DOT_PREC)
                dks = tl.dot(tl.trans(ds), qs, input_precision=DOT_PREC)
                o, _ = _flat_offsets(dqs_off, rmask, 0, S, S_PAD)
                tl.store(DQS + o, dqs.to(DQS.dtype.element_ty), mask=msk)
                o2, _ = _flat_offsets(dks_off, kmask, 0, S, S_PAD)
                tl.store(DKS + o2, dks.to(DKS.dtype.element_ty), mask=msk2)
        else:
            po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
            pm = rmask[:, None] & kmask[None, :]
            tl.store(P + po, p, mask=pm)
            tl.store(DS + po, ds, mask=pm)


@triton.autotune(
    configs=_configs(),
    key=_KEY,
    prune_configs_by={"early_config_prune": _prune},
    do_bench=tune_bench,
)
@triton.jit
def _attn_bwd_dkdv_kernel(
    Q, K, QS, DO, DOS, P, DS, DK, DV, DKS, DVS,
    sq_b, sq_h, sq_n, sk_b, sk_h, sk_n, sqs_b, sqs_h, sqs_n,
    sdo_b, sdo_h, sdo_n, sdos_b, sdos_h, sdos_n,
    sdk_b, sdk_h, sdk_n, sdv_b, sdv_h, sdv_n, sdks_b, sdks_h, sdks_n, sdvs_b, sdvs_h, sdvs_n,
    HK, G, N, R, M, C, CV, S, SV,
    DA: tl.constexpr, CAUSAL: tl.constexpr, HAS_S: tl.constexpr, HAS_VS: tl.constexpr,
    BLOCK_R: tl.constexpr, BLOCK_M: tl.constexpr, S_PAD: tl.constexpr, SV_PAD: tl.constexpr,
    DOT_PREC: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_CV: tl.constexpr,
):  # fmt: skip
    """dK / dV / dk_s / dv_s of one key block and one feature chunk, summed over all row blocks
    (all query heads of the kv group under multi-query: no atomics)."""
    pid_g = tl.program_id(0)
    j = tl.program_id(1)
    start = tl.program_id(2) * BLOCK_M
    n_qk = tl.cdiv(C, BLOCK_C)
    n_v = tl.cdiv(CV, BLOCK_CV)
    m, kmask, k_off = _keys(pid_g, start, HK, M, sk_b, sk_h, sk_n, BLOCK_M)
    if j < n_qk:
        c0 = j * BLOCK_C
        _kf, k3 = _load_feats(K, k_off, kmask, c0, C, False, DA, BLOCK_M, BLOCK_C)
        dkf = tl.zeros((BLOCK_M, BLOCK_C * 16), dtype=tl.float32)
        for rs in range(0, R, BLOCK_R):
            r, n, rmask, q_off = _rows(pid_g, rs // BLOCK_R, HK, G, N, R, sq_b, sq_h, sq_n,
                                       BLOCK_R)  # fmt: skip
            qf, _q3 = _load_feats(Q, q_off, rmask, c0, C, True, DA, BLOCK_R, BLOCK_C)
            po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
            ds = tl.load(DS + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
            dkf += tl.dot(tl.trans(ds), qf, input_precision=DOT_PREC)
        dk = _features_grad(k3, tl.reshape(dkf, (BLOCK_M, BLOCK_C, 16)), False, DA)
        _u24_0, _u24_1, dk_off = _keys(pid_g, start, HK, M, sdk_b, sdk_h, sdk_n, BLOCK_M)
        ko, km = _mv_offsets(dk_off, kmask, c0, C, BLOCK_C)
        tl.store(DK + ko, dk.to(DK.dtype.element_ty), mask=km)
    elif j < n_qk + n_v:
        f0 = (j - n_qk) * BLOCK_CV * 16
        dv = tl.zeros((BLOCK_M, BLOCK_CV * 16), dtype=tl.float32)
        for rs in range(0, R, BLOCK_R):
            r, n, rmask, do_off = _rows(pid_g, rs // BLOCK_R, HK, G, N, R, sdo_b, sdo_h, sdo_n,
                                        BLOCK_R)  # fmt: skip
            oo, om = _flat_offsets(do_off, rmask, f0, CV * 16, BLOCK_CV * 16)
            do = tl.load(DO + oo, mask=om, other=0.0).to(tl.float32)
            po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
            p = tl.load(P + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
            dv += tl.dot(tl.trans(p), do, input_precision=DOT_PREC)
        _u25_0, _u25_1, dv_off = _keys(pid_g, start, HK, M, sdv_b, sdv_h, sdv_n, BLOCK_M)
        vo, vm = _flat_offsets(dv_off, kmask, f0, CV * 16, BLOCK_CV * 16)
        tl.store(DV + vo, dv.to(DV.dtype.element_ty), mask=vm)
    else:
        jj = j - n_qk - n_v
        if HAS_S:
            if jj == 0:
                dks = tl.zeros((BLOCK_M, S_PAD), dtype=tl.float32)
                for rs in range(0, R, BLOCK_R):
                    r, n, rmask, qs_off = _rows(pid_g, rs // BLOCK_R, HK, G, N, R, sqs_b, sqs_h,
                                                sqs_n, BLOCK_R)  # fmt: skip
                    o, msk = _flat_offsets(qs_off, rmask, 0, S, S_PAD)
                    qs = tl.load(QS + o, mask=msk, other=0.0).to(tl.float32)
                    po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
                    ds = tl.load(DS + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
                    dks += tl.dot(tl.trans(ds), qs, input_precision=DOT_PREC)
                _u26_0, _u26_1, dks_off = _keys(
                    pid_g, start, HK, M, sdks_b, sdks_h, sdks_n, BLOCK_M
                )
                o, msk = _flat_offsets(dks_off, kmask, 0, S, S_PAD)
                tl.store(DKS + o, dks.to(DKS.dtype.element_ty), mask=msk)
        if HAS_VS:
            if jj == HAS_S:
                dvs = tl.zeros((BLOCK_M, SV_PAD), dtype=tl.float32)
                for rs in range(0, R, BLOCK_R):
                    r, n, rmask, dos_off = _rows(pid_g, rs // BLOCK_R, HK, G, N, R, sdos_b, sdos_h,
                                                 sdos_n, BLOCK_R)  # fmt: skip
                    o_s, msk = _flat_offsets(dos_off, rmask, 0, SV, SV_PAD)
                    dos = tl.load(DOS + o_s, mask=msk, other=0.0).to(tl.float32)
                    po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
                    p = tl.load(P + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
                    dvs += tl.dot(tl.trans(p), dos, input_precision=DOT_PREC)
                _u27_0, _u27_1, dvs_off = _keys(
                    pid_g, start, HK, M, sdvs_b, sdvs_h, sdvs_n, BLOCK_M
                )
                o_s, msk = _flat_offsets(dvs_off, kmask, 0, SV, SV_PAD)
                tl.store(DVS + o_s, dvs.to(DVS.dtype.element_ty), mask=msk)


@triton.autotune(
    configs=_configs(),
    key=_KEY,
    prune_configs_by={"early_config_prune": _prune},
    do_bench=tune_bench,
)
@triton.jit
def _attn_bwd_dq_kernel(
    Q, K, KS, DS, DQ, DQS,
    sq_b, sq_h, sq_n, sk_b, sk_h, sk_n, sks_b, sks_h, sks_n,
    sdq_b, sdq_h, sdq_n, sdqs_b, sdqs_h, sdqs_n,
    HK, G, N, R, M, C, CV, S, SV,
    DA: tl.constexpr, CAUSAL: tl.constexpr, HAS_S: tl.constexpr, HAS_VS: tl.constexpr,
    BLOCK_R: tl.constexpr, BLOCK_M: tl.constexpr, S_PAD: tl.constexpr, SV_PAD: tl.constexpr,
    DOT_PREC: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_CV: tl.constexpr,
):  # fmt: skip
    """dQ / dq_s of one row block and one channel chunk, summed over all key blocks."""
    pid_g = tl.program_id(0)
    j = tl.program_id(1)
    pid_r = tl.program_id(2)
    n_qk = tl.cdiv(C, BLOCK_C)
    r, n, rmask, q_off = _rows(pid_g, pid_r, HK, G, N, R, sq_b, sq_h, sq_n, BLOCK_R)
    if j < n_qk:
        c0 = j * BLOCK_C
        _qf, q3 = _load_feats(Q, q_off, rmask, c0, C, True, DA, BLOCK_R, BLOCK_C)
        dqf = tl.zeros((BLOCK_R, BLOCK_C * 16), dtype=tl.float32)
        for start in range(0, M, BLOCK_M):
            m, kmask, k_off = _keys(pid_g, start, HK, M, sk_b, sk_h, sk_n, BLOCK_M)
            kf, _k3 = _load_feats(K, k_off, kmask, c0, C, False, DA, BLOCK_M, BLOCK_C)
            po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
            ds = tl.load(DS + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
            dqf += tl.dot(ds, kf, input_precision=DOT_PREC)
        dq = _features_grad(q3, tl.reshape(dqf, (BLOCK_R, BLOCK_C, 16)), True, DA)
        _u28_0, _u28_1, _u28_2, dq_off = _rows(
            pid_g, pid_r, HK, G, N, R, sdq_b, sdq_h, sdq_n, BLOCK_R
        )
        qo, qm = _mv_offsets(dq_off, rmask, c0, C, BLOCK_C)
        tl.store(DQ + qo, dq.to(DQ.dtype.element_ty), mask=qm)
    elif HAS_S:
        dqs = tl.zeros((BLOCK_R, S_PAD), dtype=tl.float32)
        for start in range(0, M, BLOCK_M):
            m, kmask, ks_off = _keys(pid_g, start, HK, M, sks_b, sks_h, sks_n, BLOCK_M)
            o, msk = _flat_offsets(ks_off, kmask, 0, S, S_PAD)
            ks = tl.load(KS + o, mask=msk, other=0.0).to(tl.float32)
            po = pid_g.to(tl.int64) * R * M + r.to(tl.int64)[:, None] * M + m[None, :]
            ds = tl.load(DS + po, mask=rmask[:, None] & kmask[None, :], other=0.0)
            dqs += tl.dot(ds, ks, input_precision=DOT_PREC)
        _u29_0, _u29_1, _u29_2, dqs_off = _rows(
            pid_g, pid_r, HK, G, N, R, sdqs_b, sdqs_h, sdqs_n, BLOCK_R
        )
        o, msk = _flat_offsets(dqs_off, rmask, 0, S, S_PAD)
        tl.store(DQS + o, dqs.to(DQS.dtype.element_ty), mask=msk)
