"""Train a diffusion policy: ``python -m hpga_fast.train [--key=value ...]``.

Flags are LeRobot-style dotted keys into :class:`hpga_fast.config.Config`::

    python -m hpga_fast.train --task=stack --network=hpga_u --train.epochs=30 \\
        --data.path=data/stack.hdf5 --out_dir=runs/stack_hpga_u --device=cuda --backend=triton
    python -m hpga_fast.train --preset=stack_hpga_u          # configs/stack_hpga_u.yaml
    python -m hpga_fast.train --config=my.yaml --seed=1
    python -m hpga_fast.train --out_dir=runs/x --resume      # continue a killed run
    python -m hpga_fast.train --out_dir=runs/x --overwrite   # replace the run in runs/x

With no arguments: Lift, a small hPGA-U, demos generated if missing, train, evaluate (CPU).

A non-empty ``out_dir`` is refused unless ``--resume`` (continue it: the checkpoint's config
wins; ``train.epochs``, ``eval.*``, logging, checkpoint and export cadence may change, anything
else that differs is refused) or ``--overwrite``. ``train.lock`` marks a run directory in use.
Mistakes in the request (flags, files, run directory) print one line and exit 2; a non-finite
loss or gradient norm stops training (exit 1) and keeps the last good checkpoint and exports.

Outputs in ``out_dir``: ``config.yaml``, ``checkpoint.pt`` (atomic, every
``train.checkpoint_every`` epochs), ``metrics.jsonl`` (one line per epoch: loss terms, MET,
wall times, success when evaluated), ``intervals.jsonl`` (one line per log interval: loss
terms, lr, ms/step, samples/s), ``export/`` (EMA weights: ``config.json`` + ``model.safetensors``,
:meth:`DiffusionPolicy.save_pretrained`),
``eval.json`` (final rollouts), ``tb/`` (tensorboard, when installed).

MET (paper): mean per-epoch time of forward + backward + optimizer step only — batch indexing,
EMA, logging and evaluation excluded — timed with CUDA events on GPU and ``perf_counter`` on CPU.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import logging
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hpga_fast import distributed as ddp
from hpga_fast.cli import UserError, exit_on_sigterm, run_child, run_cli
from hpga_fast.config import Config, from_dict, given_keys, load_config
from hpga_fast.graphstep import CapturedStep, capturable_adamw
from hpga_fast.ops import set_fp32_precision
from hpga_fast.policy.ema import EMA
from hpga_fast.policy.normalizer import ACTION_KEYS, OBS_KEYS
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.rundir import open_run_dir, resume_config

__all__ = [
    "main",
    "train",
    "Trainer",
    "synthetic_tensors",
    "load_training_tensors",
    "resolve_device",
    "export_checkpoint",
    "load_checkpoint_file",
    "NonFiniteLoss",
]

log = logging.getLogger("hpga_fast.train")
DATA_KEYS = OBS_KEYS + ACTION_KEYS


# ------------------------------------------------------------------------------ helpers
def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


def _backend_ctx(name: str):
    """``hpga_fast.backend(name)``; "auto" leaves the library's default in place."""
    if name == "auto":
        return contextlib.nullcontext()
    import hpga_fast

    return hpga_fast.backend(name)


def _epoch_seed(seed: int, epoch: int) -> int:
    # Shuffling order depends on (seed, epoch) only, so a resumed run sees the same batches.
    return ddp.epoch_seed(seed, epoch)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:  # interrupted mid-write: no half file left beside the checkpoint
        tmp.unlink(missing_ok=True)
        raise


CHECKPOINT_KEYS = ("config", "layout", "epoch", "step", "model", "optimizer", "scheduler")


def load_checkpoint_file(path: str | Path, map_location: Any = "cpu") -> dict:
    """``torch.load`` of a trainer checkpoint; a missing, truncated or foreign file is a
    :class:`~hpga_fast.cli.UserError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"no checkpoint at {str(path)!r}")
    try:
        st = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - whatever torch.load hits, the file is unreadable
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise UserError(
            f"checkpoint {str(path)!r} cannot be read ({type(e).__name__}: {first}); it is "
            "truncated or not a checkpoint.pt of hpga_fast.train"
        ) from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(st, dict) or k not in st]
    if missing:
        raise UserError(
            f"checkpoint {str(path)!r} lacks {missing}: not a checkpoint.pt of hpga_fast.train"
        )
    return st


class NonFiniteLoss(RuntimeError):
    """Training met a NaN/Inf loss or gradient norm; nothing was saved after it."""


def synthetic_tensors(
    layout: TokenLayout, n: int, obs_horizon: int, pred_horizon: int, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Random but smooth samples in the SequenceDataset format (tests, robosuite-free runs).

    Returns dict of float32 tensors with leading dim ``n``: observation keys ``(n, H_o, ...)``
    and action keys ``(n, H_p, ...)``. Actions continue the end-effector position, so there is a
    learnable relation between observation and action.
    """
    g = torch.Generator().manual_seed(seed)
    T = obs_horizon + pred_horizon
    start = torch.rand(n, 1, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.0, 0.8])
    vel = (torch.rand(n, 1, 3, generator=g) - 0.5) * 0.02
    traj = start + vel * torch.arange(T).view(1, T, 1)
    q = torch.nn.functional.normalize(
        torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.1 * torch.randn(n, 1, 4, generator=g), dim=-1
    ).expand(n, T, 4)
    grip = torch.sign(vel[..., :1]).expand(n, T, 1)
    obj = start[:, :, None, :] + 0.05 * torch.randn(n, 1, layout.n_obj, 3, generator=g)
    oq = torch.nn.functional.normalize(torch.randn(n, 1, layout.n_obj, 4, generator=g), dim=-1)
    ho = obs_horizon
    return {
        "eef_pos": traj[:, :ho].contiguous(),
        "eef_quat": q[:, :ho].contiguous(),
        "gripper": torch.cat([grip, -grip], -1)[:, :ho].mul(0.04).contiguous(),
        "obj_pos": obj.expand(n, ho, layout.n_obj, 3).contiguous(),
        "obj_quat": oq.expand(n, ho, layout.n_obj, 4).contiguous(),
        "scalars": torch.rand(n, 1, layout.n_scalars, generator=g).expand(n, ho, -1).contiguous(),
        "action_pos": traj[:, ho - 1 : ho - 1 + pred_horizon].contiguous(),
        "action_quat": q[:, :pred_horizon].contiguous(),
        "action_grip": grip[:, :pred_horizon].contiguous(),
    }


