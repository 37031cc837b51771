"""Equivalence suite for hpga_kernels.equi_linear(_mixed) against the float64 torch reference.

CPU: Triton interpreter at small shapes. GPU (``pytest tests/kernels -m gpu`` or the whole file):
real hPGA-DP / large shapes.
"""

from __future__ import annotations

import importlib

import pytest
import torch

import hpga_fast
from hpga_fast.pga import functional as F
from hpga_fast.pga import layers as L

K = importlib.import_module("hpga_kernels.equi_linear")
from hpga_kernels import _common, _fold  # noqa: E402

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}

# (leading dims, in, out, in_s, out_s)
CPU_SHAPES = [
    ((1,), 1, 1, 0, 0),  # one token, one channel
    ((0,), 3, 5, 2, 2),  # empty batch
    ((2, 0, 3), 3, 5, 0, 0),
    ((7,), 13, 11, 0, 0),  # prime channel counts
    ((3, 5), 3, 7, 5, 3),
    ((2, 3), 2, 3, 4, 0),  # scalars in, none out
    ((2, 3), 2, 3, 0, 4),  # no scalars in, scalars out
    ((5,), 17, 2, 7, 19),
]
GPU_SHAPES = CPU_SHAPES + [
    ((256, 16), 16, 16, 32, 32),
    ((256, 16), 32, 32, 32, 32),
    ((1031,), 67, 61, 13, 11),
]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
# (67 rows: two row blocks of the interpreter's 64-row tile, the second partial)
SHAPES_67 = SHAPES + [((67,), 3, 5, 2, 3)]
LARGE = ((4096, 16), 64, 64, 32, 32) if CUDA else ((3, 70), 16, 16, 32, 32)


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)
    _fold.clear_fold_cache()
    yield
    _fold.clear_fold_cache()


def _rel(out, ref):
    assert out is not None and ref is not None
    assert torch.isfinite(out).all(), "non-finite values (NaN poison not overwritten?)"
    out, ref = out.double(), ref.double()
    den = ref.norm()
    if den == 0:
        return out.norm().item()
    return ((out - ref).norm() / den).item()


def _make(lead, cin, cout, in_s, out_s, dtype, s_given=True, device=DEVICE):
    x = torch.randn(*lead, cin, 16, device=device).to(dtype).requires_grad_()
    s = None
    if s_given and in_s:
        s = torch.randn(*lead, in_s, device=device).to(dtype).requires_grad_()
    w = dict(
        coeffs=torch.randn(cout, cin, 9, device=device),
        bias=torch.randn(cout, device=device),
        w_s2mv=torch.randn(cout, in_s, device=device) if in_s else None,
        w_mv2s=torch.randn(out_s, cin, device=device) if out_s else None,
        w_s2s=torch.randn(out_s, in_s, device=device) if out_s and in_s else None,
        b_s=torch.randn(out_s, device=device) if out_s else None,
    )
    w = {k: (None if v is None else v.requires_grad_()) for k, v in w.items()}
    return x, s, w


def _check(lead, cin, cout, in_s, out_s, dtype, impl="triton", x=None, s=None, w=None,
           upstream="random"):
    if x is None:
        x, s, w = _make(lead, cin, cout, in_s, out_s, dtype)
    y, so = K.equi_linear_mixed(x, s, **w, impl=impl)
    # float64 reference on upcast copies
    x64 = x.detach().double().requires_grad_()
    s64 = None if s is None else s.detach().double().requires_grad_()
    w64 = {k: (None if v is None else v.detach().double().requires_grad_()) for k, v in w.items()}
    yr, sor = L.equi_linear_mixed(x64, s64, **w64)
    assert y.shape == yr.shape and y.dtype == x.dtype
    assert (so is None) == (sor is None)
    tol = TOL[dtype]
    assert _rel(y, yr) < tol
    if so is not None:
        assert so.shape == sor.shape
        assert _rel(so, sor) < tol
    if y.numel() == 0:
        return
    # gradients of every input and weight, random upstream gradient
    ins = [x, s, *w.values()]
    ins64 = [x64, s64, *w64.values()]
    if upstream == "random":
        # upstream gradients rounded to the kernel dtype, so that the reference sees the same values
        gy = torch.randn_like(yr).to(dtype).double()
        gs = None if sor is None else torch.randn_like(sor).to(dtype).double()
        loss = (y * gy.to(y.dtype)).sum() + (0 if so is None else (so * gs.to(so.dtype)).sum())
        loss64 = (yr * gy).sum() + (0 if sor is None else (sor * gs).sum())
    else:  # plain sums: the upstream gradients arrive as stride-0 expanded tensors
        loss = y.sum() + (0 if so is None else so.sum())
        loss64 = yr.sum() + (0 if sor is None else sor.sum())
    used = [t for t in ins if t is not None]
    used64 = [t for t in ins64 if t is not None]
    g = torch.autograd.grad(loss, used, allow_unused=True)
    g64 = torch.autograd.grad(loss64, used64, allow_unused=True)
    for a, b in zip(g, g64):
        assert (a is None) == (b is None)
        if b is not None:
            assert a.shape == b.shape
            assert _rel(a, b) < tol


