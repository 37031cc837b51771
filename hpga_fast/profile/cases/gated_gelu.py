"""Benchmark cases for gated_gelu (used by ``python -m hpga_fast.profile variants``).

`bench_cases()` returns ``(name, reference, candidate, make_inputs)``. Like the layer norm, an
elementwise pass over multivector rows plus 32 scalars: it shares that module's shapes, inputs
and bytes-moved floor (forward ``8·M·(16C + S)``, fwd+bwd ``20·M·(16C + S)`` in fp32).
"""

from __future__ import annotations

from hpga_kernels.gated_gelu import gated_gelu

from hpga_fast.pga import layers as L
from hpga_fast.profile.cases.layer_norm import S_CHANNELS, SHAPES, bytes_floor, make_inputs

__all__ = ["SHAPES", "S_CHANNELS", "make_inputs", "bytes_floor", "bench_cases"]


def bench_cases():
    return [("gated_gelu[triton]", L.gated_gelu, gated_gelu, make_inputs)]
