"""Benchmark cases for geometric_bilinear: the fused GEMM+epilogue path against cuBLAS + pairs.

`bench_cases()` returns ``(name, reference, candidate, make_inputs)``; ``make_inputs(shape, dtype,
device)`` returns ``(args, kwargs)``, ``shape = (batch, tokens, C)`` from `SHAPES`: x (B, T, C, 16),
32 scalar channels, h = C/2 (the PGATr block: 2h = C outputs), reference (B, 1, 16), bias and
w_s2mv. Compare ``[fused]`` and ``[unfused]`` (``fused=None`` picks by size).

Bytes-moved floor (`bytes_floor`), fp32, M = B·T rows, K = 16·C + 32, N = 64h = 32·C:
fused forward 4·M·(K + 16·C) without saving z, 4·M·(K + 16·C + N) with it (training);
fwd+bwd ≈ 4·M·(K + 16·C + N) + 4·M·(16·C + 2·N + 2·K) (read g, z; write/read gz; read x; write
gx). hPGA 256×16, C = 16: fwd 17.3 MB with z (47.7 MB fwd+bwd); C = 32: 34 MB; large 4096×16,
C = 64: 1.08 GB (2.98 GB fwd+bwd). The GEMM is 2·M·K·N FLOPs (hPGA C = 16: 1.2 GFLOP; large:
142 GFLOP, compute bound in fp32 ieee: pick TF32 or bf16 there).
"""

from __future__ import annotations

import importlib

import torch

from hpga_fast.pga import layers as L

# the package re-exports the function under the module's name: fetch the module itself
K = importlib.import_module("hpga_kernels.geometric_bilinear")

SHAPES = [(256, 16, 16), (256, 16, 32), (4096, 16, 64)]
S_CHANNELS = 32


def make_inputs(shape, dtype, device):
    b, t, c = shape
    h = max(1, c // 2)

    def p(*s, scale=0.1):
        return (torch.randn(*s, device=device) * scale).to(dtype).requires_grad_()

    x = torch.randn(b, t, c, 16, device=device).to(dtype).requires_grad_()
    s = torch.randn(b, t, S_CHANNELS, device=device).to(dtype).requires_grad_()
    ref = torch.randn(b, 1, 16, device=device).to(dtype).requires_grad_()
    return [x, s, p(4 * h, c, 9), ref, p(4 * h), p(4 * h, S_CHANNELS)], {}


def bytes_floor(shape, dtype):
    b, t, c = shape
    e = torch.empty((), dtype=dtype).element_size()
    m, k, n, o = b * t, 16 * c + S_CHANNELS, 32 * c, 16 * c
    fwd = e * m * (k + o + n)
    return {"fwd": fwd, "fwd_bwd": fwd + e * m * (o + 2 * n + 2 * k)}


def _fused(flag: bool):
    def run(*args, **kwargs):
        return K.geometric_bilinear(*args, fused=flag, **kwargs)

    run.__name__ = f"geometric_bilinear[{'fused' if flag else 'unfused'}]"
    return run


def bench_cases():
    return [
        ("geometric_bilinear[fused]", L.geometric_bilinear, _fused(True), make_inputs),
        ("geometric_bilinear[unfused]", L.geometric_bilinear, _fused(False), make_inputs),
    ]