@pytest.mark.parametrize("impl", ["triton", "torch"])
@pytest.mark.parametrize("upstream", ["random", "sum"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", SHAPES_67, ids=str)
def test_equi_linear_mixed_matches_reference(shape, dtype, upstream, impl):
    """Outputs and every input's and weight's grad against float64, with random upstream
    gradients and with the stride-0 ones of a plain sum. The Triton backward reads the
    transposed copies [x | s]ᵀ and [gy | gso]ᵀ the forward and input-gradient GEMMs write."""
    _check(*shape, dtype, impl=impl, upstream=upstream)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_equi_linear_mixed_large(dtype):
    _check(*LARGE, dtype, impl="triton")


def test_s_given_but_unused_and_s_none():
    # s given without any s-weights: s is ignored (no grad); s None with w_s2mv: ignored too.
    x, s, w = _make((4,), 3, 5, 2, 0, torch.float32)
    w["w_s2mv"] = None
    _check((4,), 3, 5, 2, 0, torch.float32, x=x, s=s, w=w)
    x, _, w = _make((4,), 3, 5, 2, 3, torch.float32)
    _check((4,), 3, 5, 2, 3, torch.float32, x=x, s=None, w=w)


def test_no_bias_and_only_mv_grad_used():
    x, s, w = _make((3, 4), 5, 3, 3, 2, torch.float32)
    w["bias"] = None
    w["b_s"] = None
    _check((3, 4), 5, 3, 3, 2, torch.float32, x=x, s=s, w=w)
    # only y enters the loss: s_out's gradient is undefined (not materialised)
    y, so = K.equi_linear_mixed(x, s, **w)
    gy = torch.randn_like(y)
    g = torch.autograd.grad((y * gy).sum(), [x, s, w["coeffs"], w["w_s2mv"]])
    yr, _ = L.equi_linear_mixed(x.double(), s.double(), **{
        k: None if v is None else v.double() for k, v in w.items()})
    gr = torch.autograd.grad((yr * gy).sum(), [x, s, w["coeffs"], w["w_s2mv"]])
    for a, r in zip(g, gr):
        assert _rel(a, r) < 1e-5


def test_no_bias_and_one_output_used():
    # no biases; then only y or only s_out enters the loss (the other's gradient is None)
    impl = "triton"
    x, s, w = _make((3, 4), 5, 3, 3, 2, torch.float32)
    w["bias"] = w["b_s"] = None
    _check((3, 4), 5, 3, 3, 2, torch.float32, impl=impl, x=x, s=s, w=w)
    ins = [x, s, w["coeffs"], w["w_s2mv"], w["w_mv2s"], w["w_s2s"]]
    w64 = {k: None if v is None else v.double() for k, v in w.items()}
    for pick in (0, 1):
        out = K.equi_linear_mixed(x, s, **w, impl=impl)[pick]
        ref = L.equi_linear_mixed(x.double(), s.double(), **w64)[pick]
        g = torch.randn_like(ref)
        got = torch.autograd.grad((out * g).sum(), ins, allow_unused=True)
        exp = torch.autograd.grad((ref * g).sum(), ins, allow_unused=True)
        for a, r in zip(got, exp):
            if r is None or not r.abs().sum():
                assert a is None or not a.abs().sum()
            else:
                assert _rel(a, r) < 1e-5


def test_non_contiguous_inputs_and_weights():
    # x with a row stride twice its row length, s strided in its last dim, transposed weights
    xb = torch.randn(10, 3, 16, device=DEVICE)
    sb = torch.randn(5, 8, device=DEVICE)
    _, _, w = _make((5,), 3, 4, 4, 2, torch.float32)
    w = {k: v.detach() for k, v in w.items()}
    w["coeffs"] = w["coeffs"].transpose(0, 1).contiguous().transpose(0, 1).requires_grad_()
    w["w_s2mv"] = w["w_s2mv"].T.contiguous().T.requires_grad_()
    for k in ("bias", "w_mv2s", "w_s2s", "b_s"):
        w[k].requires_grad_()
    assert not w["coeffs"].is_contiguous() and not w["w_s2mv"].is_contiguous()
    x = xb.clone().requires_grad_()
    s = sb.clone().requires_grad_()
    _check((5,), 3, 4, 4, 2, torch.float32, impl="triton", x=x[::2], s=s[:, ::2], w=w)


def test_non_contiguous_inputs():
    # x with a row stride twice its row length (reshape stays a view), s strided in its last dim,
    # and a transposed x (reshape copies).
    xb = torch.randn(10, 3, 16, device=DEVICE)
    xs = xb[::2]
    assert not xs.is_contiguous()
    sb = torch.randn(5, 8, device=DEVICE)
    ss = sb[:, ::2]
    assert not ss.is_contiguous()
    _, _, w = _make((5,), 3, 4, 4, 2, torch.float32)
    xs_leaf = xb.clone().requires_grad_()
    sb_leaf = sb.clone().requires_grad_()
    y, so = K.equi_linear_mixed(xs_leaf[::2], sb_leaf[:, ::2], **w)
    yr, sor = L.equi_linear_mixed(xs_leaf[::2].double(), sb_leaf[:, ::2].double(),
                                  **{k: v.double() for k, v in w.items()})
    assert _rel(y, yr) < 1e-5 and _rel(so, sor) < 1e-5
    assert K.equi_linear_mixed(xs, ss, **w)[0].shape == y.shape
    gy, gs = torch.randn_like(y), torch.randn_like(so)
    gx, gss = torch.autograd.grad((y * gy).sum() + (so * gs).sum(), [xs_leaf, sb_leaf])
    gxr, gsr = torch.autograd.grad((yr * gy).sum() + (sor * gs).sum(), [xs_leaf, sb_leaf])
    assert _rel(gx, gxr) < 1e-5 and _rel(gss, gsr) < 1e-5
    # transposed multivector input
    xt = torch.randn(3, 6, 16, device=DEVICE).transpose(0, 1).requires_grad_()
    _check((6,), 3, 4, 0, 0, torch.float32, x=xt, s=None,
           w={k: v for k, v in _make((6,), 3, 4, 0, 0, torch.float32)[2].items()})


def test_equi_linear_plain_matches_functional():
    x = torch.randn(4, 5, 6, 16, requires_grad=True, device=DEVICE)
    c = torch.randn(7, 6, 9, requires_grad=True, device=DEVICE)
    b = torch.randn(7, requires_grad=True, device=DEVICE)
    y = K.equi_linear(x, c, b)
    yr = F.equi_linear(x.double(), c.double(), b.double())
    assert _rel(y, yr) < 1e-5
    gy = torch.randn_like(yr)
    g = torch.autograd.grad((y * gy).sum(), [x, c, b])
    gr = torch.autograd.grad((yr * gy).sum(), [x, c, b])
    for a, r in zip(g, gr):
        assert _rel(a, r) < 1e-5


def test_through_ops_backend_triton():
    x, s, w = _make((2, 3), 4, 5, 3, 2, torch.float32)
    with hpga_fast.backend("triton"):
        y, so = hpga_fast.ops.equi_linear_mixed(x, s, **w)
        y1 = hpga_fast.ops.equi_linear(x, w["coeffs"], w["bias"])
    yr, sor = L.equi_linear_mixed(x.double(), s.double(),
                                  **{k: v.double() for k, v in w.items()})
    assert _rel(y, yr) < 1e-5 and _rel(so, sor) < 1e-5
    assert _rel(y1, F.equi_linear(x.double(), w["coeffs"].double(), w["bias"].double())) < 1e-5


def test_fold_cache_reuse_and_refold_after_step():
    x, s, w = _make((3,), 4, 5, 3, 2, torch.float32)
    params = [v for v in w.values() if v is not None]
    opt = torch.optim.SGD(params, lr=0.1)
    fold = _fold.cached_fold_equi_linear_weight
    # outside a scope every call folds: the reference for the cached fold's gradients
    y1, s1 = K.equi_linear_mixed(x, s, **w)
    y2, s2 = K.equi_linear_mixed(2 * x, s, **w)
    (y1.sum() + y2.square().sum() + s1.sum() + s2.sum()).backward()
    g_uncached = w["coeffs"].grad.clone()
    for p in params:
        p.grad = None
    scope = _fold.fold_cache()
    scope.__enter__()
    a = fold(w["coeffs"], None, w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    b = fold(w["coeffs"], None, w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    assert a.weight is b.weight  # reused inside a scope
    # two forward calls sharing the folded W, one backward: grads are the sum
    y1, s1 = K.equi_linear_mixed(x, s, **w)
    y2, s2 = K.equi_linear_mixed(2 * x, s, **w)
    (y1.sum() + y2.square().sum() + s1.sum() + s2.sum()).backward()
    assert torch.allclose(w["coeffs"].grad, g_uncached, rtol=1e-5, atol=1e-5)
    # backward twice through the same cached fold (gradient accumulation, no step between)
    for p in params:
        p.grad = None
    for _ in range(2):
        y, so = K.equi_linear_mixed(x, s, **w)
        (y.sum() + so.sum()).backward()
    # an optimizer step bumps _version: the next call refolds and matches the reference
    opt.step()
    c = fold(w["coeffs"], None, w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    assert c.weight is not a.weight
    y, so = K.equi_linear_mixed(x, s, **w)
    yr, sor = L.equi_linear_mixed(x.double(), s.double(),
                                  **{k: v.double() for k, v in w.items()})
    assert _rel(y, yr) < 1e-5 and _rel(so, sor) < 1e-5
    scope.__exit__(None, None, None)
    assert not _fold._cache  # leaving the outermost scope drops every entry


@pytest.mark.parametrize("opt_kw", [{"fused": True}, {"foreach": True}, {}], ids=str)
def test_weights_updated_without_version_bump_are_seen(opt_kw):
    # Fused AdamW (the trainer's CUDA default) writes parameters without bumping _version. A
    # global version-keyed cache served the initial folded weights to every later step; outside
    # a fold_cache scope each call must fold the current weights.
    x, s, w = _make((3,), 4, 5, 3, 2, torch.float32)
    params = [v for v in w.values() if v is not None]
    opt = torch.optim.AdamW(params, lr=0.1, **opt_kw)
    for _ in range(3):
        for p in params:
            p.grad = None
        y, so = K.equi_linear_mixed(x, s, **w)
        (y.square().sum() + so.square().sum()).backward()
        opt.step()
        y, so = K.equi_linear_mixed(x, s, **w)
        yr, sor = L.equi_linear_mixed(x.double(), s.double(),
                                      **{k: v.double() for k, v in w.items()})
        assert _rel(y, yr) < 1e-5 and _rel(so, sor) < 1e-5
    # the same holds for the geometric bilinear layer, which folds its projections too
    kb = importlib.import_module("hpga_kernels.geometric_bilinear")
    xb, ref = torch.randn(5, 4, 16, device=DEVICE), torch.randn(5, 16, device=DEVICE)
    coeffs = torch.nn.Parameter(torch.randn(8, 4, 9, device=DEVICE))
    opt = torch.optim.AdamW([coeffs], lr=0.5, **opt_kw)
    first = kb.geometric_bilinear(xb, None, coeffs, ref)
    first.square().sum().backward()
    opt.step()
    again = kb.geometric_bilinear(xb, None, coeffs, ref)
    want = L.geometric_bilinear(xb.double(), None, coeffs.double(), ref.double())
    assert _rel(again, want) < 1e-5
    assert _rel(again, first) > 1e-3


def test_fold_cache_no_grad_then_grad():
    # a fold made under no_grad must not be reused where autograd history is needed
    x, s, w = _make((3,), 4, 5, 0, 0, torch.float32)
    with torch.no_grad():
        K.equi_linear_mixed(x, s, **w)
    y, _ = K.equi_linear_mixed(x, s, **w)
    y.sum().backward()
    assert w["coeffs"].grad is not None and w["coeffs"].grad.abs().sum() > 0


def test_fold_new_tensor_same_address_not_stale():
    # fresh weights each call (possibly reusing freed memory) must never hit a stale entry
    x = torch.randn(3, 4, 16, device=DEVICE)
    for _ in range(3):
        c = torch.randn(5, 4, 9, device=DEVICE)
        y = K.equi_linear(x, c)
        assert _rel(y, F.equi_linear(x.double(), c.double())) < 1e-5


def test_precision_argument_and_errors():
    x, s, w = _make((3,), 2, 2, 0, 0, torch.float32)
    y, _ = K.equi_linear_mixed(x, s, **w, precision="tf32")
    assert torch.isfinite(y).all()
    with pytest.raises(ValueError):
        K.equi_linear_mixed(x, s, **w, precision="fp8")
    with pytest.raises(ValueError):
        K.equi_linear_mixed(x, s, **w, impl="cuda")
    with pytest.raises(ValueError):
        K.equi_linear(torch.randn(3, 5, 16), w["coeffs"])


@pytest.mark.parametrize("dims", [(3, 5, 4, 6), (7, 2, 0, 0), (2, 3, 0, 5), (4, 1, 3, 0)], ids=str)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_triton_fold_matches_torch_fold(dims, dtype, monkeypatch):
    cin, cout, in_s, out_s = dims
    _, _, w = _make((1,), cin, cout, in_s, out_s, torch.float32)
    args = (w["coeffs"], w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    fd = _fold.fold_dims(*args)
    monkeypatch.setattr(_fold, "FOLD_IMPL", "torch")
    ref = _fold._fold_dense(*args, fd, torch.float64)
    got = _fold._fold_triton(*args, fd, dtype)
    assert got.shape == (fd.k, fd.n) and got.dtype == dtype
    # (the interpreter rounds fp32 -> bf16 toward zero; a GPU rounds to nearest)
    assert _rel(got, ref) < TOL[dtype]


@pytest.mark.parametrize("dims", [(3, 5, 4, 6), (7, 2, 0, 0), (2, 3, 0, 5), (4, 1, 3, 0)], ids=str)
@pytest.mark.parametrize("impl", ["torch", "triton"])
def test_fold_with_transpose(dims, impl, monkeypatch):
    """``with_t``: the same launch also writes Wᵀ stored (N, K), equal to W element by element."""
    cin, cout, in_s, out_s = dims
    monkeypatch.setattr(_fold, "FOLD_IMPL", impl)
    _, _, w = _make((1,), cin, cout, in_s, out_s, torch.float32)
    args = (w["coeffs"], w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    fd = _fold.fold_dims(*args)
    ref = _fold._fold_dense(*args, fd, torch.float32)
    got, got_t = _fold._fold_dense(*args, fd, torch.float32, with_t=True)
    assert got_t.shape == (fd.n, fd.k) and got_t.is_contiguous()
    assert torch.equal(got, ref) and torch.equal(got_t, ref.T)
    folded = _fold.cached_fold_equi_linear_weight(
        w["coeffs"], None, *args[1:], differentiable=False, with_t=True
    )
    assert torch.equal(folded.weight_t, ref.T)
    with pytest.raises(ValueError, match="differentiable=False"):
        _fold.cached_fold_equi_linear_weight(*args[:1], with_t=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_cached_fold_pair_reused(shape, dtype):
    """Inside a fold-cache scope the forward GEMM's cached Wᵀ copy and the backward's W are
    reused by a second call: every output and grad against the float64 reference, twice."""
    with _fold.fold_cache():
        x, s, w = _make(*shape[:5], dtype)
        _check(*shape, dtype, impl="triton", x=x, s=s, w=w)
        _check(*shape, dtype, impl="triton", x=x, s=s, w=w)


@pytest.mark.parametrize("case", ["no_input_grad", "s_out_unused", "s_not_given"])
def test_wgrad_kmajor_partial_paths(case):
    """The k-major weight gradient where some operand is absent: no input gradient wanted (no
    transposed upstream copy: the wgrad reads gy row-major), an unused scalar output (gso
    None), no scalar input given."""
    torch.manual_seed(3)
    lead, cin, cout, in_s, out_s = (3, 7), 5, 4, 3, 6
    x, s, w = _make(lead, cin, cout, in_s, out_s, torch.float32, s_given=case != "s_not_given")
    if case == "no_input_grad":
        x.requires_grad_(False)
        if s is not None:
            s.requires_grad_(False)
    y, so = K.equi_linear_mixed(x, s, **w, impl="triton")
    x64 = x.detach().double()
    s64 = None if s is None else s.detach().double()
    w64 = {k: (None if v is None else v.detach().double().requires_grad_()) for k, v in w.items()}
    yr, sor = L.equi_linear_mixed(x64, s64, **w64)
    gy = torch.randn_like(yr)
    loss = (y * gy.float()).sum()
    loss64 = (yr * gy).sum()
    if case != "s_out_unused":
        gs = torch.randn_like(sor)
        loss = loss + (so * gs.float()).sum()
        loss64 = loss64 + (sor * gs).sum()
    names = [k for k, v in w.items() if v is not None]
    g = torch.autograd.grad(loss, [w[k] for k in names], allow_unused=True)
    g64 = torch.autograd.grad(loss64, [w64[k] for k in names], allow_unused=True)
    for k, a, b in zip(names, g, g64):
        if b is None:
            assert a is None or a.abs().max() == 0, k
        else:
            assert a is not None and a.shape == b.shape, k
            assert _rel(a, b) < TOL[torch.float32], k


# 131 splits: more than one tile of splits per program (the last one partial)
@pytest.mark.parametrize("splits", [1, 3, 131])
@pytest.mark.parametrize("dims", [(3, 5, 4, 6), (7, 2, 0, 0), (2, 3, 0, 5)], ids=str)
def test_unfold_partials_matches_adjoint(dims, splits):
    cin, cout, in_s, out_s = dims
    _, _, w = _make((1,), cin, cout, in_s, out_s, torch.float32)
    fd = _fold.fold_dims(w["coeffs"], w["w_s2mv"], w["w_mv2s"], w["w_s2s"])
    part = torch.randn(splits, fd.k + 1, fd.n, device=DEVICE)
    got = _fold.unfold_partials(part, fd)
    tot = part.double().sum(0)
    ref = _fold.unfold_equi_linear_grad(tot[: fd.k], fd)
    cs = tot[fd.k]
    ref = (*ref, cs[0 : 16 * fd.out_mv : 16], cs[16 * fd.out_mv :])
    for a, r in zip(got, ref):
        if r is None:
            assert a.numel() == 0
        else:
            assert a.shape == r.shape and _rel(a, r) < 1e-6


def test_mixed_with_triton_fold(monkeypatch):
    monkeypatch.setattr(_fold, "FOLD_IMPL", "triton")
    _check((3, 5), 3, 7, 5, 3, torch.float32)
    _check((2, 3), 4, 3, 0, 2, torch.bfloat16)
    monkeypatch.setattr(_fold, "FOLD_IMPL", "cuda")
    with pytest.raises(ValueError, match="'cuda'"):
        _check((3, 5), 3, 7, 5, 3, torch.float32)


def test_triton_cache_holds_no_graph():
    x, s, w = _make((3,), 4, 5, 3, 2, torch.float32)
    K.equi_linear_mixed(x, s, **w)
    f = _fold.cached_fold_equi_linear_weight(
        w["coeffs"], None, w["w_s2mv"], w["w_mv2s"], w["w_s2s"], differentiable=False)
    assert f.weight.grad_fn is None and not f.weight.requires_grad


def test_ops_frozen_weights_scopes_the_fold_cache():
    # The fold cache lives only inside ops.frozen_weights() (the samplers' denoising loops);
    # outside it nothing is kept between calls, and an inner scope's exit keeps the outer's.
    from hpga_fast import ops

    x, c = torch.randn(3, 4, 16, device=DEVICE), torch.randn(5, 4, 9, device=DEVICE)
    _fold.clear_fold_cache()
    with hpga_fast.backend("triton"):
        ops.equi_linear(x, c)
        assert not _fold._cache
        with ops.frozen_weights():
            ops.equi_linear(x, c)
            with ops.frozen_weights():
                ops.equi_linear(x, c)
            assert len(_fold._cache) == 1
        assert not _fold._cache


# ---------------------------------------------------------------------------------------------
# residual (skip connection) added in the GEMM epilogue
# ---------------------------------------------------------------------------------------------
RESIDUAL_SHAPES = [
    ((0,), 3, 5, 2, 2),  # empty batch
    ((7,), 13, 11, 0, 0),  # primes, no scalars
    ((3, 5), 3, 7, 5, 3),
    ((2, 3), 2, 3, 4, 0),  # scalars in, none out
]
if CUDA:
    RESIDUAL_SHAPES += [((256, 16), 32, 16, 64, 32), ((1031,), 67, 61, 13, 11)]


@pytest.mark.parametrize("strided", [False, True], ids=["contig", "strided"])
@pytest.mark.parametrize("impl", ["triton", "torch"])
@pytest.mark.parametrize("shape", RESIDUAL_SHAPES, ids=[str(s) for s in RESIDUAL_SHAPES])
def test_residual(shape, impl, strided, dtype=torch.float32):
    """y = equi_linear_mixed(...) + residual: outputs and the grads of every input, weight and
    residual against float64 (the residual's grad is the upstream one)."""
    lead, cin, cout, in_s, out_s = shape
    torch.manual_seed(hash((shape, impl, strided)) % 2**31)
    x, s, w = _make(lead, cin, cout, in_s, out_s, dtype)
    if strided:  # a channel slice of a wider tensor / every other scalar
        r = torch.randn(*lead, cout + 2, 16, device=DEVICE)[..., 1 : cout + 1, :]
        rs = torch.randn(*lead, 2 * out_s, device=DEVICE)[..., ::2] if out_s else None
    else:
        r = torch.randn(*lead, cout, 16, device=DEVICE)
        rs = torch.randn(*lead, out_s, device=DEVICE) if out_s else None
    r = r.to(dtype)
    rs = None if rs is None else rs.to(dtype)
    r = r.detach().requires_grad_()
    rs = None if rs is None else rs.detach().requires_grad_()
    y, so = K.equi_linear_mixed(x, s, **w, residual=(r, rs), impl=impl)
    ins = [t for t in (x, s, *w.values(), r, rs) if t is not None]
    ins64 = [t.detach().double().requires_grad_() for t in ins]
    it = iter(ins64)
    x64 = next(it)
    s64 = next(it) if s is not None else None
    w64 = {k: (None if v is None else next(it)) for k, v in w.items()}
    r64 = next(it)
    rs64 = next(it) if rs is not None else None
    yr, sor = L.equi_linear_mixed(x64, s64, **w64, residual=(r64, rs64))
    y0, so0 = L.equi_linear_mixed(x64, s64, **w64)  # the reference adds exactly the residual
    assert torch.equal(yr, y0 + r64) and (sor is None or torch.equal(sor, so0 + rs64))
    assert y.dtype == dtype and _rel(y, yr) < TOL[dtype]
    assert (so is None) == (sor is None)
    if so is not None:
        assert _rel(so, sor) < TOL[dtype]
    if y.numel() == 0:
        return
    gy = torch.randn_like(yr).to(dtype).double()
    gs = None if sor is None else torch.randn_like(sor).to(dtype).double()
    loss = (y * gy.to(dtype)).sum() + (0 if so is None else (so * gs.to(dtype)).sum())
    loss64 = (yr * gy).sum() + (0 if sor is None else (sor * gs).sum())
    grads, grads64 = torch.autograd.grad(loss, ins), torch.autograd.grad(loss64, ins64)
    for i, (a, b) in enumerate(zip(grads, grads64)):
        assert a.shape == b.shape and _rel(a, b) < TOL[dtype], f"grad of input {i}"


@pytest.mark.parametrize("shape", RESIDUAL_SHAPES[1:3], ids=[str(s) for s in RESIDUAL_SHAPES[1:3]])
def test_residual_bf16(shape):
    test_residual(shape, "triton", strided=True, dtype=torch.bfloat16)


def test_residual_errors():
    x, s, w = _make((2,), 3, 5, 2, 2, torch.float32)
    r = torch.randn(2, 5, 16, device=DEVICE)
    with pytest.raises(ValueError, match="residual scalars"):
        K.equi_linear_mixed(x, s, **w, residual=(r, None))
    with pytest.raises(ValueError, match="residual scalars"):
        L.equi_linear_mixed(x, s, **w, residual=(r, None))
    with pytest.raises(ValueError, match=r"residual must have shape \(2, 5, 16\)"):
        K.equi_linear_mixed(x, s, **w, residual=(r[:, :4], torch.randn(2, 2, device=DEVICE)))
    with pytest.raises(ValueError, match="pair"):
        K.equi_linear_mixed(x, s, **w, residual=r)


# ---------------------------------------------------------------------------------------------
# HPGA_AUTOTUNE=0: one config per launch from a shape rule instead of the autotuner
# ---------------------------------------------------------------------------------------------
def _cdiv(a, b):
    return -(-a // b)


def _grid_mm(m, n):
    return lambda c: _cdiv(m, c.kwargs["BLOCK_M"]) * _cdiv(n, c.kwargs["BLOCK_N"])


def test_rule_config_fills_the_gpu_with_the_largest_tile():
    cfgs = K._MM_CONFIGS
    tiles = [(x.kwargs["BLOCK_M"], x.kwargs["BLOCK_N"]) for x in cfgs]
    # hPGA-DP: 4096 rows x 288 columns on 132 SMs. 128x128 gives 96 programs; the largest tile
    # with at least 2 programs per SM is 64x64 (320 programs), the first such config listed.
    c = K.rule_config(cfgs, _grid_mm(4096, 288), K._mm_tile, 132)
    assert c is cfgs[tiles.index((64, 64))]
    # big GEMM: the largest tile of the list
    c = K.rule_config(cfgs, _grid_mm(65536, 1056), K._mm_tile, 132)
    assert K._mm_tile(c) == max(K._mm_tile(x) for x in cfgs)
    # tiny GEMM: nothing fills the GPU, so the most programs (the smallest tile)
    c = K.rule_config(cfgs, _grid_mm(40, 16), K._mm_tile, 132)
    assert K._mm_tile(c) == min(K._mm_tile(x) for x in cfgs)


@pytest.mark.parametrize("shape", [((3, 5), 3, 7, 5, 3), ((70,), 16, 16, 32, 32)], ids=str)
def test_rule_config_launches(shape, monkeypatch):
    """The HPGA_AUTOTUNE=0 path (raw kernels launched with the rule's config, outside the
    interpreter's one small config) gives the same outputs and grads as float64."""
    monkeypatch.setattr(K, "AUTOTUNE", False)
    monkeypatch.setattr(K, "INTERPRET", False)  # fp32 on the CPU: precision stays "ieee"
    picked = []  # one lookup per launch that takes the rule's config

    class _Seen(dict):
        def get(self, key, default=None):
            picked.append(key)
            return super().get(key, default)

    monkeypatch.setattr(K, "_RULE_CACHE", _Seen())
    _check(*shape, torch.float32)
    assert len(picked) >= 3  # forward, grad-input and weight-grad launches
