"""The plan of ``python -m hpga_fast.profile ddp``, checked before any run starts: process
counts, global batches, steps per epoch, the device and threads per process (definitions in
:mod:`hpga_fast.profile.ddp`). Each check raises ``ValueError`` naming the value received."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

import torch

__all__ = [
    "MAX_STEPS_PER_EPOCH",
    "check_devices",
    "global_batches",
    "parse_nprocs",
    "resolve_device",
    "steps_per_epoch",
    "threads_for",
]

log = logging.getLogger(__name__)

MAX_STEPS_PER_EPOCH = 50


def parse_nprocs(text: str) -> tuple[int, ...]:
    """Process counts from ``"1,2,4"``, sorted; N=1 is added when missing (the reference).

    Raises
    ------
    ValueError
        On an empty list, a non-integer, a value below 1 or a repeated value; the message
        quotes ``text``.
    """
    items = [s.strip() for s in str(text).split(",")]
    if not any(items):
        raise ValueError(f"--nprocs={text!r}: give a comma list of process counts, e.g. 1,2")
    out = []
    for s in items:
        try:
            n = int(s)
        except ValueError:
            raise ValueError(f"--nprocs={text!r}: {s!r} is not an integer") from None
        if n < 1:
            raise ValueError(f"--nprocs={text!r}: process counts must be >= 1, got {n}")
        if n in out:
            raise ValueError(f"--nprocs={text!r}: {n} is given twice")
        out.append(n)
    if 1 not in out:
        # Efficiency is defined against the torchrun N=1 run, so it is always measured.
        log.info("--nprocs=%s has no 1: adding the N=1 run the efficiencies refer to", text)
        out.append(1)
    return tuple(sorted(out))


def global_batches(
    nprocs: Sequence[int], batch_per_proc: int, scaling: str = "weak"
) -> dict[int, int]:
    """Global batch of each process count.

    Parameters
    ----------
    nprocs : process counts
    batch_per_proc : rows per process (weak) or the per-process rows at ``max(nprocs)``
        (strong)
    scaling : ``"weak"`` (``N * batch_per_proc``) or ``"strong"``
        (``batch_per_proc * max(nprocs)`` for every N)

    Raises
    ------
    ValueError
        On a non-positive batch, an unknown mode, or a strong-scaling batch that does not
        divide by some N.
    """
    if batch_per_proc < 1:
        raise ValueError(f"--batch-per-proc must be >= 1, got {batch_per_proc}")
    if scaling == "weak":
        return {n: n * batch_per_proc for n in nprocs}
    if scaling != "strong":
        raise ValueError(f"--scaling={scaling!r}: choose 'weak' or 'strong'")
    gb = batch_per_proc * max(nprocs)
    bad = [n for n in nprocs if gb % n]
    if bad:
        raise ValueError(
            f"strong scaling: global batch {gb} (= batch_per_proc {batch_per_proc} x "
            f"{max(nprocs)}) is not divisible by N={bad}; choose process counts that divide "
            f"{max(nprocs)}"
        )
    return {n: gb for n in nprocs}


def steps_per_epoch(steps: int, cap: int = MAX_STEPS_PER_EPOCH) -> int:
    """Largest divisor of ``steps`` that is ``<= min(cap, steps // 2)`` (hence >= 2 epochs).

    Raises
    ------
    ValueError
        When ``steps < 2`` (one epoch would be all warm-up).
    """
    if steps < 2:
        raise ValueError(f"--steps must be >= 2 (the first epoch is warm-up), got {steps}")
    top = max(1, min(cap, steps // 2))
    return next(d for d in range(top, 0, -1) if steps % d == 0)


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when available, else ``cpu``; ``cuda`` without CUDA is an error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device={device!r}: choose auto, cpu or cuda (ranks pick cuda:RANK)")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device=cuda but CUDA is not available")
    return device


def check_devices(nprocs: Sequence[int], device: str) -> str:
    """The resolved device; on CUDA every N must fit the visible GPUs (one per process).

    Raises
    ------
    ValueError
        When ``max(nprocs)`` exceeds ``torch.cuda.device_count()`` on a CUDA device.
    """
    dev = resolve_device(device)
    if dev == "cuda":
        have = torch.cuda.device_count()
        if max(nprocs) > have:
            raise ValueError(
                f"--nprocs asks for {max(nprocs)} processes but only {have} CUDA device(s) are "
                f"visible (one GPU per process); use --nprocs up to {have}"
            )
    return dev


def threads_for(n: int, device: str, cpu_count: int | None = None) -> int | None:
    """OMP threads per child on CPU (the cores split evenly); None on CUDA (env untouched)."""
    if device != "cpu":
        return None
    return max(1, (cpu_count or os.cpu_count() or 1) // n)
