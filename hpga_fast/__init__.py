"""hpga_fast: hPGA-DP with fused Triton kernels for the PGA primitives.

Layering (imports point down only): pga -> kernels (hpga_kernels) -> ops -> nn -> policy ->
train/profile. Heavy optional packages (triton, robosuite, tensorboard) are imported where used.
"""

from hpga_fast.ops import backend, get_backend

__all__ = ["backend", "get_backend"]
__version__ = "0.1.0"
