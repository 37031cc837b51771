"""Equivalence suite for hpga_kernels.geometric_attention against the float64 torch reference.

CPU: Triton interpreter at small shapes. GPU (``pytest tests/kernels/test_attention.py``, or
``-m gpu`` for the large cases only): real hPGA-DP / large shapes.
"""

from __future__ import annotations

import importlib

import pytest
import torch

import hpga_fast
from hpga_fast.pga import layers as L

A = importlib.import_module("hpga_kernels.attention")
_common = importlib.import_module("hpga_kernels._common")
_config = importlib.import_module("hpga_kernels._config")

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}

# (B, H, Hk, N, M, C, Cv, S, Sv)
CPU_SHAPES = [
    (2, 2, 2, 5, 5, 3, 2, 5, 3),  # scalars everywhere
    (1, 1, 1, 1, 1, 1, 1, 0, 0),  # one token, one channel
    (0, 2, 2, 4, 4, 3, 3, 2, 2),  # empty batch
    (1, 2, 2, 7, 7, 3, 3, 5, 5),  # prime sizes
    (2, 3, 1, 4, 4, 5, 3, 0, 0),  # multi-query, no scalars
    (1, 3, 1, 3, 6, 2, 2, 3, 0),  # multi-query, N != M, scalars only in the logits
    (1, 2, 2, 5, 5, 2, 3, 0, 4),  # value scalars only
]
GPU_SHAPES = CPU_SHAPES + [
    (256, 8, 8, 16, 16, 2, 2, 4, 4),  # hPGA-DP: 16 mv channels over 8 heads
    (256, 8, 1, 16, 16, 4, 4, 4, 4),  # hPGA-DP, 32 channels, multi-query
    (67, 5, 5, 61, 59, 13, 11, 7, 3),  # primes, several key blocks
]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
# "large": whole benchmark shape on the GPU; on the CPU the same test at a size the
# interpreter runs quickly (one tile of 16 tokens, 4 heads sharing one kv head).
LARGE = (4096, 8, 8, 16, 16, 8, 8, 4, 4) if CUDA else (3, 4, 1, 16, 16, 4, 4, 4, 4)
# Forces the general path (online softmax, several row/key blocks, P/dS buffers).
GENERAL_SHAPES = [
    (1, 3, 1, 7, 7, 3, 5, 5, 3),  # 21 rows > 16: several row blocks, one key block
    (1, 2, 2, 37, 37, 3, 5, 5, 3),  # several key blocks
    (1, 2, 1, 9, 20, 2, 3, 0, 2),
]


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


def _rel(out, ref):
    assert out is not None and ref is not None
    assert out.shape == ref.shape
    assert torch.isfinite(out).all(), "non-finite values (NaN poison not overwritten?)"
    out, ref = out.double(), ref.double()
    den = ref.norm()
    if den == 0:
        return out.norm().item()
    return ((out - ref).norm() / den).item()


def _make(shape, dtype, device=DEVICE, noncontig=False):
    """Random leaf tensors and a function building the six attention inputs from them.

    With ``noncontig`` the inputs are views as GeometricAttention builds them: heads split off a
    (B, N, heads·C, 16) projection and transposed, k and v slices of one projection, strided
    scalars.
    """
    b, h, hk, n, m, c, cv, s, sv = shape

    def mk(*sh):
        return torch.randn(*sh, device=device).to(dtype).requires_grad_()

    if noncontig:
        leaves = [mk(b, n, h, c, 16), mk(b, m, 2 * hk, max(c, cv) + 1, 16)]
        leaves += [mk(b, n, h, s + 2), mk(b, m, hk, 2 * s)] if s else []
        leaves += [mk(b, m, hk, sv)] if sv else []

        def build(lv):
            q = lv[0].transpose(1, 2)
            kv = lv[1].transpose(1, 2)
            k, v = kv[:, :hk, :, :c], kv[:, hk:, :, 1 : cv + 1]
            qs = lv[2].transpose(1, 2)[..., 1 : s + 1] if s else None
            ks = lv[3].transpose(1, 2)[..., ::2] if s else None
            vs = lv[-1].transpose(1, 2) if sv else None
            return q, k, v, qs, ks, vs

        return leaves, build
    leaves = [mk(b, h, n, c, 16), mk(b, hk, m, c, 16), mk(b, hk, m, cv, 16)]
    leaves += [mk(b, h, n, s), mk(b, hk, m, s)] if s else []
    leaves += [mk(b, hk, m, sv)] if sv else []

    def build(lv):
        return (*lv[:3], lv[3] if s else None, lv[4] if s else None, lv[-1] if sv else None)

    return leaves, build


