"""Benchmark cases for gated_gelu (used by ``python -m hpga_fast.profile variants``).

`bench_cases()` returns ``(name, reference, candidate, make_inputs)``; ``make_inputs(shape, dtype,
device)`` returns ``(args, kwargs)``, ``shape = (batch, tokens, C)`` from `SHAPES`, 32 scalars.

Bytes-moved floor (`bytes_floor`), fp32: forward ``8·M·(16C + S)``; fwd+bwd ``20·M·(16C + S)``.
hPGA 4096 rows, C=16: 9.4 MB fwd; C=32: 17.8 MB; large 65536 rows, C=64: 554 MB.
"""

from __future__ import annotations

import torch
from hpga_kernels.gated_gelu import gated_gelu

from hpga_fast.pga import layers as L

SHAPES = [(256, 16, 16), (256, 16, 32), (4096, 16, 64)]
S_CHANNELS = 32


def make_inputs(shape, dtype, device):
    b, t, c = shape
    x = torch.randn(b, t, c, 16, device=device).to(dtype).requires_grad_()
    s = torch.randn(b, t, S_CHANNELS, device=device).to(dtype).requires_grad_()
    return [x, s], {}


def bytes_floor(shape, dtype):
    b, t, c = shape
    e = torch.empty((), dtype=dtype).element_size()
    n = b * t * (16 * c + S_CHANNELS)
    return {"fwd": 2 * e * n, "fwd_bwd": 5 * e * n}


def bench_cases():
    return [("gated_gelu[triton]", L.gated_gelu, gated_gelu, make_inputs)]