def _generate_demos(cfg: Config, path: Path) -> None:
    """Run the demo generator (``python -m hpga_fast.data.generate``) as a child process.

    It writes to a temp name and renames when done, so an interrupted generation leaves no file
    at ``path``; Ctrl-C or SIGTERM to this process terminates the generator, which terminates
    its workers.
    """
    from hpga_fast.data.generate import default_recipe

    if not robosuite_available():
        raise UserError(
            f"dataset {str(path)!r} not found, and generating it needs robosuite (pip install "
            "-e '.[sim]'); or train on --data.synthetic=true"
        )
    # the generator's own default (count, style, source); only the count is passed on
    episodes = cfg.data.episodes or default_recipe(cfg.task).episodes
    cmd = [
        sys.executable,
        "-m",
        "hpga_fast.data.generate",
        f"--task={cfg.task}",
        f"--episodes={episodes}",
        f"--seed={cfg.seed}",
        f"--out={path}",
        f"--workers={cfg.data.generate_workers}",
    ]
    log.info("demos not found at %s: generating %d with %s", path, episodes, " ".join(cmd[1:]))
    t0 = time.perf_counter()
    rc = run_child(cmd)
    if rc == 2:  # the generator refused its arguments (logged above)
        raise UserError(f"demo generation for {str(path)!r} refused its arguments (see above)")
    if rc != 0:
        raise RuntimeError(f"demo generation for {str(path)!r} failed with exit code {rc}")
    log.info("generated demos in %.1f s", time.perf_counter() - t0)


def _data_path(cfg: Config) -> Path:
    """The demo file to train on, generated first where that is allowed (``data.generate``)."""
    path = cfg.resolved_data_path()
    if path.exists():
        return path
    gen = cfg.data.generate
    at_default = path == cfg.default_data_path()
    if gen or (gen is None and at_default):
        _generate_demos(cfg, path)
        return path
    if gen is False:
        raise UserError(f"dataset {str(path)!r} not found and data.generate is false")
    raise UserError(
        f"dataset {str(path)!r} (--data.path) not found; demos are generated only at the "
        f"task's default path {str(cfg.default_data_path())!r} or with --data.generate=true"
    )


def load_training_tensors(cfg: Config) -> tuple[dict[str, torch.Tensor], TokenLayout]:
    """The whole training set as stacked CPU tensors, plus the task's token layout.

    Real data: read the hdf5 (generated first if missing and allowed: only at the task's default
    path unless ``data.generate=true``), check it against the task, build the SequenceDataset
    and stack every sample once — 200 demos × ~150 steps fit in memory many times over, and
    indexing preloaded device tensors is much faster than a multi-worker DataLoader.
    """
    if cfg.data.synthetic:
        from hpga_fast.envs import TASKS

        spec = TASKS[cfg.task]
        layout = TokenLayout(n_obj=len(spec.objects), n_scalars=len(spec.extra_scalars))
        n = cfg.data.synthetic_episodes * 100
        data = synthetic_tensors(
            layout, n, cfg.data.obs_horizon, cfg.data.pred_horizon, seed=cfg.seed
        )
        return data, layout
    from hpga_fast.data.checks import check_demo_file
    from hpga_fast.data.dataset import SequenceDataset
    from hpga_fast.data.hdf5 import read_demos

    path = _data_path(cfg)
    try:
        check_demo_file(path, cfg.task)  # task, keys, object vector, action convention
        demos = read_demos(path, task=cfg.task)
    except ValueError as e:  # each names the file (and demo and key)
        raise UserError(str(e)) from None
    if cfg.data.condition == "6d":
        demos = _estimated_pose_demos(demos)
    ds = SequenceDataset(
        demos,
        obs_horizon=cfg.data.obs_horizon,
        pred_horizon=cfg.data.pred_horizon,
        action_horizon=cfg.data.action_horizon,
        split=cfg.data.split,
    )
    data = _stack_dataset(ds)
    layout = TokenLayout(
        n_obj=int(data["obj_pos"].shape[2]),
        n_grip=int(data["gripper"].shape[-1]),
        n_scalars=int(data["scalars"].shape[-1]),
    )
    log.info("loaded %d demos from %s: %d training samples", len(demos), path, len(ds))
    return data, layout


