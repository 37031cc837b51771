"""Data-parallel training on PyTorch's own engine (``torchrun`` + DistributedDataParallel).

``torchrun --nproc_per_node=N -m hpga_fast.train ...`` starts N processes; each reads its place
from the environment torchrun sets (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
``MASTER_PORT``). Without ``WORLD_SIZE`` nothing here creates a process group and every helper
is a no-op, so a plain ``python -m hpga_fast.train`` behaves exactly as before.

Design (why a 2-process run reproduces a 1-process run):

* **One global batch, split.** ``train.batch_size`` is the *global* batch; each of the W ranks
  trains on ``batch_size / W`` rows (:func:`split_batch` raises if it does not divide).
* **Sampler.** Every rank holds the whole (small) training set on its device.
  :class:`DistributedBatchSampler` draws the epoch permutation from ``(seed, epoch)`` on the CPU
  (identical on every rank and identical to the single-process trainer), cuts it into global
  batches (the ragged tail is dropped, as in the single-process trainer), and gives rank r the
  contiguous rows ``[r·b, (r+1)·b)`` of each global batch. So the union of the ranks' rows at
  step i *is* the single-process batch of step i, and each sample is seen once per epoch
  across ranks.
* **Diffusion noise.** Every rank draws the timesteps and noise for the whole global batch from
  the same generator (same seed, advanced identically) and keeps its slice
  (``compute_loss(..., draw_batch=B, draw_offset=r·b)``). The losses are means over the local
  batch, and DDP averages gradients over ranks, so the synchronised gradient equals the
  single-process gradient of the global batch up to floating-point reduction order.
* **What still differs** from a 1-process run: (1) summation order — per-rank partial sums then
  an all-reduce instead of one reduction over the batch (float32, relative differences of
  ~1e-7–1e-6 per step that grow slowly through training); (2) dropout masks — they come from
  each rank's global torch RNG (rank r > 0 is reseeded from ``(seed, r)`` so ranks do not share
  masks), so a network with dropout follows a different but equally distributed noise path.
* **EMA on every rank.** After the all-reduce every rank holds bit-identical gradients, hence
  bit-identical weights after the (deterministic) optimizer step, so every rank updates its EMA
  from the same weights and all EMA copies stay identical — no extra communication, and any
  rank could evaluate. :func:`replicas_in_sync` checks it (the trainer does at checkpoints).
* **Rank 0 only** logs (other ranks at WARNING), evaluates, exports and writes checkpoints and
  metrics; checkpoints end with a barrier. The checkpoint also stores every rank's torch RNG
  state (dropout), gathered before the write.
* **Resume.** Rank 0 reads the checkpoint and broadcasts it, so all ranks load the same state
  even when the ranks do not share a filesystem. Model, optimizer, EMA, sampler and noise
  depend on the global batch only, so a run may resume with another world size; only the
  per-rank dropout RNG streams are then re-derived.

Backends: NCCL when the device is CUDA (one GPU per ``LOCAL_RANK``), gloo on CPU. The
collective timeout defaults to 60 minutes (rank-0 rollout evaluation keeps the others waiting);
``HPGA_DIST_TIMEOUT_MIN`` overrides it.
"""

from __future__ import annotations

