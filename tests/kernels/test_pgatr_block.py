"""The fused P-GATr block kernels (``hpga_kernels.pgatr_block``) against the float64 reference
block: outputs, the input gradients and every one of the 27 weight gradients.

On CPU the kernels run in Triton's interpreter at small shapes (each case takes seconds there);
on a GPU the same cases run, plus hPGA-DP's real shape (256 sequences × 16 tokens, 16 mv / 32
scalar channels, 4 heads, distance-aware).
"""

from __future__ import annotations

import copy
import importlib

import pytest
import torch
from _mv_testing import CUDA, DEVICE, rel
from hpga_kernels import _common

import hpga_fast
from hpga_fast.nn.layers import PGATrBlock
from hpga_fast.pga import layers as L

# the module (the package's ``pgatr_block`` attribute is the function of that name)
pgatr_block = importlib.import_module("hpga_kernels.pgatr_block")

# bf16: inputs and weights rounded to bf16; the kernel computes in fp32 from there, so the error
# against the float64 reference of the same (rounded) values is that of fp32 plus the output's
# bf16 rounding
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    # outputs, input gradients and the per-sequence weight-gradient rows start as NaN: an
    # element a kernel forgets to write fails here instead of passing by luck
    monkeypatch.setattr(_common, "POISON", True)


def _block(c, s, heads, mq=False, da=True, causal=False, seed=0):
    torch.manual_seed(seed)
    blk = PGATrBlock(c, s, heads, multi_query=mq, distance_aware=da, causal=causal)
    with torch.no_grad():  # zero-initialised biases would leave their paths untested
        for p in blk.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return blk.to(DEVICE)


def _check(blk, b, n, dtype=torch.float32, layout="contiguous", tol=None):
    """Fused block vs the float64 reference: outputs, dx, ds and every weight's gradient."""
    c, s_ch = blk.attn.qkv.in_mv_channels, blk.attn.qkv.in_s_channels
    a = blk.attn
    if layout == "transposed":  # (n, b) in memory, viewed as (b, n)
        mv = torch.randn(n, b, c, 16, device=DEVICE).transpose(0, 1)
        s = torch.randn(n, b, s_ch, device=DEVICE).transpose(0, 1)
        assert b * n <= 1 or not mv.is_contiguous()
    else:
        mv = torch.randn(b, n, c, 16, device=DEVICE)
        s = torch.randn(b, n, s_ch, device=DEVICE)
    mv = mv.to(dtype).requires_grad_()
    s = s.to(dtype).requires_grad_()
    weights = [w.detach().to(dtype).requires_grad_() for w in blk.block_weights()]
    args = (a.num_heads, a.kv_heads, a.distance_aware, a.causal, blk.norm1.eps)
    y, ys = pgatr_block.pgatr_block(mv, s, weights, *args)
    assert y.shape == mv.shape and ys.shape == s.shape and y.dtype == dtype
    mv64, s64 = mv.detach().double().requires_grad_(), s.detach().double().requires_grad_()
    w64 = [w.detach().double().requires_grad_() for w in weights]
    ry, rys = L.pgatr_block(mv64, s64, w64, *args)
    tol = tol or TOL[dtype]
    if b * n == 0:
        assert y.numel() == 0 and ys.numel() == 0
    else:
        assert rel(y, ry) < tol, f"mv out {rel(y, ry):.2e}"
        assert rel(ys, rys) < tol, f"s out {rel(ys, rys):.2e}"
    gy, gys = torch.randn_like(ry), torch.randn_like(rys)
    got = torch.autograd.grad((y, ys), [mv, s, *weights], (gy.to(dtype), gys.to(dtype)))
    want = torch.autograd.grad((ry, rys), [mv64, s64, *w64], (gy, gys))
    names = ["mv", "s", *pgatr_block._GRAD_NAMES]
    for name, t, g, r in zip(names, [mv, s, *weights], got, want, strict=True):
        assert g.shape == t.shape and g.dtype == t.dtype, name
        if b * n == 0 and name in ("mv", "s"):
            continue
        if b * n == 0:  # no sequence: every weight gradient is exactly zero
            assert torch.count_nonzero(g) == 0, name
            continue
        assert rel(g, r) < tol, f"grad {name}: {rel(g, r):.2e}"


