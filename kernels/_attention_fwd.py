"""The forward kernel of the GATr attention (``hpga_kernels.attention``; its launcher is
``attention._forward``, the design is in that module's docstring).
"""

import triton
import triton.language as tl

from ._attention_stages import (
    _KEY,
    _allowed,
    _configs,
    _flat_offsets,
    _keys,
    _logits,
    _prune,
    _rows,
)
from ._common import tune_bench


# ----------------------------------------------------------------------------------------------
# forward kernel
# ----------------------------------------------------------------------------------------------
@triton.autotune(
    configs=_configs(),
    key=_KEY,
    prune_configs_by={"early_config_prune": _prune},
    do_bench=tune_bench,
)
@triton.jit
def _attn_fwd_kernel(
    Q, K, V, QS, KS, VS, O, OS, LSE,
    sq_b, sq_h, sq_n, sk_b, sk_h, sk_n, sv_b, sv_h, sv_n,
    sqs_b, sqs_h, sqs_n, sks_b, sks_h, sks_n, svs_b, svs_h, svs_n,
    so_b, so_h, so_n, sos_b, sos_h, sos_n,
    HK, G, N, R, M, C, CV, S, SV, qk_scale,
    DA: tl.constexpr, CAUSAL: tl.constexpr, HAS_S: tl.constexpr, HAS_VS: tl.constexpr,
    SINGLE_KV: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_M: tl.constexpr,
    S_PAD: tl.constexpr, SV_PAD: tl.constexpr, DOT_PREC: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_CV: tl.constexpr,
):  # fmt: skip
    pid_g = tl.program_id(0)
    pid_r = tl.program_id(1)
    pid_v = tl.program_id(2)
    r, n, rmask, q_off = _rows(pid_g, pid_r, HK, G, N, R, sq_b, sq_h, sq_n, BLOCK_R)
    _u1_0, _u1_1, _u1_2, qs_off = _rows(pid_g, pid_r, HK, G, N, R, sqs_b, sqs_h, sqs_n, BLOCK_R)
    _u2_0, _u2_1, _u2_2, o_off = _rows(pid_g, pid_r, HK, G, N, R, so_b, so_h, so_n, BLOCK_R)
    _u3_0, _u3_1, _u3_2, os_off = _rows(pid_g, pid_r, HK, G, N, R, sos_b, sos_h, sos_n, BLOCK_R)

    if SINGLE_KV:
        # All keys in one tile: exact softmax once, then stream the value chunks.
        m, kmask, k_off = _keys(pid_g, 0, HK, M, sk_b, sk_h, sk_n, BLOCK_M)
        _u4_0, _u4_1, ks_off = _keys(pid_g, 0, HK, M, sks_b, sks_h, sks_n, BLOCK_M)
        _u5_0, _u5_1, v_off = _keys(pid_g, 0, HK, M, sv_b, sv_h, sv_n, BLOCK_M)
        _u6_0, _u6_1, vs_off = _keys(pid_g, 0, HK, M, svs_b, svs_h, svs_n, BLOCK_M)
        s = _logits(Q, K, QS, KS, q_off, rmask, k_off, kmask, qs_off, ks_off, C, S,
                    DA, HAS_S, BLOCK_R, BLOCK_M, BLOCK_C, S_PAD, DOT_PREC)  # fmt: skip
        s = tl.where(_allowed(n, m, kmask, CAUSAL), s * qk_scale, float("-inf"))
        m_i = tl.max(s, axis=1)
        p = tl.exp2(s - m_i[:, None])
        l_i = tl.sum(p, axis=1)
        p = p / l_i[:, None]
        for cv0 in range(0, CV, BLOCK_CV):
            vo, vm = _flat_offsets(v_off, kmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            v = tl.load(V + vo, mask=vm, other=0.0).to(tl.float32)
            acc = tl.dot(p, v, input_precision=DOT_PREC)
            oo, om = _flat_offsets(o_off, rmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            tl.store(O + oo, acc.to(O.dtype.element_ty), mask=om)
        if HAS_VS:
            vso, vsm = _flat_offsets(vs_off, kmask, 0, SV, SV_PAD)
            vs = tl.load(VS + vso, mask=vsm, other=0.0).to(tl.float32)
            acc_s = tl.dot(p, vs, input_precision=DOT_PREC)
            oso, osm = _flat_offsets(os_off, rmask, 0, SV, SV_PAD)
            tl.store(OS + oso, acc_s.to(OS.dtype.element_ty), mask=osm)
        tl.store(LSE + pid_g * R + r, m_i + tl.log2(l_i), mask=rmask)
    else:
        # Online softmax over key blocks; this program owns value chunk pid_v (and, for
        # pid_v == 0, the value scalars and the LSE).
        cv0 = pid_v * BLOCK_CV
        # Widths that are zero outside program 0 (value scalars, LSE rows): masks stay plain
        # comparisons.
        sv_w = tl.where(pid_v == 0, SV, 0)
        r_w = tl.where(pid_v == 0, R, 0)
        m_i = tl.full((BLOCK_R,), float("-inf"), dtype=tl.float32)
        l_i = tl.zeros((BLOCK_R,), dtype=tl.float32)
        acc = tl.zeros((BLOCK_R, BLOCK_CV * 16), dtype=tl.float32)
        acc_s = tl.zeros((BLOCK_R, SV_PAD), dtype=tl.float32)
        for start in range(0, M, BLOCK_M):
            m, kmask, k_off = _keys(pid_g, start, HK, M, sk_b, sk_h, sk_n, BLOCK_M)
            _u7_0, _u7_1, ks_off = _keys(pid_g, start, HK, M, sks_b, sks_h, sks_n, BLOCK_M)
            _u8_0, _u8_1, v_off = _keys(pid_g, start, HK, M, sv_b, sv_h, sv_n, BLOCK_M)
            _u9_0, _u9_1, vs_off = _keys(pid_g, start, HK, M, svs_b, svs_h, svs_n, BLOCK_M)
            s = _logits(Q, K, QS, KS, q_off, rmask, k_off, kmask, qs_off, ks_off, C, S,
                        DA, HAS_S, BLOCK_R, BLOCK_M, BLOCK_C, S_PAD, DOT_PREC)  # fmt: skip
            s = tl.where(_allowed(n, m, kmask, CAUSAL), s * qk_scale, float("-inf"))
            m_new = tl.maximum(m_i, tl.max(s, axis=1))
            alpha = tl.exp2(m_i - m_new)
            p = tl.exp2(s - m_new[:, None])
            l_i = l_i * alpha + tl.sum(p, axis=1)
            vo, vm = _flat_offsets(v_off, kmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
            v = tl.load(V + vo, mask=vm, other=0.0).to(tl.float32)
            acc = acc * alpha[:, None] + tl.dot(p, v, input_precision=DOT_PREC)
            if HAS_VS:
                vso, vsm = _flat_offsets(vs_off, kmask, 0, sv_w, SV_PAD)
                vs = tl.load(VS + vso, mask=vsm, other=0.0).to(tl.float32)
                acc_s = acc_s * alpha[:, None] + tl.dot(p, vs, input_precision=DOT_PREC)
            m_i = m_new
        acc = acc / l_i[:, None]
        oo, om = _flat_offsets(o_off, rmask, cv0 * 16, CV * 16, BLOCK_CV * 16)
        tl.store(O + oo, acc.to(O.dtype.element_ty), mask=om)
        if HAS_VS:
            acc_s = acc_s / l_i[:, None]
            oso, osm = _flat_offsets(os_off, rmask, 0, sv_w, SV_PAD)
            tl.store(OS + oso, acc_s.to(OS.dtype.element_ty), mask=osm)
        tl.store(LSE + pid_g * R + r, m_i + tl.log2(l_i), mask=r < r_w)
