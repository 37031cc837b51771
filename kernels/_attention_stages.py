"""The shared parts of the GATr attention kernels (``hpga_kernels.attention``): the blade-table
constants, the autotune configs and key, and the ``@triton.jit`` helpers (feature tiles in the
free e0-slots and their gradient, the logits of a row block against a key block, row and key
indexing); the way the features are formed is described in ``attention``'s module docstring.
"""

import triton
import triton.language as tl

from hpga_fast.pga import tables

from ._common import next_pow2
from ._config import SINGLE_CONFIG

# ----------------------------------------------------------------------------------------------
# constants (all derived from the blade tables)
# ----------------------------------------------------------------------------------------------
# Bit i set = component i is one of the 8 inner-product (e0-free) components.
_IP_BITS = sum(1 << i for i in tables.INNER_PRODUCT_INDICES)
# The e0-trivector components q, k of the distance term (attention_features' mv[..., 11:14]) and
# the e123 component q₀, k₀ (mv[..., 14]).
_TRI = tuple(tables.BLADE_INDEX[b] for b in ((0, 1, 2), (0, 1, 3), (0, 2, 3)))
_TRI_BITS = sum(1 << i for i in _TRI)
_T0_INDEX = tables.BLADE_INDEX[(1, 2, 3)]
# Two e0-slots that are neither inner-product nor trivector slots carry the two norm features.
_FREE = tuple(i for i in range(16) if not (_IP_BITS >> i) & 1 and i not in _TRI)
IP_BITS = tl.constexpr(_IP_BITS)
TRI_BITS = tl.constexpr(_TRI_BITS)
T0_INDEX = tl.constexpr(_T0_INDEX)
SLOT_A = tl.constexpr(_FREE[0])
SLOT_B = tl.constexpr(_FREE[1])


def _configs():
    cfgs = [
        triton.Config({"BLOCK_C": bc, "BLOCK_CV": bcv}, num_warps=w, num_stages=st)
        for bc, bcv, w, st in (
            (4, 4, 4, 1),
            (2, 2, 4, 1),
            (8, 8, 4, 1),
            (4, 8, 8, 1),
            (8, 8, 8, 2),
            (2, 4, 2, 1),
            (16, 16, 8, 1),
        )
    ]
    return cfgs[:1] if SINGLE_CONFIG else cfgs


def _prune(configs, named_args, **kwargs):
    """Drop chunk widths far beyond the channel counts (pure masked work); keep at least one."""
    c, cv = named_args["C"], named_args["CV"]
    keep = [
        cfg
        for cfg in configs
        if cfg.kwargs["BLOCK_C"] <= max(2, next_pow2(c))
        and cfg.kwargs["BLOCK_CV"] <= max(2, next_pow2(cv))
    ]
    return keep or configs[:1]


_KEY = ["R", "M", "C", "CV", "S", "SV", "DA", "CAUSAL", "DOT_PREC"]


# ----------------------------------------------------------------------------------------------
# @triton.jit helpers
# ----------------------------------------------------------------------------------------------
@triton.jit
def _comp_classes():
    """(1, 1, 16) component index and its inner-product / e0-trivector class."""
    comp = tl.arange(0, 16)
    is_ip = ((tl.full((16,), IP_BITS, tl.int32) >> comp) & 1) != 0
    is_t = ((tl.full((16,), TRI_BITS, tl.int32) >> comp) & 1) != 0
    return comp[None, None, :], is_ip[None, None, :], is_t[None, None, :]


@triton.jit
def _mv_offsets(row_off, row_mask, c0, C, BLOCK_C: tl.constexpr):
    """Offsets/mask of a (rows, BLOCK_C, 16) tile of channels c0.. of a (..., C, 16) row."""
    c = c0 + tl.arange(0, BLOCK_C)
    comp = tl.arange(0, 16)
    offs = row_off[:, None, None] + (c * 16)[None, :, None] + comp[None, None, :]
    mask = row_mask[:, None, None] & (c < C)[None, :, None] & (comp < 16)[None, None, :]
    return offs, mask


@triton.jit
def _flat_offsets(row_off, row_mask, f0, W, BLOCK_F: tl.constexpr):
    """Offsets/mask of a (rows, BLOCK_F) tile of features f0.. of a row of W contiguous values."""
    f = f0 + tl.arange(0, BLOCK_F)
    return row_off[:, None] + f[None, :], row_mask[:, None] & (f < W)[None, :]


@triton.jit
def _features(x, IS_QUERY: tl.constexpr, DA: tl.constexpr):
    """Attention features of a (rows, BLOCK_C, 16) multivector tile, in the slots of x."""
    comp, is_ip, is_t = _comp_classes()
    f = tl.where(is_ip, x, 0.0)
    if DA:
        t0 = tl.sum(tl.where(comp == T0_INDEX, x, 0.0), axis=2)[:, :, None]
        tt = tl.sum(tl.where(is_t, x * x, 0.0), axis=2)[:, :, None]
        if IS_QUERY:
            f = tl.where(comp == SLOT_A, t0 * t0, f)
            f = tl.where(comp == SLOT_B, tt, f)
            f = tl.where(is_t, 2.0 * t0 * x, f)
        else:
            f = tl.where(comp == SLOT_A, -tt, f)
            f = tl.where(comp == SLOT_B, -(t0 * t0), f)
            f = tl.where(is_t, t0 * x, f)
    return f