def _check(shape, dtype=torch.float32, da=False, causal=False, impl="triton", noncontig=False,
           fn=None):  # fmt: skip
    torch.manual_seed(hash((shape, da, causal, noncontig)) % 2**31)
    leaves, build = _make(shape, dtype, noncontig=noncontig)
    fn = fn or (lambda *a, **kw: A.geometric_attention(*a, **kw, impl=impl))
    out_mv, out_s = fn(*build(leaves), distance_aware=da, causal=causal)

    leaves64 = [t.detach().double().requires_grad_() for t in leaves]
    inputs64 = build(leaves64)
    ref_mv, ref_s = L.geometric_attention(*inputs64, distance_aware=da, causal=causal)
    tol = TOL[dtype]
    assert _rel(out_mv, ref_mv) < tol
    assert (out_s is None) == (ref_s is None)
    if ref_s is not None:
        assert _rel(out_s, ref_s) < tol

    # Random upstream gradients (non-contiguous for the multivector output).
    g_mv = torch.randn(*ref_mv.shape[:-1], 32, dtype=torch.float64, device=DEVICE)[..., ::2]
    g_s = None if ref_s is None else torch.randn_like(ref_s)
    loss = (out_mv * g_mv.to(dtype)).sum()
    ref_loss = (ref_mv * g_mv).sum()
    if g_s is not None:
        loss = loss + (out_s * g_s.to(dtype)).sum()
        ref_loss = ref_loss + (ref_s * g_s).sum()
    grads = torch.autograd.grad(loss, leaves, allow_unused=True)
    ref_grads = torch.autograd.grad(ref_loss, leaves64, allow_unused=True)
    # A gradient that is exactly zero in float64 (q and k with one key: the softmax is constant)
    # comes out of the flash backward as the rounding left over by dP - rowsum(dO * O), a
    # cancellation with no signal left, so no relative error exists. It is bounded against the
    # largest reference gradient at 10x the dtype's tolerance: on an H100, fp32, the 1-item
    # distance-aware case left 4.05e-5 against a largest gradient of 3.50 (1.16e-5 of it).
    scale = max(rg.double().norm().item() for rg in ref_grads if rg is not None)
    for i, (g, rg) in enumerate(zip(grads, ref_grads)):
        if rg is None:
            continue
        if rg.norm() == 0:
            assert g is not None and torch.isfinite(g).all(), f"grad of input {i}"
            assert g.double().norm().item() <= 10 * tol * scale, f"grad of input {i}"
        else:
            assert _rel(g, rg) < tol, f"grad of input {i}"
    return out_mv, out_s


def _make_ids(shapes):
    return ["x".join(map(str, s)) for s in shapes]


@pytest.mark.parametrize("causal", [False, True], ids=["full", "causal"])
@pytest.mark.parametrize("da", [False, True], ids=["ip", "dist"])
@pytest.mark.parametrize("shape", SHAPES, ids=_make_ids(SHAPES))
def test_forward_backward(shape, da, causal):
    _check(shape, da=da, causal=causal)