def _estimated_pose_demos(demos: list) -> list:
    """The "6d" condition: each demo's object poses as the pose-noise model estimates them
    (demo ``i`` seeded ``DEMO_NOISE_SEED_OFFSET + i``: the same errors in every run)."""
    from hpga_fast.envs.noise import DEMO_NOISE_SEED_OFFSET, estimate_demo_poses

    out = [
        dataclasses.replace(d, obs=estimate_demo_poses(d.obs, DEMO_NOISE_SEED_OFFSET + i))
        for i, d in enumerate(demos)
    ]
    log.info("data.condition=6d: object poses of %d demos replaced by estimates", len(out))
    return out


def _stack_dataset(ds) -> dict[str, torch.Tensor]:
    """All samples of a SequenceDataset as stacked tensors ``(N, horizon, ...)``."""
    if hasattr(ds, "arrays") and hasattr(ds, "indices"):
        # Vectorised: gather every window from the concatenated arrays in one indexing op.
        idx = np.stack([ds.indices(i) for i in range(len(ds))])  # (N, H_p)
        ho = ds.obs_horizon
        out = {}
        for k in DATA_KEYS:
            rows = idx[:, :ho] if k in OBS_KEYS else idx
            out[k] = torch.from_numpy(np.ascontiguousarray(ds.arrays[k][rows], dtype=np.float32))
        return out
    items = [ds[i] for i in range(len(ds))]
    return {
        k: torch.stack([torch.as_tensor(it[k], dtype=torch.float32) for it in items])
        for k in DATA_KEYS
    }


