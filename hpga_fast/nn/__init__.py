"""P-GATr modules (math in ``hpga_fast.pga`` / ``hpga_kernels``, dispatched by ``hpga_fast.ops``)."""

from hpga_fast.nn.layers import (
    EquiLayerNorm,
    EquiLinear,
    GatedGELU,
    GeometricAttention,
    GeometricBilinear,
    PGATr,
    PGATrBlock,
    reference_multivector,
)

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
