"""Benchmark cases for equi_linear and equi_linear_mixed (``profile variants``).

`bench_cases()` returns ``(name, reference, candidate, make_inputs)`` tuples; ``make_inputs(shape,
dtype, device)`` returns ``(args, kwargs)`` for both callables, ``shape = (batch, tokens, C)``
from `SHAPES`. Variants to compare on the GPU:

- ``[triton]``: the Triton folded-weight GEMM (cached fold; the usual in-step cost);
- ``[torch]``: ``torch.addmm`` on the same cached folded weight;
- ``[triton,refold]``: the fold cache cleared before every call (cost of the first call in a
  training step: fold + GEMM; in a step each layer is called once, so this is the training cost
  and ``[triton]`` the inference / repeated-call cost).

Bytes-moved floor (`bytes_floor`), fp32: forward ``4·M·(K + N)``; fwd+bwd ``4·M·(3K + 3N)``
(x, s, gy, gso read twice — grad-input and weight grad — plus y, gx, gs written), weights
negligible. hPGA 256×16 tokens, C=16 (+32 scalars): K = N = 288, M = 4096 → 9.4 MB fwd;
C=32: K = N = 544 → 17.8 MB; large 4096×16, C=64 (+32): K = N = 1056, M = 65536 → 554 MB fwd.
"""

from __future__ import annotations

import torch
from hpga_kernels import _fold
from hpga_kernels.equi_linear import equi_linear, equi_linear_mixed

from hpga_fast.pga import functional as F
from hpga_fast.pga import layers as L

SHAPES = [(256, 16, 16), (256, 16, 32), (4096, 16, 64)]
S_CHANNELS = 32


def _p(*shape, dtype, device, scale=0.1):
    return (torch.randn(*shape, device=device) * scale).to(dtype).requires_grad_()


def make_mixed(shape, dtype, device):
    b, t, c = shape
    x = torch.randn(b, t, c, 16, device=device).to(dtype).requires_grad_()
    s = torch.randn(b, t, S_CHANNELS, device=device).to(dtype).requires_grad_()
    w = [_p(c, c, 9, dtype=torch.float32, device=device), _p(c, dtype=torch.float32, device=device),
         _p(c, S_CHANNELS, dtype=torch.float32, device=device),
         _p(S_CHANNELS, c, dtype=torch.float32, device=device),
         _p(S_CHANNELS, S_CHANNELS, dtype=torch.float32, device=device),
         _p(S_CHANNELS, dtype=torch.float32, device=device)]
    return [x, s, *w], {}


def make_plain(shape, dtype, device):
    b, t, c = shape
    x = torch.randn(b, t, c, 16, device=device).to(dtype).requires_grad_()
    return [x, _p(c, c, 9, dtype=torch.float32, device=device),
            _p(c, dtype=torch.float32, device=device)], {}


def bytes_floor(shape, dtype, mixed=True):
    b, t, c = shape
    m = b * t
    k = n = 16 * c + (S_CHANNELS if mixed else 0)
    e = torch.empty((), dtype=dtype).element_size()
    return {"fwd": e * m * (k + n), "fwd_bwd": e * m * (3 * k + 3 * n)}


def _refold(fn):
    def run(*args, **kwargs):
        _fold.clear_fold_cache()
        return fn(*args, **kwargs)

    return run


def bench_cases():
    def mixed(impl):
        return lambda *a, **k: equi_linear_mixed(*a, impl=impl, **k)

    def plain(impl):
        return lambda *a, **k: equi_linear(*a, impl=impl, **k)

    return [
        ("equi_linear_mixed[triton]", L.equi_linear_mixed, mixed("triton"), make_mixed),
        ("equi_linear_mixed[torch]", L.equi_linear_mixed, mixed("torch"), make_mixed),
        ("equi_linear_mixed[triton,refold]", L.equi_linear_mixed, _refold(mixed("triton")),
         make_mixed),
        ("equi_linear_mixed[torch,refold]", L.equi_linear_mixed, _refold(mixed("torch")),
         make_mixed),
        ("equi_linear[triton]", F.equi_linear, plain("triton"), make_plain),
        ("equi_linear[torch]", F.equi_linear, plain("torch"), make_plain),
    ]
