"""P-GATr modules; the math is in ``hpga_fast.pga``/``hpga_kernels``, dispatched by ``ops``."""

from hpga_fast.nn.layers import (
    EquiLayerNorm,
    EquiLinear,
    GatedGELU,
    GeometricAttention,
    GeometricBilinear,
    PGATr,
    PGATrBlock,
)
from hpga_fast.pga.layers import reference_multivector

__all__ = [
    "EquiLayerNorm",
    "EquiLinear",
    "GatedGELU",
    "GeometricAttention",
    "GeometricBilinear",
    "PGATr",
    "PGATrBlock",
    "reference_multivector",
]
