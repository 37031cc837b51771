"""Benchmark cases for geometric_product, outer_product, join, inner_product.

`bench_cases()` returns ``(name, reference, candidate, make_inputs)``; ``make_inputs(shape, dtype,
device)`` returns ``(args, kwargs)``, ``shape = (batch, tokens, C)`` from `SHAPES`. Each product
is listed twice, ``[tile]`` and ``[strided]``: the two row-load variants of
``geometric_product.LOAD_TILE`` (compare them on the GPU and keep the faster as the default).

Bytes-moved floor (`bytes_floor`), fp32, R = batch·tokens·C rows of 64 B:
- gp / outer / join: forward 3·64·R (read x, y; write z), fwd+bwd 8·64·R (+ read x, y, g; write
  gx, gy); join adds 4 B per row for the scale (+ 4 B for its partial in the backward).
  hPGA 256×16×16: 3.1 MB fwd; ×32: 6.3 MB; large 4096×16×64 (R = 4.19 M): 805 MB fwd (0.27 ms at
  2.97 TB/s), 2.15 GB fwd+bwd (0.72 ms).
- inner: forward 2·64·R + 4·R, fwd+bwd 6·64·R + 8·R.
"""

from __future__ import annotations

import importlib

import torch
from hpga_kernels.inner_product import inner_product
from hpga_kernels.outer_product import outer_product

from hpga_fast.pga import functional as F

# The package re-exports the functions under the module names, so fetch the modules themselves.
GP = importlib.import_module("hpga_kernels.geometric_product")
J = importlib.import_module("hpga_kernels.join")

SHAPES = [(256, 16, 16), (256, 16, 32), (4096, 16, 64)]


def _mv(*shape, dtype, device):
    return torch.randn(*shape, 16, device=device).to(dtype).requires_grad_()


def make_inputs(shape, dtype, device):
    b, t, c = shape
    return [_mv(b, t, c, dtype=dtype, device=device), _mv(b, t, c, dtype=dtype, device=device)], {}


def make_join_inputs(shape, dtype, device):
    b, t, c = shape
    args, _ = make_inputs(shape, dtype, device)
    return [*args, _mv(b, 1, 1, dtype=dtype, device=device)], {}  # one reference per batch item


def bytes_floor(shape, dtype, op="geometric_product"):
    b, t, c = shape
    e = torch.empty((), dtype=dtype).element_size()
    rows = b * t * c
    if op == "inner_product":
        return {"fwd": rows * (32 * e + e), "fwd_bwd": rows * (96 * e + 2 * e)}
    extra = (e, 2 * e + 4) if op == "join" else (0, 0)
    return {"fwd": rows * (48 * e + extra[0]), "fwd_bwd": rows * (128 * e + extra[1])}


def _with_tile(fn, module, tile: bool):
    """``fn`` with ``module.LOAD_TILE`` set during the call (the backward keeps the forward's)."""

    def run(*args, **kwargs):
        old = module.LOAD_TILE
        module.LOAD_TILE = tile
        try:
            return fn(*args, **kwargs)
        finally:
            module.LOAD_TILE = old

    run.__name__ = f"{fn.__name__}[{'tile' if tile else 'strided'}]"
    return run


def bench_cases():
    cases = []
    for tile in (True, False):
        tag = "tile" if tile else "strided"
        cases += [
            (f"geometric_product[{tag}]", F.geometric_product,
             _with_tile(GP.geometric_product, GP, tile), make_inputs),
            (f"outer_product[{tag}]", F.outer_product,
             _with_tile(outer_product, GP, tile), make_inputs),
            (f"join[{tag}]", F.join, _with_tile(J.join, J, tile), make_join_inputs),
        ]  # fmt: skip
    cases.append(("inner_product[triton]", F.inner_product, inner_product, make_inputs))
    return cases
