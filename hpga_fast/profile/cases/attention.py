"""Benchmark cases for ``geometric_attention`` (``python -m hpga_fast.profile variants``).

Shapes follow the profile's attention case: the C model channels are split over H = 4 heads of
C/4 channels each, 8 scalar channels per head, 16 tokens, distance-aware logits. Tags:

- ``hpga-256x16x16``: B = 256, H = Hk = 4, N = M = 16, C = Cv = 4, S = Sv = 8
- ``hpga-256x16x32``: B = 256, H = Hk = 4, N = M = 16, C = Cv = 8, S = Sv = 8
- ``hpga-256x16x32-mq``: same with one shared kv head (Hk = 1)
- ``large-4096x16x64``: B = 4096, H = Hk = 4, N = M = 16, C = Cv = 16, S = Sv = 8

Bytes-moved floors in fp32 (`bytes_floor`; forward = read q, k, v and the scalars once + write
the outputs; forward+backward adds reading dO and writing one grad per input):

==================== ============ ================
tag                  forward      forward+backward
==================== ============ ================
hpga-256x16x16       18.9 MB      37.7 MB
hpga-256x16x32       35.7 MB      71.3 MB
hpga-256x16x32-mq    22.3 MB      44.6 MB
large-4096x16x64     1107 MB      2215 MB
==================== ============ ================

At ~3 TB/s copy bandwidth the hPGA-DP cases are 6–12 µs forward (a few launches' worth: launch
count matters; the fused path is 1 forward + 1 backward launch); the large case is ≈0.37 ms
forward / ≈0.74 ms forward+backward of bytes.
"""

from __future__ import annotations

import torch
from hpga_kernels.attention import geometric_attention

from hpga_fast.pga.layers import geometric_attention as reference

# tag -> (B, H, Hk, N, M, C, Cv, S, Sv)
SHAPES = {
    "hpga-256x16x16": (256, 4, 4, 16, 16, 4, 4, 8, 8),
    "hpga-256x16x32": (256, 4, 4, 16, 16, 8, 8, 8, 8),
    "hpga-256x16x32-mq": (256, 4, 1, 16, 16, 8, 8, 8, 8),
    "large-4096x16x64": (4096, 4, 4, 16, 16, 16, 16, 8, 8),
}


def make_inputs(shape, dtype=torch.float32, device="cuda", distance_aware=True):
    """(args, kwargs) for one call; ``shape`` is a tag of `SHAPES` or the 9-tuple itself."""
    b, h, hk, n, m, c, cv, s, sv = SHAPES[shape] if isinstance(shape, str) else shape

    def t(*sh):
        return torch.randn(*sh, dtype=dtype, device=device).requires_grad_()

    args = [
        t(b, h, n, c, 16), t(b, hk, m, c, 16), t(b, hk, m, cv, 16),
        t(b, h, n, s) if s else None, t(b, hk, m, s) if s else None,
        t(b, hk, m, sv) if sv else None,
    ]  # fmt: skip
    return args, {"distance_aware": distance_aware}


def bytes_floor(shape, dtype=torch.float32) -> tuple[int, int]:
    """(forward, forward+backward) bytes that any implementation must move."""
    b, h, hk, n, m, c, cv, s, sv = SHAPES[shape] if isinstance(shape, str) else shape
    e = torch.empty((), dtype=dtype).element_size()
    inputs = (b * h * n * (c * 16 + s) + b * hk * m * (c * 16 + s + cv * 16 + sv)) * e
    outputs = b * h * n * (cv * 16 + sv) * e
    fwd = inputs + outputs
    return fwd, fwd + outputs + inputs


def _sdpa(*args, **kwargs):
    return geometric_attention(*args, **kwargs, impl="sdpa")


def _triton(*args, **kwargs):
    return geometric_attention(*args, **kwargs, impl="triton")


def bench_cases():
    """[(name, reference_fn, candidate_fn, make_inputs(shape, dtype, device))].

    Two candidates against the torch reference: the fused Triton kernel and "features + SDPA"
    (the lead compares both per shape to fill ``attention.AUTO_TABLE``). Run each at every tag
    of `SHAPES`.
    """
    return [
        ("geometric_attention[triton]", reference, _triton, make_inputs),
        ("geometric_attention[sdpa]", reference, _sdpa, make_inputs),
    ]
