"""Equivalence suite of hpga_kernels.inner_product vs the float64 reference."""

from __future__ import annotations

import importlib

import pytest
import torch
from _mv_testing import CUDA, TOL, check_against_reference, make

import hpga_fast
from hpga_fast import ops
from hpga_fast.pga import functional as F

K = importlib.import_module("hpga_kernels.inner_product")
from hpga_kernels import _common  # noqa: E402

CPU_SHAPES = [
    ((1, 16), (1, 16)),
    ((0, 5, 16), (0, 5, 16)),
    ((3, 7, 16), (3, 7, 16)),
    ((2, 13, 16), (2, 1, 16)),
    ((5, 16), (16,)),
    ((257, 16), (257, 16)),
]
GPU_SHAPES = CPU_SHAPES + [((256, 16, 32, 16), (256, 16, 32, 16))]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
LARGE = (4096, 16, 64, 16) if CUDA else (64, 37, 16)


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


@pytest.mark.parametrize("shapes", SHAPES, ids=str)
def test_matches_reference(shapes):
    x, y = make(shapes[0]), make(shapes[1])
    check_against_reference(K.inner_product, F.inner_product, [x, y], TOL[torch.float32],
                            ["x", "y"])


@pytest.mark.parametrize("layout", ["strided", "transposed"])
def test_non_contiguous(layout):
    x, y = make((4, 6, 16), layout=layout), make((4, 6, 16), layout="strided")
    check_against_reference(K.inner_product, F.inner_product, [x, y], TOL[torch.float32],
                            ["x", "y"])


def test_bf16_and_one_grad():
    x, y = make((3, 11, 16), torch.bfloat16), make((3, 11, 16), torch.bfloat16)
    check_against_reference(K.inner_product, F.inner_product, [x, y], TOL[torch.bfloat16],
                            ["x", "y"])
    x, y = make((3, 11, 16)), make((3, 11, 16), requires_grad=False)
    check_against_reference(K.inner_product, F.inner_product, [x, y], TOL[torch.float32],
                            ["x", "y"])


@pytest.mark.gpu
def test_large():
    x, y = make(LARGE), make(LARGE)
    check_against_reference(K.inner_product, F.inner_product, [x, y], TOL[torch.float32],
                            ["x", "y"])


def test_through_ops_front():
    x, y = make((3, 5, 16)), make((3, 5, 16))
    with hpga_fast.backend("triton"):
        out = ops.inner_product(x, y)
    torch.testing.assert_close(out, K.inner_product(x, y), rtol=0, atol=0)
    torch.testing.assert_close(out, F.inner_product(x, y), rtol=1e-5, atol=1e-5)
