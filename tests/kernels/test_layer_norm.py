"""Equivalence suite for hpga_kernels.equi_layer_norm against the float64 torch reference."""

from __future__ import annotations

import importlib

import pytest
import torch

import hpga_fast
from hpga_fast.pga import layers as L

K = importlib.import_module("hpga_kernels.layer_norm")
_common = importlib.import_module("hpga_kernels._common")

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}

# (leading dims, C, S, scale of x): small scales put rows under the eps clamp
CPU_SHAPES = [
    ((1,), 1, 0, 1.0),  # one token, one channel
    ((0,), 3, 2, 1.0),  # empty batch
    ((2, 0, 3), 3, 0, 1.0),
    ((7,), 13, 0, 1.0),  # prime channels
    ((3, 5), 3, 4, 1.0),
    ((5,), 17, 7, 1.0),
    ((2, 3), 2, 1, 1.0),  # S = 1: layer norm of a single value is 0
    ((4, 3), 5, 3, 0.02),  # clamp active
    ((67,), 3, 33, 1.0),  # rows cross program blocks
]
GPU_SHAPES = CPU_SHAPES + [((256, 16), 16, 32, 1.0), ((256, 16), 32, 32, 1.0)]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
LARGE = ((4096, 16), 64, 32, 1.0) if CUDA else ((3, 70), 16, 32, 1.0)


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


def _rel(out, ref):
    assert torch.isfinite(out).all(), "non-finite values (NaN poison not overwritten?)"
    out, ref = out.double(), ref.double()
    den = ref.norm()
    return out.norm().item() if den == 0 else ((out - ref).norm() / den).item()


def _check(x, s, dtype, eps=None, upstream="random", use_s_out=True):
    kw = {} if eps is None else {"eps": eps}
    y, so = K.equi_layer_norm(x, s, **kw)
    x64 = x.detach().double().requires_grad_()
    s64 = None if s is None else s.detach().double().requires_grad_()
    yr, sr = L.equi_layer_norm(x64, s64, **kw)
    tol = TOL[dtype]
    assert y.shape == yr.shape and y.dtype == x.dtype
    assert _rel(y, yr) < tol
    assert (so is None) == (sr is None)
    if so is not None:
        assert so.shape == sr.shape and _rel(so, sr) < tol
    if y.numel() == 0:
        return
    if upstream == "random":
        gy = torch.randn_like(yr).to(dtype).double()
        loss, loss64 = (y * gy.to(dtype)).sum(), (yr * gy).sum()
        if so is not None and use_s_out:
            gs = torch.randn_like(sr).to(dtype).double()
            loss, loss64 = loss + (so * gs.to(dtype)).sum(), loss64 + (sr * gs).sum()
    else:  # stride-0 upstream gradient for x (a plain sum of a normalised s has zero gradient)
        loss, loss64 = y.sum(), yr.sum()
        if so is not None and use_s_out:
            gs = torch.randn_like(sr).to(dtype).double()
            loss, loss64 = loss + (so * gs.to(dtype)).sum(), loss64 + (sr * gs).sum()
    _assert_grads_match(loss, loss64, (x, s), (x64, s64), tol)


def _assert_grads_match(loss, loss64, ins, ins64, tol):
    """Grads of every given input (None entries skipped) against the float64 reference's."""
    ins = [t for t in ins if t is not None]
    ins64 = [t for t in ins64 if t is not None]
    got = torch.autograd.grad(loss, ins, allow_unused=True)
    want = torch.autograd.grad(loss64, ins64, allow_unused=True)
    for a, b in zip(got, want):
        assert (a is None) == (b is None)
        if b is not None:
            assert a.shape == b.shape and _rel(a, b) < tol