@pytest.mark.parametrize("causal", [False, True], ids=["full", "causal"])
@pytest.mark.parametrize("shape", GENERAL_SHAPES, ids=_make_ids(GENERAL_SHAPES))
def test_general_path(shape, causal, monkeypatch):
    """Online softmax over key blocks, several row blocks, the unfused dK/dV and dQ kernels."""
    if not CUDA:
        monkeypatch.setattr(A, "MAX_BLOCK_M", 16)
        monkeypatch.setattr(A, "MAX_BLOCK_R", 16)
    else:
        shape = (3, shape[1], shape[2], 150, 170, *shape[5:])
    _check(shape, da=True, causal=causal)


# Sequences whose keys fit one tile but whose backward is split (tile above FUSED_BWD_MAX_TILE):
# kernel A's delta from rowsum(P ∘ dP), several row blocks of SPLIT_BLOCK_R.
SPLIT_SHAPES = [
    (2, 2, 2, 5, 5, 3, 2, 5, 3),  # one row block
    (1, 2, 2, 37, 37, 3, 5, 5, 3),  # 37 rows: three row blocks of 16 (CPU) / two of 32 (GPU)
    (2, 3, 1, 13, 11, 2, 3, 0, 2),  # multi-query: 39 rows of one kv group, value scalars only
    (0, 2, 2, 20, 20, 3, 3, 2, 2),  # empty batch
]


@pytest.mark.parametrize("causal", [False, True], ids=["full", "causal"])
@pytest.mark.parametrize("da", [False, True], ids=["ip", "dist"])
@pytest.mark.parametrize("shape", SPLIT_SHAPES, ids=_make_ids(SPLIT_SHAPES))
def test_split_backward(shape, da, causal, monkeypatch):
    monkeypatch.setattr(A, "FUSED_BWD_MAX_TILE", 0)
    if not CUDA:
        monkeypatch.setattr(A, "SPLIT_BLOCK_R", 16)
    pl = A._plan(*shape, da, causal, torch.float32, torch.device(DEVICE))
    assert not pl["FUSED"] and pl["BWD_BLOCK_R"] <= max(16, A.SPLIT_BLOCK_R)
    _check(shape, da=da, causal=causal)


def test_fused_backward_rule():
    """Fused only while the whole (rows x keys) tile is small; split row blocks stay capped."""
    dev = torch.device(DEVICE)
    small = A._plan(256, 4, 4, 16, 16, 4, 4, 8, 8, False, False, torch.float32, dev)
    assert small["FUSED"] and small["BWD_BLOCK_R"] == small["BLOCK_R"] == 16
    big = A._plan(256, 8, 8, 64, 64, 8, 8, 16, 16, False, False, torch.float32, dev)
    assert big["SINGLE_KV"] and not big["FUSED"]
    assert big["BLOCK_R"] == 64 and big["BWD_BLOCK_R"] == A.SPLIT_BLOCK_R
    mq = A._plan(2, 4, 1, 16, 16, 4, 4, 8, 8, False, False, torch.float32, dev)  # 64 rows
    assert not mq["FUSED"]


def test_dot_precision_follows_allow_tf32(monkeypatch):
    """fp32 dots follow torch's TF32 flag on CUDA (as the Triton GEMMs do), can be forced, and
    stay exact under the interpreter / on the CPU; half inputs always use tf32."""
    saved = torch.backends.cuda.matmul.allow_tf32
    try:
        for flag in (False, True):
            torch.backends.cuda.matmul.allow_tf32 = flag
            got = A._dot_precision(torch.float32, torch.device(DEVICE))
            want = "tf32" if (flag and CUDA and not _config.INTERPRET) else "ieee"
            assert got == want
        assert A._dot_precision(torch.float32, torch.device("cpu")) == "ieee"
        assert A._dot_precision(torch.bfloat16, torch.device(DEVICE)) == "tf32"
        for forced in ("ieee", "tf32x3"):
            monkeypatch.setattr(A, "FP32_DOT_PRECISION", forced)
            assert A._dot_precision(torch.float32, torch.device(DEVICE)) == forced
    finally:
        torch.backends.cuda.matmul.allow_tf32 = saved