@pytest.mark.parametrize(
    "b,n,c,s,heads,mq,da",
    [
        # two sequences: two programs add into the weight gradients
        (2, 5, 4, 8, 2, False, True),  # odd tokens, distance-aware
        (1, 1, 3, 5, 1, False, False),  # one token, odd channels, one head, plain logits
        (1, 7, 4, 6, 2, True, True),  # multi-query: dK / dV summed over the heads
        (1, 21, 4, 8, 2, False, True),  # two row chunks of the gp / join stages (16 + 5)
    ],
)
def test_fused_block_matches_reference(b, n, c, s, heads, mq, da):
    _check(_block(c, s, heads, mq=mq, da=da), b, n)


def test_fused_block_causal_noncontiguous():
    """Causal logits, inputs viewed through a transpose (copied to the kernel's layout)."""
    _check(_block(4, 8, 2, causal=True, seed=1), 2, 5, layout="transposed")


def test_fused_block_bf16():
    _check(_block(4, 8, 2, seed=2), 1, 3, dtype=torch.bfloat16)


def test_fused_block_empty_batch():
    _check(_block(4, 8, 2, seed=3), 0, 5)


def test_block_uses_fused_kernels_and_matches_per_op():
    """PGATrBlock on the triton backend takes the fused kernels when the shape fits (one
    forward launch), and gives what the per-op kernels give."""
    blk = _block(4, 8, 2, seed=4)
    mv = torch.randn(2, 3, 4, 16, device=DEVICE)
    s = torch.randn(2, 3, 8, device=DEVICE)
    calls = []
    orig = pgatr_block._BlockFn.apply
    try:
        pgatr_block._BlockFn.apply = lambda *a: calls.append(1) or orig(*a)
        with hpga_fast.backend("triton"):
            y, ys = blk(mv, s)
            with hpga_fast.ops.fused_blocks(False):
                y2, ys2 = blk(mv, s)
    finally:
        pgatr_block._BlockFn.apply = orig
    assert len(calls) == 1
    assert rel(y, y2) < 1e-5 and rel(ys, ys2) < 1e-5


def test_fits_rule_and_bad_input():
    sh = pgatr_block.BlockShape
    assert pgatr_block.fits(sh(16, 16, 32, 4, 4, 4, 8))  # hPGA-DP's encoder / decoder blocks
    assert pgatr_block.fits(sh(48, 16, 32, 4, 4, 4, 8))  # hPGA-DP's Stack decoder block
    assert not pgatr_block.fits(sh(65, 16, 32, 4, 4, 4, 8))  # too many tokens
    assert not pgatr_block.fits(sh(16, 64, 32, 4, 4, 16, 8))  # the P-GATr-only denoiser's width
    assert not pgatr_block.fits(sh(16, 16, 0, 4, 4, 4, 1))  # no scalars
    blk = _block(4, 8, 2)
    mv = torch.randn(2, 3, 4, 16, device=DEVICE)
    with pytest.raises(ValueError, match="scalar channels"):
        pgatr_block.pgatr_block(mv, None, blk.block_weights(), 2, 2)
    with pytest.raises(ValueError, match="27 weights"):
        pgatr_block.pgatr_block(mv, torch.randn(2, 3, 8, device=DEVICE), [], 2, 2)


# hPGA-DP's encoder / decoder block: 16 mv / 32 scalar channels, 4 heads, distance-aware; 256
# sequences on a GPU, one in the interpreter (same tiles per program, seconds instead of minutes);
# 48 tokens (Stack's decoder: 64-token tiles, 8 warps in the backward) on the GPU only
REAL_B = 256 if CUDA else 1