@triton.jit
def _features_grad(x, df, IS_QUERY: tl.constexpr, DA: tl.constexpr):
    """Gradient w.r.t. the multivector tile x given the gradient df of `_features(x)`."""
    comp, is_ip, is_t = _comp_classes()
    dx = tl.where(is_ip, df, 0.0)
    if DA:
        t0 = tl.sum(tl.where(comp == T0_INDEX, x, 0.0), axis=2)[:, :, None]
        d_a = tl.sum(tl.where(comp == SLOT_A, df, 0.0), axis=2)[:, :, None]
        d_b = tl.sum(tl.where(comp == SLOT_B, df, 0.0), axis=2)[:, :, None]
        xdt = tl.sum(tl.where(is_t, x * df, 0.0), axis=2)[:, :, None]
        if IS_QUERY:
            # f_A = t0², f_B = Σ x_j², f_j = 2 t0 x_j
            dt0 = 2.0 * t0 * d_a + 2.0 * xdt
            dx = tl.where(is_t, 2.0 * x * d_b + 2.0 * t0 * df, dx)
        else:
            # f_A = −Σ x_j², f_B = −t0², f_j = t0 x_j
            dt0 = -2.0 * t0 * d_b + xdt
            dx = tl.where(is_t, -2.0 * x * d_a + t0 * df, dx)
        dx = tl.where(comp == T0_INDEX, dx + dt0, dx)
    return dx


@triton.jit
def _load_feats(ptr, row_off, row_mask, c0, C, IS_QUERY: tl.constexpr, DA: tl.constexpr,
                ROWS: tl.constexpr, BLOCK_C: tl.constexpr):  # fmt: skip
    """(ROWS, BLOCK_C·16) feature tile of channels c0.. (and the raw (ROWS, BLOCK_C, 16) tile)."""
    offs, mask = _mv_offsets(row_off, row_mask, c0, C, BLOCK_C)
    x = tl.load(ptr + offs, mask=mask, other=0.0).to(tl.float32)
    f = _features(x, IS_QUERY, DA)
    return tl.reshape(f, (ROWS, BLOCK_C * 16)), x


@triton.jit
def _logits(Q, K, QS, KS, q_off, rmask, k_off, kmask, qs_off, ks_off, C, S,
            DA: tl.constexpr, HAS_S: tl.constexpr, BLOCK_R: tl.constexpr,
            BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr, S_PAD: tl.constexpr,
            DOT_PREC: tl.constexpr):  # fmt: skip
    """Unscaled logits (BLOCK_R, BLOCK_M) of one row block against one key block."""
    s = tl.zeros((BLOCK_R, BLOCK_M), dtype=tl.float32)
    for c0 in range(0, C, BLOCK_C):
        qf, _ = _load_feats(Q, q_off, rmask, c0, C, True, DA, BLOCK_R, BLOCK_C)
        kf, _ = _load_feats(K, k_off, kmask, c0, C, False, DA, BLOCK_M, BLOCK_C)
        s += tl.dot(qf, tl.trans(kf), input_precision=DOT_PREC)
    if HAS_S:
        o, m = _flat_offsets(qs_off, rmask, 0, S, S_PAD)
        qs = tl.load(QS + o, mask=m, other=0.0).to(tl.float32)
        o, m = _flat_offsets(ks_off, kmask, 0, S, S_PAD)
        ks = tl.load(KS + o, mask=m, other=0.0).to(tl.float32)
        s += tl.dot(qs, tl.trans(ks), input_precision=DOT_PREC)
    return s


@triton.jit
def _rows(pid_g, pid_r, HK, G, N, R, sb, sh, sn, BLOCK_R: tl.constexpr):
    """Row indices of a row block of kv group pid_g: query position n, validity, offsets."""
    b = (pid_g // HK).to(tl.int64)
    hk = pid_g % HK
    r = pid_r * BLOCK_R + tl.arange(0, BLOCK_R)
    h = (hk * G + r // N).to(tl.int64)
    n = r % N
    return r, n, r < R, b * sb + h * sh + n.to(tl.int64) * sn


@triton.jit
def _keys(pid_g, start, HK, M, sb, sh, sn, BLOCK_M: tl.constexpr):
    """Key indices of one key block of kv group pid_g: index, validity, offsets."""
    b = (pid_g // HK).to(tl.int64)
    hk = (pid_g % HK).to(tl.int64)
    m = start + tl.arange(0, BLOCK_M)
    return m, m < M, b * sb + hk * sh + m.to(tl.int64) * sn


@triton.jit
def _allowed(n, m, kmask, CAUSAL: tl.constexpr):
    ok = kmask[None, :] & (n[:, None] >= 0)
    if CAUSAL:
        ok = ok & (m[None, :] <= n[:, None])
    return ok