def _make(lead, c, s_ch, scale, dtype):
    x = (torch.randn(*lead, c, 16, device=DEVICE) * scale).to(dtype).requires_grad_()
    s = None
    if s_ch:
        s = (torch.randn(*lead, s_ch, device=DEVICE) * 3 + 1).to(dtype).requires_grad_()
    return x, s


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_equi_layer_norm_matches_reference(shape, dtype):
    *geom, scale = shape
    x, s = _make(*geom, scale, dtype)
    _check(x, s, dtype)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_equi_layer_norm_large(dtype):
    *geom, scale = LARGE
    x, s = _make(*geom, scale, dtype)
    _check(x, s, dtype)


def test_mixed_clamped_rows_and_custom_eps():
    x = torch.randn(6, 4, 16, device=DEVICE)
    x[::2] *= 0.01  # every other item under the clamp
    x.requires_grad_()
    _check(x, None, torch.float32)
    _check(torch.randn(5, 3, 16, device=DEVICE, requires_grad=True), None, torch.float32, eps=0.7)


def test_non_contiguous_and_stride0_upstream():
    xb = torch.randn(3, 10, 4, 16, device=DEVICE, requires_grad=True)
    sb = torch.randn(3, 10, 12, device=DEVICE, requires_grad=True)
    x, s = xb[:, ::2], sb[:, ::2, ::3]  # strided rows; strided scalar columns
    assert not x.is_contiguous() and not s.is_contiguous()
    _check(x, s, torch.float32)
    _check(xb.transpose(0, 1), sb.transpose(0, 1), torch.float32, upstream="sum")


def test_only_mv_output_used():
    x, s = _make((4,), 3, 5, 1.0, torch.float32)
    _check(x, s, torch.float32, use_s_out=False)


def test_through_ops_backend_triton():
    x, s = _make((2, 3), 4, 5, 1.0, torch.float32)
    with hpga_fast.backend("triton"):
        y, so = hpga_fast.ops.equi_layer_norm(x, s)
    yr, sr = L.equi_layer_norm(x.double(), s.double())
    assert _rel(y, yr) < 1e-5 and _rel(so, sr) < 1e-5


def test_errors():
    with pytest.raises(ValueError):
        K.equi_layer_norm(torch.randn(3, 4, 15))
    with pytest.raises(ValueError):
        K.equi_layer_norm(torch.randn(3, 4, 16), torch.randn(2, 5))


