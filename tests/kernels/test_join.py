"""Equivalence suite of hpga_kernels.join (grads of x, y and reference) vs the float64 reference."""

from __future__ import annotations

import importlib

import pytest
import torch
from _mv_testing import CUDA, TOL, check_against_reference, make

import hpga_fast
from hpga_fast import ops
from hpga_fast.pga import functional as F

K = importlib.import_module("hpga_kernels.join")
from hpga_kernels import _common  # noqa: E402

# (x, y, reference)
CPU_SHAPES = [
    ((1, 16), (1, 16), (1, 16)),
    ((0, 5, 16), (0, 5, 16), (0, 1, 16)),
    ((3, 7, 16), (3, 7, 16), (3, 1, 16)),  # layer case: one reference per item, over channels
    ((2, 13, 16), (2, 13, 16), (2, 13, 16)),  # full reference
    ((5, 3, 16), (5, 3, 16), (16,)),  # one reference for everything
    ((2, 5, 16), (2, 1, 16), (2, 1, 16)),  # y broadcast too
    ((4, 3, 16), (4, 3, 16), (1, 3, 16)),  # reference broadcast over the batch
    ((257, 16), (257, 16), (257, 16)),
]
GPU_SHAPES = CPU_SHAPES + [
    ((256, 16, 16, 16), (256, 16, 16, 16), (256, 16, 1, 16)),
]  # the PGATr size (4096, 16, 64, 16) is test_large's, marked gpu so that it runs alone
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
LARGE = ((4096, 16, 64, 16), (4096, 1, 1, 16)) if CUDA else ((16, 37, 16), (16, 1, 16))


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


@pytest.fixture(params=[True, False], ids=["tile", "strided"])
def load_tile(request, monkeypatch):
    monkeypatch.setattr(K, "LOAD_TILE", request.param)
    return request.param


@pytest.mark.parametrize("shapes", SHAPES, ids=str)
def test_matches_reference(shapes, load_tile):
    x, y, r = (make(s) for s in shapes)
    check_against_reference(K.join, F.join, [x, y, r], TOL[torch.float32], ["x", "y", "ref"])


@pytest.mark.parametrize("layout", ["strided", "transposed"])
def test_non_contiguous(layout):
    x, y = make((4, 6, 16), layout=layout), make((4, 6, 16), layout="strided")
    r = make((6, 4, 16), layout="contiguous").transpose(0, 1)[:, :1].detach().requires_grad_()
    check_against_reference(K.join, F.join, [x, y, r], TOL[torch.float32], ["x", "y", "ref"])


def test_bf16():
    x, y = make((3, 11, 16), torch.bfloat16), make((3, 11, 16), torch.bfloat16)
    r = make((3, 1, 16), torch.bfloat16)
    check_against_reference(K.join, F.join, [x, y, r], TOL[torch.bfloat16], ["x", "y", "ref"])


@pytest.mark.parametrize("which", range(3))
def test_subset_needs_grad(which):
    t = [make((5, 3, 16), requires_grad=False), make((5, 3, 16), requires_grad=False),
         make((5, 1, 16), requires_grad=False)]
    t[which].requires_grad_(True)
    check_against_reference(K.join, F.join, t, TOL[torch.float32], ["x", "y", "ref"])


@pytest.mark.gpu
def test_large(load_tile):
    x, y, r = make(LARGE[0]), make(LARGE[0]), make(LARGE[1])
    check_against_reference(K.join, F.join, [x, y, r], TOL[torch.float32], ["x", "y", "ref"])


def test_through_ops_front():
    x, y, r = make((3, 5, 16)), make((3, 5, 16)), make((3, 1, 16))
    with hpga_fast.backend("triton"):
        out = ops.join(x, y, r)
    torch.testing.assert_close(out, K.join(x, y, r), rtol=0, atol=0)
    torch.testing.assert_close(out, F.join(x, y, r), rtol=1e-5, atol=1e-5)
