"""Equivalence suite for hpga_kernels.gated_gelu against the float64 torch reference."""

from __future__ import annotations

import importlib

import pytest
import torch

import hpga_fast
from hpga_fast.pga import layers as L

K = importlib.import_module("hpga_kernels.gated_gelu")
_common = importlib.import_module("hpga_kernels._common")

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}

# (leading dims, C, S)
CPU_SHAPES = [
    ((1,), 1, 0),  # one token, one channel
    ((1,), 1, 1),
    ((0,), 3, 2),  # empty batch
    ((2, 0, 3), 3, 0),
    ((7,), 13, 0),  # prime channels
    ((3, 5), 3, 4),
    ((300,), 5, 7),  # several program blocks for x and for s
    ((5,), 17, 211),
]
GPU_SHAPES = CPU_SHAPES + [((256, 16), 16, 32), ((256, 16), 32, 32)]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
LARGE = ((4096, 16), 64, 32) if CUDA else ((3, 70), 16, 32)


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


def _rel(out, ref):
    assert torch.isfinite(out).all(), "non-finite values (NaN poison not overwritten?)"
    out, ref = out.double(), ref.double()
    # Absolute floor: fp32 GELU (torch's too) loses its relative accuracy deep in the negative tail
    # (1 + erf(x) cancels), which only matters when a tensor holds a handful of tail values.
    den = max(ref.norm().item(), 1e-2 * ref.numel() ** 0.5)
    return 0.0 if den == 0 else ((out - ref).norm() / den).item()


def _make(lead, c, s_ch, dtype):
    # scale 2: gates and GELU cover their saturated and their linear ranges
    x = (2 * torch.randn(*lead, c, 16, device=DEVICE)).to(dtype).requires_grad_()
    s = (2 * torch.randn(*lead, s_ch, device=DEVICE)).to(dtype).requires_grad_() if s_ch else None
    return x, s


def _check(x, s, dtype, upstream="random", use_s_out=True):
    y, so = K.gated_gelu(x, s)
    x64 = x.detach().double().requires_grad_()
    s64 = None if s is None else s.detach().double().requires_grad_()
    yr, sr = L.gated_gelu(x64, s64)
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
    else:
        loss, loss64 = y.sum(), yr.sum()
        if so is not None and use_s_out:
            loss, loss64 = loss + so.sum(), loss64 + sr.sum()
    ins = [t for t in (x, s) if t is not None]
    ins64 = [t for t in (x64, s64) if t is not None]
    g = torch.autograd.grad(loss, ins, allow_unused=True)
    g64 = torch.autograd.grad(loss64, ins64, allow_unused=True)
    for a, b in zip(g, g64):
        assert (a is None) == (b is None)
        if b is not None:
            assert a.shape == b.shape and _rel(a, b) < tol


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_gated_gelu_matches_reference(shape, dtype):
    x, s = _make(*shape, dtype)
    _check(x, s, dtype)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gated_gelu_large(dtype):
    x, s = _make(*LARGE, dtype)
    _check(x, s, dtype)


def test_non_contiguous_and_stride0_upstream():
    xb = torch.randn(3, 10, 4, 16, requires_grad=True, device=DEVICE)
    sb = torch.randn(3, 10, 12, requires_grad=True, device=DEVICE)
    x, s = xb[:, ::2], sb[:, ::2, ::3]
    assert not x.is_contiguous() and not s.is_contiguous()
    _check(x, s, torch.float32)
    _check(xb.transpose(0, 1), sb.transpose(0, 1), torch.float32, upstream="sum")


def test_only_mv_output_used_and_bare_multivectors():
    x, s = _make((4,), 3, 5, torch.float32)
    _check(x, s, torch.float32, use_s_out=False)
    _check(torch.randn(9, 16, requires_grad=True, device=DEVICE), None, torch.float32)


def test_through_ops_backend_triton():
    x, s = _make((2, 3), 4, 5, torch.float32)
    with hpga_fast.backend("triton"):
        y, so = hpga_fast.ops.gated_gelu(x, s)
    yr, sr = L.gated_gelu(x.double(), s.double())
    assert _rel(y, yr) < 1e-5 and _rel(so, sr) < 1e-5
