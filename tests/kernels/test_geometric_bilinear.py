"""Equivalence suite of hpga_kernels.geometric_bilinear (fused and unfused paths) vs float64.

Gradients of every input and weight: x, s, coeffs, reference, bias, w_s2mv.
"""

from __future__ import annotations

import importlib

import pytest
import torch
from _mv_testing import CUDA, DEVICE, TOL, check_against_reference, make

import hpga_fast
from hpga_fast import ops
from hpga_fast.pga import layers as L

K = importlib.import_module("hpga_kernels.geometric_bilinear")
from hpga_kernels import _common, _fold  # noqa: E402

NAMES = ["x", "s", "coeffs", "reference", "bias", "w_s2mv"]

# (lead, in, h, in_s (0: no scalars), bias, reference lead shape ('item' = lead[:1] + 1s))
CPU_CASES = [
    ((1,), 1, 1, 0, False, "full"),  # one token, one channel
    ((0, 4), 3, 2, 5, True, "item"),  # empty batch
    ((2, 5), 3, 3, 7, True, "item"),  # odd h: channel blocks straddle gp | join
    ((3, 7), 5, 2, 0, True, "item"),  # prime counts, no scalars
    ((13,), 7, 1, 3, False, "full"),
    ((2, 3), 2, 5, 4, True, "one"),  # one reference multivector for all
]
GPU_CASES = CPU_CASES + [
    ((256, 16), 16, 4, 32, True, "item"),  # hPGA-DP: 16 mv channels (2h = 8)
    ((256, 16), 32, 8, 32, True, "item"),  # 32 channels
    ((1031,), 67, 7, 13, True, "full"),
]
CASES = GPU_CASES if CUDA else CPU_CASES
LARGE = ((4096, 16), 64, 16, 32, True, "item") if CUDA else ((4, 37), 16, 4, 32, True, "item")


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)
    _fold.clear_fold_cache()
    yield
    _fold.clear_fold_cache()


def _inputs(lead, cin, h, in_s, bias, ref, dtype=torch.float32, layout="contiguous"):
    x = make((*lead, cin, 16), dtype, layout=layout)
    s = make((*lead, in_s), dtype) if in_s else None
    coeffs = make((4 * h, cin, 9), dtype)
    if ref == "full":
        r = make((*lead, 16), dtype)
    elif ref == "item":
        r = make((*lead[:1], *([1] * (len(lead) - 1)), 16), dtype)
    else:
        r = make((16,), dtype)
    b = make((4 * h,), dtype) if bias else None
    w = make((4 * h, in_s), dtype) if in_s else None
    return [x, s, coeffs, r, b, w]


def _ref(x, s, coeffs, reference, bias, w_s2mv):
    return L.geometric_bilinear(x, s, coeffs, reference, bias, w_s2mv)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "unfused"])
@pytest.mark.parametrize("case", CASES, ids=str)
def test_matches_reference(case, fused):
    inputs = _inputs(*case)

    def fn(*a):
        return K.geometric_bilinear(*a, fused=fused)

    check_against_reference(fn, _ref, inputs, TOL[torch.float32], NAMES)


@pytest.mark.parametrize("case", CPU_CASES, ids=str)
def test_fused_backward_cublas_branch(case, monkeypatch):
    """Above equi_linear's multiply-add threshold the fused backward runs its GEMMs on cuBLAS
    (torch) and un-folds in torch: same gradients."""
    monkeypatch.setattr(importlib.import_module("hpga_kernels.equi_linear"), "_AUTO_TORCH_MACS", 0)
    inputs = _inputs(*case)

    def fn(*a):
        return K.geometric_bilinear(*a, fused=True)

    check_against_reference(fn, _ref, inputs, TOL[torch.float32], NAMES)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "unfused"])