def _lr_lambda(warmup: int, total: int, kind: str):
    def f(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        if kind == "constant":
            return 1.0
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return f


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on matrices / conv kernels only; none on biases, norms, position tables."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.dim() < 2 or name.endswith("pos") or "norm" in name or "ln" in name.split("."):
            no_decay.append(p)
        else:
            decay.append(p)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


class _Timer:
    """Accumulates the compute time of training steps (CUDA events on GPU, perf_counter on CPU)."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.pairs: list[tuple[Any, Any]] = []
        self.cpu_total = 0.0
        self._t0 = 0.0
        self._ev0 = None

    def start(self) -> None:
        if self.cuda:
            self._ev0 = torch.cuda.Event(enable_timing=True)
            self._ev0.record()
        else:
            self._t0 = time.perf_counter()

    def stop(self) -> None:
        if self.cuda:
            ev1 = torch.cuda.Event(enable_timing=True)
            ev1.record()
            self.pairs.append((self._ev0, ev1))
        else:
            self.cpu_total += time.perf_counter() - self._t0

    def total_s(self) -> float:
        """Seconds accumulated so far (synchronises the GPU) and reset."""
        if self.cuda:
            torch.cuda.synchronize()
            tot = sum(a.elapsed_time(b) for a, b in self.pairs) / 1000.0
            self.pairs.clear()
            return tot
        tot, self.cpu_total = self.cpu_total, 0.0
        return tot


class _TB:
    """Optional tensorboard writer: a no-op when the package is missing or disabled."""

    def __init__(self, log_dir: Path, enabled: bool) -> None:
        self.w = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception as e:  # tensorboard not installed
            log.info("tensorboard not available (%s); scalars go to metrics.jsonl only", e)
            return
        self.w = SummaryWriter(str(log_dir))

    def scalar(self, tag: str, value: float, step: int) -> None:
        if self.w is not None:
            self.w.add_scalar(tag, value, step)

    def close(self) -> None:
        if self.w is not None:
            self.w.close()


def robosuite_available() -> bool:
    return importlib.util.find_spec("robosuite") is not None


# ------------------------------------------------------------------------------ trainer
class Trainer:
    """Owns model, EMA, optimizer, scheduler and RNG state of one run.

    Parameters
    ----------
    cfg : Config
    data : dict of CPU tensors ``(N, ...)`` (see :func:`load_training_tensors`)
    layout : TokenLayout
    """

    def __init__(self, cfg: Config, data: dict[str, torch.Tensor], layout: TokenLayout) -> None:
        self.cfg = cfg
        self.layout = layout
        self.device = ddp.device_for_rank(resolve_device(cfg.device))  # cuda:LOCAL_RANK in DDP
        self.out_dir = cfg.resolved_out_dir()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if cfg.cpu_threads and self.device.type == "cpu":
            torch.set_num_threads(cfg.cpu_threads)
        _seed_everything(cfg.seed)
        set_fp32_precision(cfg.train.fp32_precision)
        self.data = {k: v.to(self.device) for k, v in data.items()}
        self.n = int(self.data["eef_pos"].shape[0])
        self.policy = DiffusionPolicy(cfg, layout).to(self.device)
        self.policy.fit_normalizer(self.data)
        counts = self.policy.parameter_counts()
        log.info(
            "network %s: %s parameters (%s)",
            cfg.network,
            f"{counts['total']:,}",
            ", ".join(f"{k} {v:,}" for k, v in counts.items() if k != "total"),
        )
        self.param_counts = counts
        t = cfg.train
        bs = min(t.batch_size, self.n)
        self.batch_size = bs  # global batch: split over the ranks under torchrun
        self.rank, self.world_size = ddp.rank(), ddp.world_size()
        # Drops the ragged last batch (fixed shapes, CUDA graphs later); shards under DDP.
        self.sampler = ddp.DistributedBatchSampler(
            self.n, bs, cfg.seed, self.rank, self.world_size, t.max_steps_per_epoch, self.device
        )
        self.local_batch_size = self.sampler.local_batch_size
        self.steps_per_epoch = self.sampler.steps_per_epoch
        self.total_steps = self.steps_per_epoch * t.epochs
        self.cuda_graph = t.cuda_graph
        if self.cuda_graph:
            if self.device.type != "cuda":
                raise UserError(
                    f"train.cuda_graph=true needs a CUDA device, got device {str(self.device)!r}"
                )
            if ddp.is_distributed():
                raise UserError("train.cuda_graph=true is not supported under torchrun yet")
            if cfg.diffusion.decode_masked_only:
                # Decoding only the masked rows has a data-dependent shape (and a host sync); a
                # fixed number of rows, masked first, weighted 0/1, gives the same loss with
                # fixed shapes (diffusion.decode_cap_sigma).
                log.info(
                    "train.cuda_graph: using diffusion.decode_masked_only=false (same loss; "
                    "decoding %d of %d rows)",
                    self.policy.decoder_rows(t.batch_size),
                    t.batch_size,
                )
                cfg.diffusion.decode_masked_only = False
                self.policy.cfg.diffusion.decode_masked_only = False
            self.optimizer = capturable_adamw(
                _param_groups(self.policy, t.weight_decay), t.lr, t.betas, self.device
            )
        else:
            fused = self.device.type == "cuda"
            self.optimizer = torch.optim.AdamW(
                _param_groups(self.policy, t.weight_decay),
                lr=t.lr,
                betas=tuple(t.betas),
                **({"fused": True} if fused else {}),
            )
        self._captured: CapturedStep | None = None
        # one JSON line per log interval (the loss curve at log_every resolution); set by train()
        self.interval_log: Path | None = None
        self._graph_lrs: list[torch.Tensor] = []  # set when the step is first captured
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, _lr_lambda(t.warmup_steps, self.total_steps, t.lr_schedule)
        )
        self.ema = EMA(self.policy, power=t.ema_power, max_value=t.ema_max) if t.ema else None
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed + 1)
        self.epoch = 0  # epochs completed
        self.step = 0
        self.saved_at: tuple[int, int] | None = None  # (epoch, step) of the last checkpoint
        self.train_time_s = 0.0  # cumulative MET-style compute time
        self.amp = t.amp == "bf16"
        self._loss_fn = self.policy.compute_loss
        self._draw: dict[str, int] = {}  # DDP: noise drawn for the global batch, rank's slice
        if ddp.is_distributed():
            self._loss_fn = ddp.wrap_ddp(self.policy, self.device)
            self._draw = {"draw_batch": bs, "draw_offset": self.sampler.local_offset}
            if self.rank > 0:  # own dropout stream per rank (weights already initialised)
                torch.manual_seed(ddp.rank_seed(cfg.seed, self.rank))
            log.info(
                "data parallel: %d ranks x batch %d = global batch %d",
                self.world_size,
                self.local_batch_size,
                bs,
            )
        if t.compile:
            self._loss_fn = torch.compile(self._loss_fn)

    # -------------------------------------------------------------- checkpoints
    @property
    def ckpt_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    def state_dict(self) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "layout": vars(self.layout) if hasattr(self.layout, "__dict__") else None,
            "epoch": self.epoch,
            "step": self.step,
            "train_time_s": self.train_time_s,
            "model": self.policy.state_dict(),
            "ema": self.ema.state_dict() if self.ema else None,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "gen": self.gen.get_state(),
            "rng_torch": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "rng_numpy": np.random.get_state(),  # noqa: NPY002
            "rng_python": random.getstate(),
        }

    def save_checkpoint(self) -> None:
        """Write the checkpoint (rank 0 only); under DDP every rank must call it."""
        rng_ranks = ddp.gather_objects(ddp.rng_state(self.device))  # collective
        if ddp.is_distributed():
            ok, diff = ddp.replicas_in_sync([self.eval_model(), self.policy])
            if not ok:
                log.warning("rank %d: replicas differ from rank 0 by %.3g", self.rank, diff)
        if ddp.is_main():
            st = self.state_dict()
            st["rng_ranks"] = rng_ranks
            st["distributed"] = {"world_size": self.world_size, "rank": self.rank}
            _atomic_torch_save(st, self.ckpt_path)
        self.saved_at = (self.epoch, self.step)
        ddp.barrier()

    def load_checkpoint(self, path: Path | None = None, state: dict | None = None) -> None:
        st = state
        if st is None:
            st = load_checkpoint_file(path or self.ckpt_path, map_location=self.device)
        self.policy.load_state_dict(st["model"])
        if self.ema and st["ema"]:
            self.ema.load_state_dict(st["ema"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.gen.set_state(st["gen"].cpu() if self.device.type == "cpu" else st["gen"].cpu())
        torch.set_rng_state(st["rng_torch"].cpu())
        if st["rng_cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in st["rng_cuda"]])
        np.random.set_state(st["rng_numpy"])  # noqa: NPY002
        random.setstate(st["rng_python"])
        if self.rank > 0:  # this rank's dropout stream (re-derived if the world size changed)
            ranks = st.get("rng_ranks") or []
            if len(ranks) == self.world_size:
                ddp.set_rng_state(ranks[self.rank], self.device)
            else:
                torch.manual_seed(ddp.rank_seed(self.cfg.seed + int(st["step"]), self.rank))
        self.epoch, self.step = int(st["epoch"]), int(st["step"])
        self.saved_at = (self.epoch, self.step)
        self.train_time_s = float(st["train_time_s"])
        log.info(
            "resumed from %s at epoch %d (step %d)", path or self.ckpt_path, self.epoch, self.step
        )

    def eval_model(self) -> DiffusionPolicy:
        return self.ema.model if self.ema else self.policy

    def export(self, sub: str = "export") -> Path:
        d = self.out_dir / sub
        _write_export(self.eval_model(), d, self.epoch, self.step, self.ema is not None)
        return d

    # ------------------------------------------------------------------- loop
    def _batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v.index_select(0, idx) for k, v in self.data.items()}

    def train_epoch(self, tb: _TB) -> dict[str, float]:
        """One pass; returns the epoch's metrics (MET = summed step compute time)."""
        t = self.cfg.train
        self.policy.train()
        batches = self.sampler.batches(self.epoch)  # this rank's rows of each global batch
        timer = _Timer(self.device)
        sums: dict[str, torch.Tensor] = {}
        interval_t0 = time.perf_counter()
        interval_steps = 0
        epoch_t0 = time.perf_counter()
        bar = None
        if t.progress and ddp.is_main():
            from tqdm.auto import tqdm

            bar = tqdm(
                total=self.steps_per_epoch,
                desc=f"epoch {self.epoch + 1}/{t.epochs}",
                leave=False,
                dynamic_ncols=True,
            )
        params = [p for p in self.policy.parameters() if p.requires_grad]
        max_norm = t.grad_clip_norm if t.grad_clip_norm > 0 else float("inf")
        if self.cuda_graph and self._captured is None:
            # after a resume: load_state_dict may have replaced the groups' lr tensors
            self._graph_lrs = [g["lr"] for g in self.optimizer.param_groups]
            self._captured = CapturedStep(
                lambda b: self.train_step(b, params, max_norm, capture=True),
                self.data,
                self.batch_size,
                lambda: self.optimizer.zero_grad(set_to_none=True),
            )
        # First step of the epoch (1-based) whose loss or grad norm was not finite, kept on the
        # device (no per-step sync) and checked with the interval's logging, which syncs anyway:
        # always before the epoch's checkpoint or export.
        never = self.steps_per_epoch + 1
        first_bad = torch.full((), never, dtype=torch.long, device=self.device)
        step_no = torch.arange(1, never, device=self.device)
        epoch_step0 = self.step
        for i in range(self.steps_per_epoch):
            idx = next(batches)
            if self._captured is not None:
                self._captured.load(idx)
            else:
                batch = self._batch(idx)
            timer.start()
            if self._captured is not None:
                terms, gnorm = self._captured.run()
            else:
                terms, gnorm = self.train_step(batch, params, max_norm)
            self.scheduler.step()
            timer.stop()
            if self._graph_lrs:
                self._check_graph_lrs()
            if self.ema:
                self.ema.step(self.policy)
            self.step += 1
            interval_steps += 1
            terms = dict(terms, grad_norm=gnorm.detach())
            finite = torch.isfinite(terms["loss"].detach()) & torch.isfinite(terms["grad_norm"])
            first_bad = torch.minimum(first_bad, torch.where(finite, never, step_no[i]))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v.float()
            if bar is not None:
                bar.update(1)
            if self.step % t.log_every == 0 or i == self.steps_per_epoch - 1:
                dt = time.perf_counter() - interval_t0
                ms = 1000.0 * dt / max(interval_steps, 1)
                sps = self.batch_size * interval_steps / max(dt, 1e-9)
                # Global-batch means over ranks; syncs once per interval only.
                bad = (first_bad < never).float()
                vals = {k: float(v) for k, v in ddp.all_reduce_mean(dict(terms, _bad=bad)).items()}
                if vals.pop("_bad") > 0:  # on any rank: every rank stops here
                    if bar is not None:
                        bar.close()
                    raise NonFiniteLoss(self._non_finite_message(int(first_bad), epoch_step0))
                lr = float(self.scheduler.get_last_lr()[0])
                log.info(
                    "epoch %d step %d loss %.5f (%s) lr %.2e gnorm %.3f | %.1f ms/step "
                    "%.0f samples/s",
                    self.epoch + 1,
                    self.step,
                    vals["loss"],
                    " ".join(
                        f"{k} {v:.5f}" for k, v in vals.items() if k not in ("loss", "grad_norm")
                    ),
                    lr,
                    vals["grad_norm"],
                    ms,
                    sps,
                )
                for k, v in vals.items():
                    tb.scalar(f"train/{k}", v, self.step)
                tb.scalar("train/lr", lr, self.step)
                tb.scalar("perf/ms_per_step", ms, self.step)
                tb.scalar("perf/samples_per_s", sps, self.step)
                if self.interval_log is not None:
                    _append_jsonl(
                        self.interval_log,
                        dict(
                            vals,
                            epoch=self.epoch + 1,
                            step=self.step,
                            lr=lr,
                            ms_per_step=ms,
                            samples_per_s=sps,
                        ),
                    )
                if bar is not None:
                    bar.set_postfix(loss=f"{vals['loss']:.4f}", ms=f"{ms:.0f}")
                interval_t0 = time.perf_counter()
                interval_steps = 0
        if bar is not None:
            bar.close()
        met = timer.total_s()
        wall = time.perf_counter() - epoch_t0
        self.epoch += 1
        self.train_time_s += met
        n = self.steps_per_epoch
        out = {k: float(v) / n for k, v in ddp.all_reduce_mean(sums).items()}
        if out.get("dec_overflow", 0.0) > 0.0:
            log.warning(
                "epoch %d: %.0f masked rows were left out of the decoder loss (more rows in the "
                "η mask than the %d decoded; raise diffusion.decode_cap_sigma=%r or set it null)",
                self.epoch,
                out["dec_overflow"] * n,
                self.policy.decoder_rows(self.batch_size),
                self.cfg.diffusion.decode_cap_sigma,
            )
        out.update(
            epoch=self.epoch,
            step=self.step,
            met_s=met,
            epoch_wall_s=wall,
            train_time_s=self.train_time_s,
            ms_per_step=1000.0 * wall / n,
            samples_per_s=self.batch_size * n / max(wall, 1e-9),
            lr=float(self.scheduler.get_last_lr()[0]),
        )
        return out

    def train_step(
        self, batch: dict[str, torch.Tensor], params, max_norm: float, capture: bool = False
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Forward, backward, clip and AdamW on one batch; returns (loss terms, grad norm).

        ``capture=True`` is the form :class:`CapturedStep` records: noise from the default CUDA
        generator (graph replays advance it; the trainer's own generator is not capturable), no
        autocast weight cache, and the plain policy loss (graph mode excludes compile and DDP).
        """
        self.optimizer.zero_grad(set_to_none=True)
        loss_fn, draw = (self.policy.compute_loss, {}) if capture else (self._loss_fn, self._draw)
        with torch.autocast(
            self.device.type, dtype=torch.bfloat16, enabled=self.amp, cache_enabled=not capture
        ):
            loss, terms = loss_fn(
                batch, generator=None if capture else self.gen, return_terms=True, **draw
            )
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, max_norm)
        self.optimizer.step()
        return terms, gnorm.detach()

    def _non_finite_message(self, first_bad: int, epoch_step0: int) -> str:
        t = self.cfg.train
        if first_bad <= self.steps_per_epoch:
            where = f"step {epoch_step0 + first_bad}"
        else:  # another rank's
            where = f"a step between {epoch_step0 + 1} and {self.step} (on another rank)"
        if self.saved_at is None:
            kept = "nothing was saved (no checkpoint had been written yet)"
        else:
            kept = (
                f"kept the last good checkpoint {str(self.ckpt_path)!r} (epoch {self.saved_at[0]}"
                f", step {self.saved_at[1]}) and earlier exports; nothing later was saved"
            )
        return (
            f"training stopped: non-finite loss or gradient norm at {where} (epoch "
            f"{self.epoch + 1}); {kept}; try a lower train.lr (now "
            f"{t.lr:g})" + ("" if t.grad_clip_norm > 0 else " or set train.grad_clip_norm")
        )

    def _check_graph_lrs(self) -> None:
        """Once, after the first scheduler step of a captured run: the replayed graph reads the
        groups' lr tensors, so the schedule must refill them in place (torch >= 2.4 does)."""
        if any(g["lr"] is not t for g, t in zip(self.optimizer.param_groups, self._graph_lrs)):
            raise RuntimeError(
                "the lr scheduler replaced the optimizer's lr tensors; a captured step would "
                "keep the old learning rate (torch >= 2.4 updates them in place)"
            )
        self._graph_lrs = []


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - legacy global RNG that libraries may use
    torch.manual_seed(seed)


def _append_jsonl(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _truncate_metrics(path: Path, epoch: int) -> None:
    """Drop metric lines of epochs after ``epoch`` (from a run killed after its checkpoint)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("epoch", 0) <= epoch:
            keep.append(line)
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(x + "\n" for x in keep))
    os.replace(tmp, path)


def evaluate_export(cfg: Config, export_dir: Path, rollouts: int | None = None) -> dict | None:
    """Rollouts of an exported policy (CPU worker processes); None when robosuite is missing."""
    if not robosuite_available():
        log.warning(
            "robosuite is not importable: skipping rollout evaluation (evaluate later on a CPU "
            "host with: python -m hpga_fast.eval --checkpoint=%s)",
            export_dir,
        )
        return None
    from hpga_fast.eval import run_rollouts

    return run_rollouts(export_dir, cfg, rollouts=rollouts)


def _write_export(
    model: DiffusionPolicy,
    d: Path,
    epoch: int,
    step: int,
    ema: bool,
    overwrite: bool = True,
    **extra: Any,
) -> None:
    # The trainer's exports live in its own run directory (guarded by open_run_dir): a folder
    # left by an earlier attempt of the same run is replaced.
    t = model.cfg.train
    model.save_pretrained(
        d,
        shard_mib=t.export_shard_mib,
        dtype=t.export_dtype,
        extra={"epoch": epoch, "step": step, "ema": ema, **extra},
        overwrite=overwrite,
    )


def export_checkpoint(
    ckpt_path: str | Path, out_dir: str | Path | None = None, overwrite: bool = False
) -> Path:
    """Export the EMA weights of a saved ``checkpoint.pt`` (e.g. of a run killed mid-way).

    Writes the same folder :meth:`Trainer.export` would have written at the checkpoint's epoch
    (shard size and dtype from the run's config) to ``out_dir``, default ``<run>/export``.
    No data is needed: the checkpoint holds the config, the token layout and the normalizer.
    A non-empty ``out_dir`` is replaced only with ``overwrite`` (else ``FileExistsError``).
    """
    ckpt_path = Path(ckpt_path)
    st = load_checkpoint_file(ckpt_path)
    try:
        cfg = from_dict(st["config"])
    except ValueError as e:
        raise UserError(
            f"checkpoint {str(ckpt_path)!r} holds a config this version rejects: {e}"
        ) from None
    layout = TokenLayout(**st["layout"])
    policy = DiffusionPolicy(cfg, layout)
    has_ema = bool(st.get("ema"))
    policy.load_state_dict(st["ema"]["model"] if has_ema else st["model"])
    d = Path(out_dir) if out_dir is not None else ckpt_path.parent / "export"
    _write_export(
        policy,
        d,
        int(st["epoch"]),
        int(st["step"]),
        has_ema,
        overwrite=overwrite,
        from_checkpoint=str(ckpt_path),
    )
    return d


# ------------------------------------------------------------------------------ entry
def train(
    cfg: Config,
    data: dict[str, torch.Tensor] | None = None,
    layout: TokenLayout | None = None,
    stop_after_epochs: int | None = None,
    given: set[str] | None = None,
) -> dict:
    """Run (or resume) training as configured; returns a summary dict.

    ``data``/``layout`` may be given directly (tests); otherwise they are loaded per ``cfg``.
    ``stop_after_epochs`` ends this call after that many epochs *of this call* without the
    final export/evaluation, as if the process had been killed right after a checkpoint
    (tests use it to check that ``--resume`` reproduces an unbroken run). ``given``: the dotted
    keys the command line set (:func:`hpga_fast.config.given_keys`), which a resumed run
    compares with its checkpoint's config; None: all of ``cfg``'s.

    Raises
    ------
    UserError
        The run directory, the checkpoint, the data or the resume flags do not fit
        (:mod:`hpga_fast.rundir`); nothing is trained then.
    NonFiniteLoss
        A loss or gradient norm was NaN/Inf; the last good checkpoint is kept.

    Under ``torchrun`` (``WORLD_SIZE`` set) this joins the process group and trains with
    DistributedDataParallel (:mod:`hpga_fast.distributed`); only rank 0 writes files.
    """
    with ddp.process_group(ddp.device_for_rank(resolve_device(cfg.device))):
        ddp.quiet_other_ranks()
        out_dir = cfg.resolved_out_dir()
        ckpt = out_dir / "checkpoint.pt"
        state = None
        if cfg.resume:  # the checkpoint's config wins (hpga_fast.rundir)
            state = _on_main(lambda: load_checkpoint_file(ckpt) if ckpt.exists() else None)
        if state is not None:
            cfg = resume_config(state["config"], cfg, given, ckpt, int(state["epoch"]))
        elif cfg.resume:
            log.warning("--resume given but %s does not exist: starting a new run", ckpt)
        # Refuses a non-empty out_dir (unless resume/overwrite) and locks it while training.
        run = _on_main(lambda: open_run_dir(out_dir, cfg.resume, cfg.overwrite), share=False)
        # Done with: a config.yaml reused with --config must not overwrite another run unasked.
        cfg = dataclasses.replace(cfg, overwrite=False)
        try:
            return _train(cfg, data, layout, stop_after_epochs, state)
        finally:
            if run is not None:
                run.close()


def _on_main(fn, share: bool = True):
    """``fn()`` on rank 0 only; its result on every rank (``share``) or on rank 0 alone. A
    UserError there is raised on every rank, which would otherwise wait for rank 0 forever."""
    out, err = None, None
    if ddp.is_main():
        try:
            out = fn()
        except UserError as e:
            err = str(e)
    shared, err = ddp.broadcast_object((out if share else None, err))
    if err is not None:
        raise UserError(err)
    return shared if share else out


def _train(
    cfg: Config,
    data: dict[str, torch.Tensor] | None,
    layout: TokenLayout | None,
    stop_after_epochs: int | None,
    state: dict | None,
) -> dict:
    with _backend_ctx(cfg.backend):
        if data is None or layout is None:
            with ddp.main_first():  # rank 0 generates missing demos before the others read
                data, layout = load_training_tensors(cfg)
        if state is not None and state.get("layout") and TokenLayout(**state["layout"]) != layout:
            raise UserError(
                f"--resume: the data's token layout {layout} differs from the checkpoint's "
                f"{TokenLayout(**state['layout'])} ({str(cfg.resolved_out_dir())!r})"
            )
        trainer = Trainer(cfg, data, layout)
        main_rank = ddp.is_main()
        if main_rank:
            (trainer.out_dir / "config.yaml").write_text(cfg.to_yaml())
        metrics_path = trainer.out_dir / "metrics.jsonl"
        intervals_path = trainer.out_dir / "intervals.jsonl"
        if state is not None:
            trainer.load_checkpoint(state=state)
            if main_rank:
                _truncate_metrics(metrics_path, trainer.epoch)
                _truncate_metrics(intervals_path, trainer.epoch)
        elif main_rank:
            metrics_path.unlink(missing_ok=True)
            intervals_path.unlink(missing_ok=True)
        if main_rank:
            trainer.interval_log = intervals_path
        tb = _TB(trainer.out_dir / "tb", cfg.train.tensorboard and main_rank)
        log.info(
            "training %s on %s: %d samples, batch %d, %d steps/epoch, %d epochs, device %s",
            cfg.network,
            cfg.task,
            trainer.n,
            trainer.batch_size,
            trainer.steps_per_epoch,
            cfg.train.epochs,
            trainer.device,
        )
        t_start = time.perf_counter()
        last_eval = None
        epochs_this_call = 0
        while trainer.epoch < cfg.train.epochs:
            if stop_after_epochs is not None and epochs_this_call >= stop_after_epochs:
                tb.close()
                return {"stopped_at_epoch": trainer.epoch, "trainer": trainer}
            epochs_this_call += 1
            rec = trainer.train_epoch(tb)
            e = trainer.epoch
            log.info(
                "epoch %d/%d done: loss %.5f | MET %.2f s (wall %.2f s) | %.1f ms/step",
                e,
                cfg.train.epochs,
                rec["loss"],
                rec["met_s"],
                rec["epoch_wall_s"],
                rec["ms_per_step"],
            )
            tb.scalar("epoch/loss", rec["loss"], e)
            tb.scalar("epoch/met_s", rec["met_s"], e)
            tb.scalar("epoch/wall_s", rec["epoch_wall_s"], e)
            evaluate_now = cfg.train.eval_every and e % cfg.train.eval_every == 0
            export_now = cfg.train.export_every and e % cfg.train.export_every == 0
            if main_rank and export_now and e < cfg.train.epochs and not evaluate_now:
                trainer.export(f"export_epoch{e}")
            if main_rank and evaluate_now and e < cfg.train.epochs:
                res = evaluate_export(cfg, trainer.export(f"export_epoch{e}"))
                if res is not None:
                    rec["success"] = res["success_rate"]
                    tb.scalar("eval/success", res["success_rate"], e)
                    log.info("epoch %d: success %.3f", e, res["success_rate"])
            if main_rank:
                _append_jsonl(metrics_path, rec)
            if e % cfg.train.checkpoint_every == 0 or e == cfg.train.epochs:
                trainer.save_checkpoint()  # every rank (gathers RNG states), rank 0 writes
        if not main_rank:  # export, evaluation and summary are rank 0's
            tb.close()
            return {"rank": trainer.rank, "epochs": trainer.epoch, "steps": trainer.step}
        export_dir = trainer.export()
        train_wall = time.perf_counter() - t_start
        mets = [json.loads(x)["met_s"] for x in metrics_path.read_text().splitlines() if x.strip()]
        summary = {
            "task": cfg.task,
            "network": cfg.network,
            "epochs": trainer.epoch,
            "steps": trainer.step,
            "met_s": float(np.mean(mets)) if mets else None,
            "train_time_s": trainer.train_time_s,
            "train_wall_s": train_wall,
            "parameters": trainer.param_counts,
            "export": str(export_dir),
            "device": str(trainer.device),
            "world_size": trainer.world_size,
            "cuda_device": torch.cuda.get_device_name() if trainer.device.type == "cuda" else None,
        }
        if cfg.eval.after_training:
            last_eval = evaluate_export(cfg, export_dir)
            if last_eval is not None:
                (trainer.out_dir / "eval.json").write_text(json.dumps(last_eval, indent=2))
                summary["success_rate"] = last_eval["success_rate"]
                tb.scalar("eval/success", last_eval["success_rate"], trainer.epoch)
                _append_jsonl(
                    metrics_path,
                    {
                        "epoch": trainer.epoch,
                        "final_eval": True,
                        "success": last_eval["success_rate"],
                        "train_time_s": trainer.train_time_s,
                    },
                )
        tb.close()
        (trainer.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        log.info("summary: %s", json.dumps(summary))
        return summary


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ddp.quiet_other_ranks()  # under torchrun: INFO logs from rank 0 only
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        # Usage plus every settable key with its default, so users need not read config.py.
        sys.stdout.write(__doc__ + "\nKeys (defaults of the no-argument run):\n")
        sys.stdout.write(Config().to_yaml())
        return 0
    exit_on_sigterm()  # finally blocks run: the lock, temp files, a demo generator child
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    import yaml

    try:
        cfg = load_config(argv)
        given = given_keys(argv)
    except (ValueError, OSError, yaml.YAMLError) as e:  # bad flag, preset or config file
        raise UserError(str(e)) from None
    resolve_device(cfg.device)  # before anything is written or loaded
    if cfg.backend == "triton":
        from hpga_fast.ops import triton_status

        if (why := triton_status()) is not None:
            raise UserError(f"--backend=triton cannot run here: {why}")
    t0 = time.perf_counter()
    try:
        summary = train(cfg, given=given)
    except NonFiniteLoss as e:  # expected failure mode: one line, not a traceback
        log.error("%s", e)
        return 1
    log.info("total wall time %.1f s", time.perf_counter() - t0)
    if "success_rate" in summary:
        log.info("success rate %.3f", summary["success_rate"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