@pytest.mark.parametrize("noncontig", [False, True], ids=["contig", "strided"])
def test_noncontiguous(noncontig):
    _check((2, 3, 3, 5, 5, 3, 2, 3, 2), da=True, causal=True, noncontig=noncontig)
    _check((2, 3, 1, 5, 5, 3, 2, 3, 2), da=False, causal=False, noncontig=noncontig)


@pytest.mark.parametrize("da", [False, True], ids=["ip", "dist"])
def test_bf16(da):
    _check((2, 2, 1, 5, 5, 3, 3, 3, 2), dtype=torch.bfloat16, da=da, causal=True)


@pytest.mark.parametrize("impl", ["sdpa", "auto"])
@pytest.mark.parametrize("shape", [(2, 3, 1, 5, 5, 3, 2, 3, 2), (1, 2, 2, 4, 4, 2, 3, 0, 0)])
def test_other_impls(shape, impl):
    _check(shape, da=True, causal=True, impl=impl)


def test_auto_table(monkeypatch):
    seen = []
    monkeypatch.setattr(A, "AUTO_TABLE", [(lambda info: seen.append(info) or True, "sdpa")])
    _check((1, 2, 2, 3, 3, 2, 2, 0, 0), impl="auto")
    assert seen and seen[0]["N"] == 3 and seen[0]["Hk"] == 2


def test_no_keys():
    """M = 0: the reference's softmax over nothing gives zero outputs and zero gradients."""
    q = torch.randn(1, 2, 3, 2, 16, device=DEVICE, requires_grad=True)
    k = torch.randn(1, 2, 0, 2, 16, device=DEVICE, requires_grad=True)
    v = torch.randn(1, 2, 0, 3, 16, device=DEVICE, requires_grad=True)
    o, _ = A.geometric_attention(q, k, v)
    ref, _ = L.geometric_attention(q, k, v)
    assert torch.equal(o, ref)
    (gq,) = torch.autograd.grad((o * torch.randn_like(o)).sum(), [q])
    assert torch.equal(gq, torch.zeros_like(q))


@pytest.mark.gpu
def test_large():
    """hPGA-DP-scale case on the GPU (batch 4096 × 8 heads × 16 tokens); CPU: small stand-in."""
    _check(LARGE, da=True, causal=False)
    _check(LARGE, da=False, causal=True)


def test_through_ops_backend_triton():
    def fn(*a, **kw):
        with hpga_fast.backend("triton"):
            return hpga_fast.ops.geometric_attention(*a, **kw)

    _check((2, 2, 1, 4, 4, 3, 2, 3, 2), da=True, causal=True, fn=fn)


def test_errors():
    q = torch.randn(1, 2, 3, 2, 16, device=DEVICE)
    k = torch.randn(1, 2, 3, 2, 16, device=DEVICE)
    s = torch.randn(1, 2, 3, 4, device=DEVICE)
    with pytest.raises(ValueError, match="both"):
        A.geometric_attention(q, k, k, q_s=s)
    with pytest.raises(ValueError, match="heads"):
        A.geometric_attention(q, torch.randn(1, 3, 3, 2, 16, device=DEVICE), k)
    with pytest.raises(ValueError, match="impl"):
        A.geometric_attention(q, k, k, impl="flash")
    with pytest.raises(TypeError):
        A.geometric_attention(q.double(), k.double(), k.double())


