"""The :class:`Trainer`: model, EMA, optimizer, scheduler and RNG state of one run, and its
epoch loop (MET timing, interval logging, the non-finite-loss stop)."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hpga_fast.cli import UserError
from hpga_fast.config import Config
from hpga_fast.ops import set_fp32_precision
from hpga_fast.policy.ema import EMA
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import distributed as ddp
from hpga_fast.train.captured import (
    CapturedStep,
    CaptureError,
    capturable_adamw,
    resolve_cuda_graph,
)
from hpga_fast.train.checkpoint import _atomic_torch_save, _write_export, load_checkpoint_file

__all__ = ["NonFiniteLoss", "Trainer", "resolve_device"]

log = logging.getLogger("hpga_fast.train")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


# torch's intra-op thread count when this process started (the physical cores), before the
# trainer changes it
_DEFAULT_THREADS = torch.get_num_threads()
# seed of the validation draw (timesteps and noise): one fixed draw for every epoch and run
VAL_SEED = 20261224


def cpu_threads(setting: int) -> int:
    """``cpu_threads`` resolved: as given, else torch's default shared among the processes of
    this host's torchrun job (``LOCAL_WORLD_SIZE``), at least one."""
    if setting:
        return int(setting)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return max(1, _DEFAULT_THREADS // max(1, local))


def _epoch_seed(seed: int, epoch: int) -> int:
    # Shuffling order depends on (seed, epoch) only, so a resumed run sees the same batches.
    return ddp.epoch_seed(seed, epoch)


class NonFiniteLoss(RuntimeError):
    """Training met a NaN/Inf loss or gradient norm; nothing was saved after it."""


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

    def videos(self, res: dict, video_dir: Path, step: int) -> None:
        """The filmed rollouts of an evaluation result as animated images (``eval/video/...``)."""
        if self.w is None:
            return
        from hpga_fast.train.tb_video import log_videos

        log_videos(self.w, res, video_dir, step)

    def close(self) -> None:
        if self.w is not None:
            self.w.close()


class Trainer:
    """Owns model, EMA, optimizer, scheduler and RNG state of one run.

    Parameters
    ----------
    cfg : Config
        The run's config. ``self.cfg`` is the config the run actually uses: a copy of ``cfg``
        with what the setup resolves (``train.cuda_graph`` needs
        ``diffusion.decode_masked_only=false``); ``cfg`` itself is not changed.
    data : dict of CPU tensors ``(N, ...)``
        See :func:`~hpga_fast.train.data.load_training_tensors`.
    layout : TokenLayout
    val_data : dict of CPU tensors ``(N_val, ...)``, optional
        Held-out windows for :meth:`validate` (:func:`~hpga_fast.train.data.
        load_validation_tensors`); at most ``train.val_samples`` of them, evenly spaced, are
        kept on the device.
    """

    def __init__(
        self,
        cfg: Config,
        data: dict[str, torch.Tensor],
        layout: TokenLayout,
        val_data: dict[str, torch.Tensor] | None = None,
    ) -> None:
        self.cfg = cfg
        self.layout = layout
        self.device = ddp.device_for_rank(resolve_device(cfg.device))  # cuda:LOCAL_RANK in DDP
        self.out_dir = cfg.resolved_out_dir()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.device.type == "cpu":
            torch.set_num_threads(cpu_threads(cfg.cpu_threads))
        _seed_everything(cfg.seed)
        set_fp32_precision(cfg.train.fp32_precision)
        self.data = {k: v.to(self.device) for k, v in data.items()}
        self.n = int(self.data["eef_pos"].shape[0])
        self.val_data: dict[str, torch.Tensor] | None = None
        if val_data is not None:
            n_val = int(val_data["eef_pos"].shape[0])
            keep = torch.linspace(0, n_val - 1, min(cfg.train.val_samples, n_val)).round().long()
            self.val_data = {
                k: v.index_select(0, keep).to(self.device) for k, v in val_data.items()
            }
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
        self.cuda_graph_auto = t.cuda_graph is None
        self.cuda_graph = resolve_cuda_graph(t.cuda_graph, self.device, ddp.is_distributed(),
                                             t.compile)  # fmt: skip
        if self.cuda_graph and self.cuda_graph_auto:
            log.info("train.cuda_graph: on (the default on one CUDA device: each step replays "
                     "as one CUDA graph; --train.cuda_graph=false for eager steps)")  # fmt: skip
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
                # A resolved copy: the caller's config is left as it was given.
                cfg = dataclasses.replace(
                    cfg, diffusion=dataclasses.replace(cfg.diffusion, decode_masked_only=False)
                )
                self.cfg = self.policy.cfg = cfg
            self.optimizer = capturable_adamw(
                _param_groups(self.policy, t.weight_decay), t.lr, t.betas, self.device
            )
        else:
            fused = self.device.type in ("cuda", "cpu")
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

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """The validation loss terms of the evaluated weights (the EMA's where kept).

        Every call scores the same windows with the same timesteps and noise (a generator
        seeded with ``VAL_SEED``, batches of the training batch size), so epochs and runs that
        diffuse the same targets compare on the same draw. Outside the MET timer.

        Returns
        -------
        dict: ``val_loss_eps``, ``val_loss_dec`` (where the network has a decoder; the η-masked
        term as in training) and ``val_loss``, means over the windows; ``val_s`` the seconds
        taken. Empty without validation data.
        """
        if self.val_data is None:
            return {}
        t0 = time.perf_counter()
        model = self.eval_model()
        was_training = model.training
        model.eval()
        gen = torch.Generator(device=self.device).manual_seed(VAL_SEED)
        n = int(self.val_data["eef_pos"].shape[0])
        sums: dict[str, float] = {}
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            for i in range(0, n, self.batch_size):
                batch = {k: v[i : i + self.batch_size] for k, v in self.val_data.items()}
                rows = int(batch["eef_pos"].shape[0])
                _, terms = model.compute_loss(batch, generator=gen, return_terms=True)
                for k in ("loss_eps", "loss_dec", "loss"):
                    if k in terms:
                        sums[k] = sums.get(k, 0.0) + float(terms[k]) * rows
        model.train(was_training)
        out = {f"val_{k}": v / n for k, v in sums.items()}
        out["val_s"] = time.perf_counter() - t0
        return out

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
                try:
                    terms, gnorm = self._captured.run()
                except CaptureError as exc:
                    if not self.cuda_graph_auto:
                        raise
                    # the default's fallback: this step and the rest run eagerly
                    log.warning("train.cuda_graph: %s; running eager steps from here "
                                "(--train.cuda_graph=false skips the attempt)", exc)  # fmt: skip
                    self._captured, self.cuda_graph = None, False
                    self.optimizer.zero_grad(set_to_none=True)
                    terms, gnorm = self.train_step(self._batch(idx), params, max_norm)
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
