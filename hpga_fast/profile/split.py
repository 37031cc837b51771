"""The per-region split of a training step: marks stamped by module hooks, resolved to ms.

Forward regions come from module forward pre/post hooks, backward regions from
``register_full_backward_pre_hook`` / ``register_full_backward_hook`` on ``policy.encoder``,
``policy.denoiser`` and ``policy.decoder``. Each interval between two consecutive marks of a step
is charged to the region opened by the first of them, so the regions sum exactly to the step
total.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator
from typing import Any

import torch

from hpga_fast.profile.common import tensors

__all__ = ["MODULES", "SplitRecorder", "split_hooks"]

MODULES = ("encoder", "denoiser", "decoder")


class SplitRecorder:
    """Timeline of marks within training steps; every interval is charged to a region.

    ``mark(region)`` stamps "from now on, time belongs to ``region``". A step is the sequence of
    marks between :meth:`begin` and :meth:`end`; the last mark only closes the previous region.

    Parameters
    ----------
    cuda : bool
        Stamp with CUDA events (device timeline) instead of ``time.perf_counter``.
    """

    def __init__(self, cuda: bool) -> None:
        self.cuda = cuda
        self.active = False
        self._marks: list[tuple[str, Any]] = []
        self._steps: list[list[tuple[str, Any]]] = []

    def _stamp(self) -> Any:
        if self.cuda:
            ev = torch.cuda.Event(enable_timing=True)
            ev.record()
            return ev
        return time.perf_counter()

    def begin(self, region: str) -> None:
        self._marks = []
        self.active = True
        self.mark(region)

    def mark(self, region: str) -> None:
        if self.active:
            self._marks.append((region, self._stamp()))

    def end(self) -> None:
        self.mark("<end>")
        self.active = False
        self._steps.append(self._marks)
        self._marks = []

    def resolve(self) -> list[dict[str, float]]:
        """Per-step ``{region: ms}`` (plus ``"total"``) of every finished step; then clears."""
        if self.cuda:
            torch.cuda.synchronize()
        out = []
        for marks in self._steps:
            regions: dict[str, float] = {}
            for (reg, a), (_, b) in zip(marks[:-1], marks[1:], strict=True):
                ms = a.elapsed_time(b) if self.cuda else (b - a) * 1e3
                regions[reg] = regions.get(reg, 0.0) + ms
            first, last = marks[0][1], marks[-1][1]
            regions["total"] = first.elapsed_time(last) if self.cuda else (last - first) * 1e3
            out.append(regions)
        self._steps = []
        return out


@contextlib.contextmanager
def split_hooks(policy: torch.nn.Module, rec: SplitRecorder) -> Iterator[list[str]]:
    """Install forward/backward hooks on the policy's encoder/denoiser/decoder.

    Yields the names of the hooked modules; removes the hooks on exit.
    """
    handles = []
    names = []
    no_input_grad: dict[str, bool] = {}
    for name in MODULES:
        mod = getattr(policy, name, None)
        if mod is None:
            continue
        names.append(name)

        def fwd_pre(_m, args, kwargs, name=name):
            no_input_grad[name] = not any(t.requires_grad for t in tensors([args, kwargs]))
            rec.mark(f"{name}_fwd")

        def fwd_post(_m, _args, _out, name=name):
            rec.mark("other_fwd")

        def bwd_pre(_m, _grad_out, name=name):
            rec.mark(f"{name}_bwd")

        def bwd_post(_m, _grad_in, _grad_out, name=name):
            # Without input grads the hook fires before the module's backward: keep its region
            # open until the next mark (the module's backward is the last work before it).
            if not no_input_grad.get(name, False):
                rec.mark("other_bwd")

        handles += [
            mod.register_forward_pre_hook(fwd_pre, with_kwargs=True),
            mod.register_forward_hook(fwd_post),
            mod.register_full_backward_pre_hook(bwd_pre),
            mod.register_full_backward_hook(bwd_post),
        ]
    try:
        with warnings.catch_warnings():
            # Expected for modules whose inputs need no grad (handled in bwd_post above).
            warnings.filterwarnings("ignore", message="Full backward hook is firing")
            yield names
    finally:
        for h in handles:
            h.remove()
