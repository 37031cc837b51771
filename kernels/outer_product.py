"""Outer (wedge) product of multivectors: the 81 non-zero terms of ``product_terms("outer")``.

Runs the fused row kernels of ``geometric_product.py`` with ``KIND = 1`` (same loads, stores and
backward structure; only the unrolled term list differs, generated in ``_bilinear_generated.py``).
Bytes-moved floor as for the geometric product: 3·64 B per row forward, 5·64 B backward (fp32).
"""

from __future__ import annotations

import torch

from .geometric_product import KIND_OUTER, BilinearProductFunction


def outer_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Outer product ``x ∧ y`` of PGA multivectors (81-term fused Triton kernel).

    Parameters
    ----------
    x, y : (..., 16)
        Leading dims broadcast against each other; float32/bfloat16/float16, any strides.

    Returns
    -------
    (broadcast(...), 16)
        Differentiable in x and y (hand-written backward, recomputing from the inputs).
    """
    return BilinearProductFunction.apply(x, y, KIND_OUTER)
