"""hpga_kernels: fused Triton kernels for the PGA primitives (imported as ``hpga_kernels``).

One file per fused op, each ordered: constants, ``@triton.jit`` helpers, forward kernel, backward
kernel, launchers, ``torch.autograd.Function``, public function; where that outgrew a few hundred
lines, the jit helpers and kernels sit in private modules beside it, imported by the op's file
(``_attention_stages`` / ``_attention_fwd`` / ``_attention_bwd``, ``_equi_linear_gemm``,
``_block_stages``; ``_fold`` for the folded weights). Every public function has the
signature of its reference in ``hpga_fast.pga`` (functional/layers) and is checked against it in
``tests/kernels/``. Triton is imported only here, never by ``import hpga_fast``.
"""

from ._fold import clear_fold_cache, fold_cache
from ._launch import clear_launch_cache
from .attention import geometric_attention, packed_geometric_attention
from .equi_linear import equi_linear, equi_linear_mixed
from .gated_gelu import gated_gelu
from .geometric_bilinear import geometric_bilinear
from .geometric_product import geometric_product
from .inner_product import inner_product
from .join import join
from .layer_norm import equi_layer_norm, equi_layer_norm_with_skip
from .outer_product import outer_product
from .pgatr_block import pgatr_block

__all__: list[str] = [
    "clear_fold_cache",
    "clear_launch_cache",
    "fold_cache",
    "geometric_attention",
    "equi_linear",
    "equi_layer_norm",
    "equi_layer_norm_with_skip",
    "equi_linear_mixed",
    "gated_gelu",
    "geometric_bilinear",
    "geometric_product",
    "inner_product",
    "join",
    "outer_product",
    "packed_geometric_attention",
    "pgatr_block",
]
