"""Shared helpers of the row-wise multivector kernel tests (gp, outer, join, inner, bilinear)."""

from __future__ import annotations

import torch

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}


def rel(out: torch.Tensor, ref: torch.Tensor) -> float:
    """‖out − ref‖ / ‖ref‖ in float64; NaN / inf in ``out`` never passes."""
    assert out is not None and ref is not None
    assert out.shape == ref.shape, (out.shape, ref.shape)
    assert torch.isfinite(out).all(), "non-finite values (NaN poison not overwritten?)"
    out, ref = out.double(), ref.double()
    den = ref.norm()
    if den == 0:
        return out.norm().item()
    return ((out - ref).norm() / den).item()


def make(shape, dtype=torch.float32, layout="contiguous", requires_grad=True):
    """A random tensor of ``shape (..., 16)``; ``layout`` 'strided' gives component stride 2,
    'transposed' a view whose leading dims are permuted in memory."""
    if layout == "contiguous":
        t = torch.randn(shape, device=DEVICE, dtype=torch.float32)
    elif layout == "strided":
        t = torch.randn((*shape[:-1], 2 * shape[-1]), device=DEVICE)[..., ::2]
    elif layout == "transposed":
        if len(shape) < 3:
            t = torch.randn((*shape[:-1], 2 * shape[-1]), device=DEVICE)[..., 1::2]
        else:
            t = torch.randn((shape[1], shape[0], *shape[2:]), device=DEVICE).transpose(0, 1)
    else:
        raise ValueError(layout)
    t = t.to(dtype)
    if layout != "contiguous":
        assert not t.is_contiguous() or t.numel() == 0
    return t.requires_grad_(requires_grad)


def up(t):
    """float64 leaf copy (for the reference) of a test input, or None."""
    if t is None:
        return None
    return t.detach().double().requires_grad_(t.requires_grad)


def grads(out, inputs, g):
    """Gradients of ``out`` w.r.t. each input (None where the input is None / needs none)."""
    live = [t for t in inputs if t is not None and t.requires_grad]
    got = torch.autograd.grad(out, live, g, allow_unused=True)
    it = iter(got)
    return [next(it) if (t is not None and t.requires_grad) else None for t in inputs]


def check_against_reference(fn, ref_fn, inputs, tol, names):
    """Output and every input gradient of ``fn`` vs ``ref_fn`` in float64, random upstream grad."""
    out = fn(*inputs)
    ref_inputs = [up(t) for t in inputs]
    ref = ref_fn(*ref_inputs)
    assert out.dtype == inputs[0].dtype
    assert rel(out, ref) < tol, f"output: {rel(out, ref):.2e}"
    g = torch.randn(out.shape, device=out.device, dtype=torch.float32).to(out.dtype)
    got = grads(out, inputs, g)
    want = grads(ref, ref_inputs, g.double())
    for name, t, a, b in zip(names, inputs, got, want):
        if t is None or not t.requires_grad:
            continue
        if b is None:  # input unused by the reference (zero gradient)
            b = torch.zeros_like(t, dtype=torch.float64)
        if a is None:
            a = torch.zeros_like(t)
        assert a.shape == t.shape and a.dtype == t.dtype, name
        err = rel(a, b)
        assert err < tol, f"grad {name}: {err:.2e}"
    return out
