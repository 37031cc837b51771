"""Equivalence suite of hpga_kernels.geometric_product / outer_product vs the float64 reference.

CPU (CI): Triton interpreter at small shapes. GPU: ``python -m pytest tests/kernels/
test_geometric_product.py -q`` runs the same tests at real shapes (the ``gpu`` ones included).
"""

from __future__ import annotations

import importlib

import pytest
import torch
from _mv_testing import CUDA, DEVICE, TOL, check_against_reference, make

import hpga_fast
from hpga_fast import ops
from hpga_fast.pga import functional as F

K = importlib.import_module("hpga_kernels.geometric_product")
from hpga_kernels import _bilinear_codegen, _common  # noqa: E402
from hpga_kernels.outer_product import outer_product  # noqa: E402

OPS = {
    "gp": (K.geometric_product, F.geometric_product),
    "outer": (outer_product, F.outer_product),
}

# (x shape, y shape): equal shapes, 1 token, empty batch, prime channels, broadcasting
CPU_SHAPES = [
    ((1, 16), (1, 16)),
    ((0, 5, 16), (0, 5, 16)),
    ((3, 7, 16), (3, 7, 16)),
    ((2, 13, 16), (2, 1, 16)),  # y broadcast over channels (materialised)
    ((5, 16), (16,)),  # y broadcast over rows (stride-0 view, no copy)
    ((1, 3, 16), (4, 3, 16)),  # x broadcast over the batch
    ((257, 16), (257, 16)),  # one row past a power of two
]
GPU_SHAPES = CPU_SHAPES + [
    ((256, 16, 16, 16), (256, 16, 16, 16)),
    ((256, 16, 32, 16), (256, 16, 1, 16)),
    ((1000003, 16), (1000003, 16)),
]
SHAPES = GPU_SHAPES if CUDA else CPU_SHAPES
LARGE = (4096, 16, 64, 16) if CUDA else (64, 37, 16)


@pytest.fixture(autouse=True)
def _poison(monkeypatch):
    monkeypatch.setattr(_common, "POISON", True)


@pytest.fixture(params=[True, False], ids=["tile", "strided"])
def load_tile(request, monkeypatch):
    monkeypatch.setattr(K, "LOAD_TILE", request.param)
    return request.param


@pytest.mark.parametrize("op", list(OPS))
@pytest.mark.parametrize("shapes", SHAPES, ids=str)
def test_matches_reference(op, shapes, load_tile):
    fn, ref = OPS[op]
    x, y = make(shapes[0]), make(shapes[1])
    check_against_reference(fn, ref, [x, y], TOL[torch.float32], ["x", "y"])


@pytest.mark.parametrize("op", list(OPS))
@pytest.mark.parametrize("layout", ["strided", "transposed"])
def test_non_contiguous(op, layout):
    fn, ref = OPS[op]
    x, y = make((4, 6, 16), layout=layout), make((4, 6, 16), layout="strided")
    check_against_reference(fn, ref, [x, y], TOL[torch.float32], ["x", "y"])


@pytest.mark.parametrize("op", list(OPS))
def test_bf16(op):
    fn, ref = OPS[op]
    x, y = make((3, 11, 16), torch.bfloat16), make((3, 11, 16), torch.bfloat16)
    check_against_reference(fn, ref, [x, y], TOL[torch.bfloat16], ["x", "y"])


@pytest.mark.parametrize("op", list(OPS))
def test_one_input_needs_grad(op):
    fn, ref = OPS[op]
    x, y = make((5, 3, 16)), make((5, 3, 16), requires_grad=False)
    check_against_reference(fn, ref, [x, y], TOL[torch.float32], ["x", "y"])
    x, y = make((5, 3, 16), requires_grad=False), make((5, 3, 16))
    check_against_reference(fn, ref, [x, y], TOL[torch.float32], ["x", "y"])


@pytest.mark.gpu
@pytest.mark.parametrize("op", list(OPS))
def test_large(op, load_tile):
    fn, ref = OPS[op]
    x, y = make(LARGE), make(LARGE)
    check_against_reference(fn, ref, [x, y], TOL[torch.float32], ["x", "y"])


def test_through_ops_front():
    x, y = make((3, 5, 16)), make((3, 5, 16))
    with hpga_fast.backend("triton"):
        out = ops.geometric_product(x, y)
        out_outer = ops.outer_product(x, y)
    torch.testing.assert_close(out, K.geometric_product(x, y), rtol=0, atol=0)
    torch.testing.assert_close(out_outer, outer_product(x, y), rtol=0, atol=0)
    torch.testing.assert_close(out, F.geometric_product(x, y), rtol=1e-5, atol=1e-5)


def test_generated_module_is_up_to_date():
    """The committed _bilinear_generated.py is exactly what the generator writes from the tables."""
    text = _bilinear_codegen.TARGET.read_text()
    assert text == _bilinear_codegen.generate(), (
        "kernels/_bilinear_generated.py is stale: run `python kernels/_bilinear_codegen.py`"
    )


def test_generated_term_counts():
    from hpga_fast.pga import tables

    text = _bilinear_codegen.generate()
    body = text.split("def gp_fwd(")[1].split("@triton.jit")[0]
    assert body.count(" * y") == 192 == len(tables.product_terms("gp"))
    body = text.split("def join_fwd(")[1].split("@triton.jit")[0]
    assert body.count(" * y") == 81 == len(tables.join_terms())
    assert "dense" not in text


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        K.geometric_product(torch.randn(3, 15, device=DEVICE), torch.randn(3, 16, device=DEVICE))
    with pytest.raises(TypeError):
        K.geometric_product(torch.randn(3, 16, device=DEVICE, dtype=torch.float64),
                            torch.randn(3, 16, device=DEVICE, dtype=torch.float64))