# ---------------------------------------------------------------------------------------------
# with_skip: the inputs come back as the skip branch; its gradient is added inside the kernel
# ---------------------------------------------------------------------------------------------
def _skip_outputs(shape, dtype, **kw):
    """x, s (and float64 copies) of a SHAPES case through the kernel's and the reference's
    norm-with-skip; the outputs compared (a reference over no items must be NaN in both)."""
    lead, c, ns, scale = shape
    x = (scale * torch.randn(*lead, c, 16, device=DEVICE)).to(dtype).requires_grad_()
    s = torch.randn(*lead, ns, device=DEVICE).to(dtype).requires_grad_() if ns else None
    outs = K.equi_layer_norm_with_skip(x, s, **kw)
    x64 = x.detach().double().requires_grad_()
    s64 = None if s is None else s.detach().double().requires_grad_()
    refs = L.equi_layer_norm_with_skip(x64, s64, **kw)
    for i, (o, r) in enumerate(zip(outs, refs)):
        assert (o is None) == (r is None)
        if i == 4 and lead[-1] == 0:  # no items: the mean of nothing
            assert o.isnan().all() and r.isnan().all()
        elif r is not None:
            assert o.shape == r.shape and o.dtype == dtype and _rel(o, r) < TOL[dtype]
    return x, s, x64, s64, outs, refs


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("branches", ["both", "skip_only", "norm_only"])
@pytest.mark.parametrize("shape", SHAPES, ids=[str(s) for s in SHAPES])
def test_with_skip(shape, branches, dtype):
    x, s, x64, s64, outs, refs = _skip_outputs(shape, dtype)
    assert refs[2] is x64 and refs[3] is s64
    if x.numel() == 0:
        return
    # random upstream gradients on the branches in use (a transposed one on the skip branch)
    use = {"both": (1, 1), "skip_only": (0, 1), "norm_only": (1, 0)}[branches]
    loss = loss64 = 0
    for i, (o, r) in enumerate(zip(outs, refs)):
        if r is None or not use[i // 2]:
            continue
        g = torch.randn(*reversed(r.shape), dtype=torch.float64, device=DEVICE).permute(
            *reversed(range(r.ndim))
        )  # fmt: skip
        g = g.to(dtype).double()  # the reference sees the rounded upstream gradient
        loss, loss64 = loss + (o * g.to(dtype)).sum(), loss64 + (r * g).sum()
    _assert_grads_match(loss, loss64, (x, s), (x64, s64), TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("branches", ["all", "ref_only", "no_ref"])
@pytest.mark.parametrize("shape", SHAPES, ids=[str(s) for s in SHAPES])
def test_with_skip_and_reference(shape, branches, dtype):
    """reference=True: the mean over items and channels comes back as a fifth output, and its
    gradient is added inside the norm's backward kernel (with or without the other branches)."""
    lead = shape[0]
    x, s, x64, s64, outs, refs = _skip_outputs(shape, dtype, reference=True)
    assert len(outs) == len(refs) == 5
    assert outs[4].shape == refs[4].shape == (*lead[:-1], 1, 16)
    if x.numel() == 0:
        return
    use = {"all": (1, 1, 1), "ref_only": (0, 0, 1), "no_ref": (1, 1, 0)}[branches]
    loss = loss64 = 0
    for i, (o, r) in enumerate(zip(outs, refs)):
        if r is None or not use[min(i // 2, 2)]:
            continue
        g = torch.randn(r.shape, dtype=torch.float64, device=DEVICE).to(dtype).double()
        loss, loss64 = loss + (o * g.to(dtype)).sum(), loss64 + (r * g).sum()
    _assert_grads_match(loss, loss64, (x, s), (x64, s64), TOL[dtype])


def test_reference_needs_items_dim():
    with pytest.raises(ValueError, match=r"\(5, 16\)"):
        K.equi_layer_norm_with_skip(torch.randn(5, 16, device=DEVICE), reference=True)
    with pytest.raises(ValueError, match=r"\(5, 16\)"):
        L.equi_layer_norm_with_skip(torch.randn(5, 16, device=DEVICE), reference=True)


def test_with_skip_through_block_matches_reference():
    """A P-GATr block on the per-op triton kernels (skips through the norm and the output
    projections) against the float64 reference: output and every parameter's and input's grad.
    (The fused block kernels, which take this shape by default, have tests/kernels/
    test_pgatr_block.py.)"""
    from hpga_fast.nn.layers import PGATrBlock

    torch.manual_seed(3)
    blk = PGATrBlock(5, 7, num_heads=2).to(DEVICE)
    blk64 = PGATrBlock(5, 7, num_heads=2).to(DEVICE).double()
    blk64.load_state_dict(blk.state_dict())
    mv = torch.randn(3, 4, 5, 16, device=DEVICE, requires_grad=True)
    s = torch.randn(3, 4, 7, device=DEVICE, requires_grad=True)
    mv64 = mv.detach().double().requires_grad_()
    s64 = s.detach().double().requires_grad_()
    with hpga_fast.backend("triton"), hpga_fast.ops.fused_blocks(False):
        out = blk(mv, s)
    with hpga_fast.backend("reference"):
        ref = blk64(mv64, s64)
    g = [torch.randn_like(r) for r in ref]
    loss = sum((o * gi.float()).sum() for o, gi in zip(out, g))
    loss64 = sum((r * gi).sum() for r, gi in zip(ref, g))
    for o, r in zip(out, ref):
        assert _rel(o, r) < 1e-5
    p32 = [mv, s, *blk.parameters()]
    p64 = [mv64, s64, *blk64.parameters()]
    grads, grads64 = torch.autograd.grad(loss, p32), torch.autograd.grad(loss64, p64)
    assert len(grads) == 2 + len(list(blk.parameters())) > 10
    for i, (a, b) in enumerate(zip(grads, grads64)):
        assert _rel(a, b) < 1e-5, f"grad {i}"
