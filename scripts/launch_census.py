"""Count what one P-GATr fwd+bwd launches on the triton backend's CUDA code path, on a CPU.

Runs the Triton kernels in the interpreter (TRITON_INTERPRET=1, the Triton weight fold: the code
path CUDA takes) and counts (a) Triton kernel launches by kernel and (b) the torch (aten) ops issued
around them, by op. On a GPU each of these is a kernel launch (views excepted), so the totals are
what eager mode pays in launch overhead and what a captured graph replays. Diagnostic only: it
measures no time.

    python scripts/launch_census.py [--blocks 2] [--mv 16] [--s 32] [--batch 3] [--items 5]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys

os.environ.setdefault("TRITON_INTERPRET", "1")
os.environ.setdefault("HPGA_AUTOTUNE", "0")

import hpga_kernels._fold  # noqa: E402
import torch  # noqa: E402
import triton.runtime.interpreter as tri_interp  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

import hpga_fast  # noqa: E402
from hpga_fast.nn.layers import PGATr  # noqa: E402

# ops that only re-describe memory: no kernel on a GPU
_VIEWS = {
    "view", "_unsafe_view", "reshape", "expand", "permute", "transpose", "t", "unsqueeze",
    "squeeze", "slice", "select", "as_strided", "alias", "detach", "unflatten", "split",
    "split_with_sizes", "chunk", "unbind", "empty", "empty_strided", "empty_like", "new_empty",
    "new_empty_strided", "lift_fresh", "_reshape_alias", "is_same_size", "sym_size", "numel",
}  # fmt: skip


class _Census(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.torch_ops: collections.Counter[str] = collections.Counter()
        self.triton: collections.Counter[str] = collections.Counter()
        self._in_kernel = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not self._in_kernel:
            name = func.overloadpacket.__name__
            if name not in _VIEWS:
                self.torch_ops[name] += 1
        return func(*args, **(kwargs or {}))


def run(blocks: int, mv: int, s: int, batch: int, items: int) -> _Census:
    """One fwd+bwd of ``PGATr(mv, mv, mv, blocks, s, s, s)`` on (batch, items) tokens."""
    torch.manual_seed(0)
    net = PGATr(mv, mv, mv, blocks, s, s, s)
    x_mv = torch.randn(batch, items, mv, 16, requires_grad=True)
    x_s = torch.randn(batch, items, s, requires_grad=True)
    census = _Census()
    orig_run = tri_interp.InterpretedFunction.run

    def counted_run(self, *args, **kwargs):
        census.triton[self.fn.__name__] += 1
        census._in_kernel += 1
        try:
            return orig_run(self, *args, **kwargs)
        finally:
            census._in_kernel -= 1

    tri_interp.InterpretedFunction.run = counted_run
    try:
        with hpga_fast.backend("triton"), census:
            out_mv, out_s = net(x_mv, x_s)
            (out_mv.square().sum() + out_s.square().sum()).backward()
    finally:
        tri_interp.InterpretedFunction.run = orig_run
    return census


def main(argv: list[str] | None = None) -> int:
    hpga_kernels._fold.FOLD_IMPL = "triton"  # the code path CUDA takes
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--blocks", type=int, default=2)
    p.add_argument("--mv", type=int, default=16)
    p.add_argument("--s", type=int, default=32)
    p.add_argument("--batch", type=int, default=3)
    p.add_argument("--items", type=int, default=5)
    a = p.parse_args(argv)
    c = run(a.blocks, a.mv, a.s, a.batch, a.items)
    print(f"PGATr({a.blocks} blocks, {a.mv} mv + {a.s} s) fwd+bwd on the triton path:")
    print(f"  {sum(c.triton.values())} Triton launches: " + ", ".join(
        f"{n} {k}" for k, n in c.triton.most_common()))  # fmt: skip
    print(f"  {sum(c.torch_ops.values())} torch ops (views excluded): " + ", ".join(
        f"{n} {k}" for k, n in c.torch_ops.most_common()))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