def test_non_contiguous_and_bf16(fused):
    def fn(*a):
        return K.geometric_bilinear(*a, fused=fused)

    torch.manual_seed(7 + fused)
    inputs = _inputs((4, 3), 5, 3, 6, True, "item", layout="transposed")
    check_against_reference(fn, _ref, inputs, TOL[torch.float32], NAMES)
    # bf16: the reference's gradient is one sum per item over tokens x channels x components of
    # terms with random signs, each carrying the bf16 rounding of the saved projections; its
    # error relative to |sum| is heavy-tailed when the sum cancels. With 3 items that failed
    # 1e-2 in ~10% of random draws (fused path, 30 seeds); with 24 items the norm over them
    # stays under 8.6e-3 (30 seeds, 5e-3 typical; unfused under 5e-3).
    inputs = _inputs((24, 5), 4, 2, 6, True, "item", dtype=torch.bfloat16)
    check_against_reference(fn, _ref, inputs, TOL[torch.bfloat16], NAMES)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "unfused"])
@pytest.mark.parametrize("which", [0, 2, 3])
def test_subset_needs_grad(fused, which):
    """Only some inputs need a gradient. The fused path then writes no gzᵀ when no input
    gradient is needed, and the weight gradient reads gz row-major."""
    inputs = _inputs((3, 4), 3, 2, 5, True, "item")
    for i, t in enumerate(inputs):
        if t is not None and i != which:
            t.requires_grad_(False)

    def fn(*a):
        return K.geometric_bilinear(*a, fused=fused)

    check_against_reference(fn, _ref, inputs, TOL[torch.float32], NAMES)


def test_no_grad_forward_and_cache_refresh():
    x, s, coeffs, r, b, w = _inputs((3, 4), 3, 2, 5, True, "item")
    with torch.no_grad():
        out1 = K.geometric_bilinear(x, s, coeffs, r, b, w, fused=True)
        coeffs.mul_(0.5)  # an optimizer-style in-place update bumps _version: the fold refreshes
        out2 = K.geometric_bilinear(x, s, coeffs, r, b, w, fused=True)
        ref2 = _ref(x.double(), s.double(), coeffs.double(), r.double(), b.double(), w.double())
    assert not torch.allclose(out1, out2)
    torch.testing.assert_close(out2.double(), ref2, rtol=1e-5, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.parametrize("fused", [True, False], ids=["fused", "unfused"])
def test_large(fused):
    inputs = _inputs(*LARGE)

    def fn(*a):
        return K.geometric_bilinear(*a, fused=fused)

    check_against_reference(fn, _ref, inputs, TOL[torch.float32], NAMES)


def test_through_ops_front():
    x, s, coeffs, r, b, w = _inputs((3, 4), 3, 2, 5, True, "item")
    with hpga_fast.backend("triton"):
        out = ops.geometric_bilinear(x, s, coeffs, r, b, w)
    torch.testing.assert_close(out, K.geometric_bilinear(x, s, coeffs, r, b, w))
    torch.testing.assert_close(out, _ref(x, s, coeffs, r, b, w), rtol=1e-5, atol=1e-5)


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        K.geometric_bilinear(torch.randn(2, 3, 16, device=DEVICE), None,
                             torch.randn(6, 3, 9, device=DEVICE), torch.randn(2, 16, device=DEVICE))


@pytest.mark.parametrize("threshold", [1e12, 1.0], ids=["small_fused", "large_unfused"])
def test_auto_path_by_multiply_adds(threshold, monkeypatch):
    """fused=None (the default): fused below equi_linear's cuBLAS threshold of multiply-adds,
    unfused (cuBLAS GEMM + pair kernel) above; both match the reference."""
    EL = importlib.import_module("hpga_kernels.equi_linear")
    monkeypatch.setattr(EL, "_AUTO_TORCH_MACS", threshold)
    taken = []
    for name in ("FusedBilinearFunction", "PairsFunction"):
        cls = getattr(K, name)
        monkeypatch.setattr(cls, "apply", (lambda f, n: lambda *a: taken.append(n) or f(*a))(
            cls.apply, name))  # fmt: skip
    inputs = _inputs((3, 4), 3, 2, 5, True, "item")
    check_against_reference(K.geometric_bilinear, _ref, inputs, TOL[torch.float32], NAMES)
    want = "FusedBilinearFunction" if threshold > 1 else "PairsFunction"
    assert taken and set(taken) == {want}
