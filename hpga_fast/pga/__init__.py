"""PGA G(3,0,1) algebra: derived blade tables, torch reference ops, embeddings.

Pure functions on ``(..., 16)`` tensors in GATr v1.4's blade order.
"""

from hpga_fast.pga.embedding import (
    embed_point,
    embed_rotation,
    embed_scalar,
    embed_translation,
    extract_point,
    extract_rotation,
    extract_scalar,
)
from hpga_fast.pga.functional import (
    dual,
    equi_linear,
    fold_equi_linear,
    geometric_product,
    grade_involution,
    grade_project,
    inner_product,
    join,
    outer_product,
    reverse,
    sandwich,
)

__all__ = [
    "dual",
    "embed_point",
    "embed_rotation",
    "embed_scalar",
    "embed_translation",
    "equi_linear",
    "extract_point",
    "extract_rotation",
    "extract_scalar",
    "fold_equi_linear",
    "geometric_product",
    "grade_involution",
    "grade_project",
    "inner_product",
    "join",
    "outer_product",
    "reverse",
    "sandwich",
]