@pytest.mark.parametrize("n", [16, 5, 48] if CUDA else [5])
def test_fused_block_real_shape(n):
    # exact fp32 dots here: TF32 (the training default) is timed by the profiler, not tested
    prev = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        _check(_block(16, 32, 4, seed=5), REAL_B, n)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = prev


def _module_errors(blk, mv, s, fused: bool) -> dict[str, float]:
    """PGATrBlock on the triton backend (fused or per-op kernels): the relative error of its
    outputs, input gradients and every parameter's gradient against the float64 module."""
    ref64 = copy.deepcopy(blk).double()

    def run(module, x, y, backend, fuse):
        module.zero_grad(set_to_none=True)  # nothing carried over from an earlier pass
        x, y = x.detach().clone().requires_grad_(), y.detach().clone().requires_grad_()
        with hpga_fast.backend(backend), hpga_fast.ops.fused_blocks(fuse):
            a, b = module(x, y)
        g = torch.Generator().manual_seed(11)
        ga = torch.randn(a.shape, generator=g, dtype=torch.float64).to(a)
        gb = torch.randn(b.shape, generator=g, dtype=torch.float64).to(b)
        ((a * ga).sum() + (b * gb).sum()).backward()
        out = {"out_mv": a, "out_s": b, "dmv": x.grad, "ds": y.grad}
        out.update({k: p.grad for k, p in module.named_parameters()})
        return {k: v.detach().double().cpu() for k, v in out.items()}

    want = run(ref64, mv.double(), s.double(), "reference", False)
    got = run(blk, mv, s, "triton", fused)
    assert got.keys() == want.keys()
    return {k: rel(got[k], want[k]) for k in want}


@pytest.mark.gpu
@pytest.mark.parametrize("n", [16, 48] if CUDA else [5])
def test_fused_block_real_shape_tf32(n):
    """With TF32 (the paper grids' setting) the fused block is as accurate as the per-op kernels
    at the same precision, tensor by tensor. TF32 through a whole block is ~1e-3..5e-3 off the
    float64 reference in the weight gradients on both paths (H200, 2026-12-21,
    profiling/results/pgatr-block-tf32-grad-probe-h200.txt), so a fixed 3e-4 bound would fail
    the per-op kernels too. 48 tokens faulted / gave a wrong dx with TF32 dots (H100,
    2026-12-21): sequences over TF32_MAX_TOKENS run exact dots, and match per-op TF32 here."""
    prev = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = True
    try:
        blk = _block(16, 32, 4, seed=5)
        b = 73 if CUDA else 1  # the odd batch at which 48 tokens gave the wrong dx
        mv = torch.randn(b, n, 16, 16, device=DEVICE)
        s = torch.randn(b, n, 32, device=DEVICE)
        fused = _module_errors(blk, mv, s, fused=True)
        per_op = _module_errors(blk, mv, s, fused=False)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = prev
    for name in per_op:
        assert fused[name] < 1e-2, f"{name}: {fused[name]:.2e}"
        assert fused[name] <= 1.25 * per_op[name] + 1e-6, (
            f"{name}: fused {fused[name]:.2e} vs per-op {per_op[name]:.2e}"
        )


def test_long_sequences_run_exact_dots_where_tf32_is_asked_for(monkeypatch):
    sh = pgatr_block.BlockShape
    monkeypatch.setattr(pgatr_block, "INTERPRET", False)
    monkeypatch.setattr(pgatr_block, "default_precision", lambda dtype, device: "tf32")
    cuda = torch.device("cuda")
    short, long = sh(32, 16, 32, 4, 4, 4, 8), sh(33, 16, 32, 4, 4, 4, 8)
    assert pgatr_block._precision(short, torch.float32, cuda) == "tf32"
    assert pgatr_block._precision(short, torch.bfloat16, cuda) == "tf32"
    assert pgatr_block._precision(long, torch.float32, cuda) == "ieee"
    assert pgatr_block._precision(long, torch.bfloat16, cuda) == "ieee"
    monkeypatch.setattr(pgatr_block, "default_precision", lambda dtype, device: "ieee")
    assert pgatr_block._precision(short, torch.float32, cuda) == "ieee"