# ---------------------------------------------------------------------------------------------
# packed, token-major q|k|v (what GeometricAttention calls): the heads are strided views of one
# projection, output and gradient are written token-major
# ---------------------------------------------------------------------------------------------
# (lead, N, H, Hk, C, S)
PACKED_SHAPES = [
    ((2,), 5, 2, 2, 3, 5),
    ((1,), 1, 1, 1, 1, 0),  # one token, one channel, no scalars
    ((0,), 4, 2, 2, 3, 2),  # empty batch
    ((2, 3), 7, 3, 1, 5, 3),  # two lead dims, multi-query, primes
    ((3,), 13, 2, 2, 2, 7),  # 13 tokens x 2 heads: several rows, one key tile
]
if CUDA:
    PACKED_SHAPES += [((256,), 16, 4, 4, 4, 8), ((256,), 16, 4, 1, 8, 8), ((3,), 150, 2, 2, 3, 5)]


def _split_ref(qkv, h, hk, mv: bool):
    n_lead = qkv.ndim - (3 if mv else 2)
    b = 1
    for d in qkv.shape[:n_lead]:
        b *= d
    parts = h + 2 * hk
    c = qkv.shape[n_lead + 1] // parts
    t = qkv.reshape(b, qkv.shape[n_lead], parts, c, *((16,) if mv else ()))
    t = t.transpose(1, 2)  # (B, heads, N, c[, 16])
    return t[:, :h], t[:, h : h + hk], t[:, h + hk :]


def _merge_ref(o, lead, mv: bool):
    o = o.transpose(1, 2)  # (B, N, H, c[, 16])
    return o.reshape(*lead, o.shape[1], o.shape[2] * o.shape[3], *((16,) if mv else ()))


def _packed_case(shape, dtype=torch.float32, da=False, causal=False, fn=None, strided=False):
    lead, n, h, hk, c, s = shape
    torch.manual_seed(hash((shape, da, causal, strided)) % 2**31)
    parts = h + 2 * hk
    if strided:  # channel slice of a wider tensor and a strided scalar view
        x = torch.randn(*lead, n, parts * c + 3, 16, device=DEVICE).to(dtype)
        x = x[..., 1 : parts * c + 1, :]
        xs = torch.randn(*lead, n, 2 * parts * s, device=DEVICE).to(dtype)[..., ::2] if s else None
    else:
        x = torch.randn(*lead, n, parts * c, 16, device=DEVICE).to(dtype)
        xs = torch.randn(*lead, n, parts * s, device=DEVICE).to(dtype) if s else None
    leaves = [x.detach().requires_grad_()] + ([xs.detach().requires_grad_()] if s else [])
    fn = fn or A.packed_geometric_attention
    out_mv, out_s = fn(leaves[0], leaves[1] if s else None, h, hk, da, causal)
    assert out_mv.shape == (*lead, n, h * c, 16)

    l64 = [t.detach().double().requires_grad_() for t in leaves]
    q, k, v = _split_ref(l64[0], h, hk, True)
    qs, ks, vs = _split_ref(l64[1], h, hk, False) if s else (None, None, None)
    ref_mv, ref_s = L.geometric_attention(q, k, v, qs, ks, vs, distance_aware=da, causal=causal)
    ref_mv = _merge_ref(ref_mv, lead, True)
    ref_s = None if ref_s is None else _merge_ref(ref_s, lead, False)
    tol = TOL[dtype]
    assert _rel(out_mv, ref_mv) < tol
    assert (out_s is None) == (ref_s is None)
    if s:
        assert out_s.shape == (*lead, n, h * s)
        assert _rel(out_s, ref_s) < tol
    g_mv = torch.randn_like(ref_mv)
    g_s = None if ref_s is None else torch.randn_like(ref_s)
    loss = (out_mv * g_mv.to(dtype)).sum() + (0 if g_s is None else (out_s * g_s.to(dtype)).sum())
    ref_loss = (ref_mv * g_mv).sum() + (0 if g_s is None else (ref_s * g_s).sum())
    grads = torch.autograd.grad(loss, leaves)
    ref_grads = torch.autograd.grad(ref_loss, l64)
    scale = max(rg.norm().item() for rg in ref_grads)
    assert scale > 0 or out_mv.numel() == 0
    for i, (g, rg) in enumerate(zip(grads, ref_grads)):
        assert g.shape == rg.shape and torch.isfinite(g).all(), f"grad of input {i}"
        if rg.norm() == 0:  # see _check: one key leaves q and k a zero gradient
            assert g.double().norm().item() <= tol * max(scale, 1.0), f"grad of input {i}"
        else:
            assert _rel(g, rg) < tol, f"grad of input {i}"