import contextlib
import datetime
import gc
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "DistInfo",
    "DistributedBatchSampler",
    "LossModule",
    "all_reduce_mean",
    "barrier",
    "broadcast_object",
    "device_for_rank",
    "env_info",
    "epoch_seed",
    "gather_objects",
    "is_distributed",
    "is_main",
    "load_checkpoint_shared",
    "main_first",
    "process_group",
    "quiet_other_ranks",
    "rank",
    "rank_seed",
    "replicas_in_sync",
    "rng_state",
    "set_rng_state",
    "split_batch",
    "world_size",
    "wrap_ddp",
]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ environment
@dataclass(frozen=True)
class DistInfo:
    """This process's place in a torchrun job (``world_size == 1`` and ``launched`` False alone).

    Attributes
    ----------
    rank, world_size, local_rank : int
    launched : bool
        True when ``WORLD_SIZE`` was set (a torchrun job, even with one process).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    launched: bool = False


def env_info(environ: dict[str, str] | None = None) -> DistInfo:
    """Read ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` as torchrun sets them.

    Parameters
    ----------
    environ : mapping, optional
        Defaults to ``os.environ``.

    Returns
    -------
    DistInfo
        The single-process default when ``WORLD_SIZE`` is unset.

    Raises
    ------
    ValueError
        On malformed or inconsistent values.
    """
    env = os.environ if environ is None else environ
    if "WORLD_SIZE" not in env:
        return DistInfo()
    try:
        ws = int(env["WORLD_SIZE"])
        rk = int(env.get("RANK", "0"))
        lr = int(env.get("LOCAL_RANK", str(rk)))
    except ValueError as e:
        raise ValueError(f"malformed torchrun environment (RANK/WORLD_SIZE/LOCAL_RANK): {e}") from e
    if ws < 1 or not 0 <= rk < ws or lr < 0:
        raise ValueError(f"inconsistent torchrun environment: RANK={rk} WORLD_SIZE={ws}")
    return DistInfo(rank=rk, world_size=ws, local_rank=lr, launched=True)


def is_distributed() -> bool:
    """True inside an initialised process group."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def rank() -> int:
    return torch.distributed.get_rank() if is_distributed() else 0


def world_size() -> int:
    return torch.distributed.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    """Rank 0 (or a single process): the one that logs, evaluates and writes files."""
    return rank() == 0


def device_for_rank(device: torch.device, info: DistInfo | None = None) -> torch.device:
    """The device this rank trains on: ``cuda:LOCAL_RANK`` for a CUDA device, else unchanged.

    Parameters
    ----------
    device : torch.device
        The configured device (``cfg.device`` resolved).
    info : DistInfo, optional
        Defaults to :func:`env_info`.
    """
    info = env_info() if info is None else info
    if not info.launched or device.type != "cuda":
        return device
    n = torch.cuda.device_count()
    if info.local_rank >= n:
        raise ValueError(
            f"LOCAL_RANK={info.local_rank} but only {n} CUDA device(s) are visible: start at "
            "most one process per GPU (torchrun --nproc_per_node)"
        )
    if device.index is not None and device.index != info.local_rank:
        log.warning("device %s ignored under torchrun: rank uses cuda:%d", device, info.local_rank)
    return torch.device("cuda", info.local_rank)


def _timeout() -> datetime.timedelta:
    text = os.environ.get("HPGA_DIST_TIMEOUT_MIN", "60")
    try:
        minutes = float(text)
    except ValueError:
        minutes = float("nan")
    if not 0 < minutes < 1e6:
        raise ValueError(f"HPGA_DIST_TIMEOUT_MIN must be minutes in (0, 1e6), got {text!r}")
    return datetime.timedelta(minutes=minutes)


@contextlib.contextmanager
def process_group(device: torch.device) -> Iterator[DistInfo]:
    """Join the torchrun job for the duration of the block (no-op without ``WORLD_SIZE``).

    NCCL for a CUDA ``device`` (which must already be this rank's, see
    :func:`device_for_rank`), gloo otherwise. A group that already exists (created by the
    caller) is used as is and left alone on exit; one created here is destroyed on exit, after
    a garbage collection: drop every reference to DDP-wrapped modules inside the block.

    Yields
    ------
    DistInfo
    """
    info = env_info()
    if not info.launched:
        yield info
        return
    if is_distributed():
        yield info
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.distributed.init_process_group(backend=backend, timeout=_timeout())
    log.info(
        "rank %d/%d (local %d) joined a %s process group on %s",
        info.rank,
        info.world_size,
        info.local_rank,
        backend,
        device,
    )
    failed = True
    try:
        yield info
        failed = False
    finally:
        # DistributedDataParallel holds the group inside reference cycles, so the caller's
        # dropped trainer is freed only by the collector, and destroy_process_group frees the
        # group only once nothing holds it. Left to the collector, gloo's group can be freed
        # during interpreter shutdown and abort there (SIGABRT, "terminate called without an
        # active exception", twice in fresh-clone CI runs); collect while both ranks are up
        gc.collect()
        if not failed:
            # destroy_process_group is collective: a rank that destroys while another still
            # works (rank 0 exports after the last barrier) can abort in gloo's teardown
            # ("terminate called without an active exception", seen once on a loaded 2-core
            # CI box); on the failure path no barrier, which the failed peer would never reach
            torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def quiet_other_ranks() -> None:
    """Raise the root logger to WARNING on ranks other than 0 (rank-0-only INFO logs)."""
    if env_info().rank != 0:
        logging.getLogger().setLevel(logging.WARNING)


# ------------------------------------------------------------------------------ collectives
def barrier() -> None:
    """Wait for every rank (no-op in a single process)."""
    if not is_distributed():
        return
    if torch.distributed.get_backend() == "nccl":
        torch.distributed.barrier(device_ids=[torch.cuda.current_device()])
    else:
        torch.distributed.barrier()


def all_reduce_mean(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Mean over ranks of scalar tensors, in one all-reduce (identity in a single process).

    Parameters
    ----------
    values : dict of 0-d tensors (on the rank's device)

    Returns
    -------
    dict of 0-d float32 tensors, same keys.
    """
    if not is_distributed() or not values:
        return values
    keys = list(values)
    flat = torch.stack([values[k].detach().float().reshape(()) for k in keys])
    torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
    flat /= world_size()
    return {k: flat[i] for i, k in enumerate(keys)}


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """``obj`` from rank ``src`` on every rank (picklable objects; identity in one process)."""
    if not is_distributed():
        return obj
    box = [obj if rank() == src else None]
    torch.distributed.broadcast_object_list(box, src=src)
    return box[0]


def gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order, on every rank (``[obj]`` in one process)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    torch.distributed.all_gather_object(out, obj)
    return out


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Rank 0 runs the block first (e.g. generating missing demos), the others after it."""
    if is_main():
        yield
        barrier()
    else:
        barrier()
        yield


def load_checkpoint_shared(path: Path) -> dict | None:
    """The checkpoint at ``path`` as read by rank 0 and broadcast to all (None if missing).

    All ranks get the same state even without a shared filesystem; in a single process this is
    ``torch.load(path, map_location="cpu")``.
    """
    state = None
    if is_main() and Path(path).exists():
        state = torch.load(path, map_location="cpu", weights_only=False)
    return broadcast_object(state)


def replicas_in_sync(modules: list[nn.Module]) -> tuple[bool, float]:
    """Whether the parameters and buffers of ``modules`` are bit-identical on every rank.

    Compares every rank's tensors with rank 0's (a broadcast per tensor; meant for checkpoints
    and tests, not for every step).

    Returns
    -------
    (bool, float)
        In sync, and the largest absolute difference to rank 0 over all ranks.
    """
    if not is_distributed():
        return True, 0.0
    worst = torch.zeros((), dtype=torch.float64)
    for m in modules:
        for t in list(m.parameters()) + list(m.buffers()):
            if t.numel() == 0:
                continue
            ref = t.detach().clone()
            torch.distributed.broadcast(ref, src=0)
            if t.is_floating_point():
                d = (t.detach().double() - ref.double()).abs().max().cpu()
            else:
                d = (t.detach() != ref).any().double().cpu()
            worst = torch.maximum(worst, d)
    w = worst.to(_comm_device())
    torch.distributed.all_reduce(w, op=torch.distributed.ReduceOp.MAX)
    diff = float(w)
    return diff == 0.0, diff


def _comm_device() -> torch.device:
    if is_distributed() and torch.distributed.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


# ------------------------------------------------------------------------------ batches
def split_batch(global_batch_size: int, n_ranks: int) -> int:
    """Per-rank batch size of a global batch.

    Raises
    ------
    ValueError
        When ``global_batch_size`` is not a positive multiple of ``n_ranks``.
    """
    if n_ranks < 1:
        raise ValueError(f"world size must be >= 1, got {n_ranks}")
    if global_batch_size < n_ranks or global_batch_size % n_ranks:
        raise ValueError(
            f"global batch size {global_batch_size} (train.batch_size, capped at the dataset "
            f"size) is not divisible by the world size {n_ranks}: choose train.batch_size as a "
            f"multiple of {n_ranks} (e.g. {max(n_ranks, global_batch_size // n_ranks * n_ranks)})"
        )
    return global_batch_size // n_ranks


def epoch_seed(seed: int, epoch: int) -> int:
    """Seed of the epoch's shuffle: depends on (seed, epoch) only (resume sees the same order)."""
    return (seed * 1_000_003 + epoch * 7919 + 12345) % (2**63 - 1)


def rank_seed(seed: int, r: int) -> int:
    """Seed of rank r's global torch RNG (dropout) for r > 0; rank 0 keeps the run's seed."""
    return (seed * 2_654_435_761 + r * 97_531 + 1) % (2**63 - 1)


class DistributedBatchSampler:
    """Per-rank index batches over a preloaded dataset of ``n`` samples.

    Parameters
    ----------
    n : int
        Dataset size.
    global_batch_size : int
        Rows per optimisation step over all ranks.
    seed : int
        Run seed; the epoch permutation is ``randperm(n)`` from ``epoch_seed(seed, epoch)``.
    rank, world_size : int
        This rank and the number of ranks (0 and 1: the single-process trainer's batches).
    max_steps : int
        Cap on steps per epoch (0: all full global batches).
    device : torch.device
        Where the index tensors live (the dataset's device).

    Attributes
    ----------
    local_batch_size, steps_per_epoch : int
    """

    def __init__(
        self,
        n: int,
        global_batch_size: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        max_steps: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if n < 1:
            raise ValueError(f"empty dataset (n={n})")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.n = int(n)
        self.global_batch_size = int(global_batch_size)
        self.local_batch_size = split_batch(self.global_batch_size, world_size)
        if self.global_batch_size > self.n:
            raise ValueError(f"global batch {global_batch_size} exceeds the dataset size {n}")
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.device = torch.device(device)
        steps = self.n // self.global_batch_size  # the ragged tail is dropped: fixed shapes
        if max_steps:
            steps = min(steps, max_steps)
        self.steps_per_epoch = max(1, steps)

    def permutation(self, epoch: int) -> torch.Tensor:
        """The epoch's permutation of ``range(n)`` (identical on every rank), on ``device``."""
        g = torch.Generator().manual_seed(epoch_seed(self.seed, epoch))
        return torch.randperm(self.n, generator=g).to(self.device)

    @property
    def local_offset(self) -> int:
        """First row of this rank's slice inside each global batch."""
        return self.rank * self.local_batch_size

    def batches(self, epoch: int) -> Iterator[torch.Tensor]:
        """This rank's index tensors ``(local_batch_size,)`` for each step of ``epoch``."""
        perm = self.permutation(epoch)
        gb, lo, lb = self.global_batch_size, self.local_offset, self.local_batch_size
        for i in range(self.steps_per_epoch):
            yield perm[i * gb + lo : i * gb + lo + lb]

    def __len__(self) -> int:
        return self.steps_per_epoch


# ------------------------------------------------------------------------------ DDP
class LossModule(nn.Module):
    """``forward`` = ``policy.compute_loss``, so that DistributedDataParallel sees the step.

    DDP prepares its gradient all-reduce inside ``forward``; the policy's training entry point
    is ``compute_loss``, hence this thin wrapper (the parameters are the policy's own).
    """

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor], **kwargs: Any):
        return self.policy.compute_loss(batch, **kwargs)


def wrap_ddp(policy: nn.Module, device: torch.device) -> nn.Module:
    """The policy's loss under DistributedDataParallel (call inside a process group).

    ``find_unused_parameters=True``: the decoder only sees the rows inside the η mask, so on a
    given rank and step it may receive no gradient. Buffers are not broadcast each step: every
    rank fits the normalizer on the same full training set, and the constructor already
    broadcasts rank 0's parameters and buffers once.
    """
    if not is_distributed():
        raise RuntimeError("wrap_ddp needs an initialised process group")
    ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(
        LossModule(policy),
        device_ids=ids,
        output_device=ids[0] if ids else None,
        broadcast_buffers=False,
        find_unused_parameters=True,
    )


# ------------------------------------------------------------------------------ RNG
def rng_state(device: torch.device) -> dict[str, torch.Tensor | None]:
    """This rank's global torch RNG state (CPU, and the rank's CUDA device if any)."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
    }


def set_rng_state(state: dict[str, torch.Tensor | None], device: torch.device) -> None:
    """Restore a state from :func:`rng_state`."""
    torch.set_rng_state(state["torch"].cpu())
    if state.get("cuda") is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)