@pytest.mark.parametrize("causal", [False, True], ids=["full", "causal"])
@pytest.mark.parametrize("da", [False, True], ids=["ip", "dist"])
@pytest.mark.parametrize("shape", PACKED_SHAPES, ids=[str(s) for s in PACKED_SHAPES])
def test_packed(shape, da, causal):
    _packed_case(shape, da=da, causal=causal)


def test_packed_strided_inputs_and_split_backward(monkeypatch):
    _packed_case(((2,), 5, 3, 1, 3, 2), da=True, causal=True, strided=True)
    monkeypatch.setattr(A, "FUSED_BWD_MAX_TILE", 0)
    if not CUDA:
        monkeypatch.setattr(A, "SPLIT_BLOCK_R", 16)
        monkeypatch.setattr(A, "MAX_BLOCK_M", 16)
        monkeypatch.setattr(A, "MAX_BLOCK_R", 16)
    _packed_case(((2,), 19, 2, 2, 3, 5), da=True, causal=False, strided=True)  # several key blocks


def test_packed_bf16():
    _packed_case(((2,), 5, 2, 1, 3, 3), dtype=torch.bfloat16, da=True, causal=True)


@pytest.mark.parametrize("impl", ["sdpa", "auto"])
def test_packed_other_impls(impl):
    def fn(*a):
        return A.packed_geometric_attention(*a, impl=impl)

    _packed_case(((2,), 5, 3, 1, 3, 2), da=True, causal=True, fn=fn)


@pytest.mark.parametrize("backend", ["reference", "triton"])
def test_packed_through_ops(backend):
    """ops.packed_geometric_attention on both backends (the reference is the packing in
    hpga_fast.pga.layers, the triton one the kernel's), against the independent unpacking."""

    def fn(*a):
        with hpga_fast.backend(backend):
            return hpga_fast.ops.packed_geometric_attention(*a)

    shape = ((2,), 5, 2, 2, 3, 4)
    if backend == "reference":
        torch.manual_seed(1)
        x = torch.randn(2, 5, 18, 16, dtype=torch.float64, requires_grad=True)
        xs = torch.randn(2, 5, 24, dtype=torch.float64, requires_grad=True)
        o, os_ = fn(x, xs, 2, 2, True, True)
        q, k, v = _split_ref(x, 2, 2, True)
        qs, ks, vs = _split_ref(xs, 2, 2, False)
        r, rs = L.geometric_attention(q, k, v, qs, ks, vs, distance_aware=True, causal=True)
        torch.testing.assert_close(o, _merge_ref(r, (2,), True), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(os_, _merge_ref(rs, (2,), False), rtol=1e-12, atol=1e-12)
        return
    _packed_case(shape, da=True, causal=True, fn=fn)


def test_packed_errors():
    x = torch.randn(2, 5, 12, 16, device=DEVICE)
    with pytest.raises(ValueError, match="kv_heads"):
        A.packed_geometric_attention(x, None, 2, 3)
    with pytest.raises(ValueError, match="qkv_mv"):
        A.packed_geometric_attention(x, None, 3, 3)  # 12 channels are not 9·c
    with pytest.raises(ValueError, match="qkv_s"):
        A.packed_geometric_attention(x, torch.randn(2, 5, 7, device=DEVICE), 2, 1)
    with pytest.raises(ValueError, match="impl"):
        A.packed_geometric_attention(x, None, 2, 1, impl="flash")
    with pytest.raises(ValueError, match="qkv_mv"):
        L.packed_geometric_attention(x, None, 3, 3)
