"""The timed training steps of ``python -m hpga_fast.profile model``, one runner per mode.

``run_eager`` (split into regions, :mod:`hpga_fast.profile.split`), ``run_trace``
(``torch.profiler``), ``run_graph`` (the whole step as one CUDA graph) and ``run_compile_step``
(``torch.compile`` of the loss). Each takes a built trainer and returns its result entry's
numbers; :mod:`hpga_fast.profile.model` builds the trainers and collects the entries.
"""

from __future__ import annotations

import contextlib
import dataclasses
import statistics
import time
from collections.abc import Iterator
from typing import Any

import torch

from hpga_fast.profile.common import event_time_us
from hpga_fast.profile.model_report import TRACE_STEPS
from hpga_fast.profile.split import SplitRecorder, split_hooks

__all__ = [
    "PROGRESS",
    "ModelOptions",
    "capture_shims",
    "run_compile_step",
    "run_eager",
    "run_graph",
    "run_trace",
]

# tqdm bars on (the CLI's --no-progress turns them off)
PROGRESS = {"on": True}


def _tqdm(iterable, **kw):
    if not PROGRESS["on"]:
        return iterable
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return iterable
    return tqdm(iterable, **kw)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


@dataclasses.dataclass
class ModelOptions:
    """What ``model`` measures (parsed from the command line)."""

    task: str = "stack"
    networks: tuple[str, ...] = ("unet", "transformer", "pgatr", "hpga_u", "hpga_t")
    backends: tuple[str, ...] = ("reference", "compile", "triton")
    modes: tuple[str, ...] = ("eager",)
    epochs: int = 1
    warmup: int = 5
    max_steps: int = 0  # 0: full epochs
    preset: str | None = None  # None: configs/<task>_<network>.yaml
    overrides: tuple[str, ...] = ()  # dotted config flags, e.g. --data.path=...
    precision: str = "tf32"  # hpga_fast.ops.set_fp32_precision: same fp32 math for every network
    split: bool = True


def _steps_per_epoch(tr, opts: ModelOptions) -> tuple[int, int]:
    """(timed steps per epoch, full steps per epoch)."""
    full = tr.n // tr.batch_size if tr.n >= tr.batch_size else 1
    timed = min(full, tr.steps_per_epoch)
    if opts.max_steps:
        timed = min(timed, opts.max_steps)
    return max(1, timed), max(1, full)


def _perm_batches(tr, epoch: int, steps: int, seed: int = 1234) -> Iterator[torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 7919 * epoch)
    perm = torch.randperm(tr.n, generator=g).to(tr.device)
    for i in range(steps):
        yield perm[i * tr.batch_size : (i + 1) * tr.batch_size]


def _gather(tr, idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v.index_select(0, idx) for k, v in tr.data.items()}


def _summarise(
    totals_ms: list[float], epoch_sums_ms: list[float], timed: int, full: int, batch: int
) -> dict:
    per_step = statistics.median(totals_ms)
    mean_step = statistics.fmean(totals_ms)
    if timed < full:
        met = mean_step * full / 1e3
    else:
        met = statistics.fmean(epoch_sums_ms) / 1e3
    return {
        "met_s": met,
        "met_extrapolated": timed < full,
        "ms_per_step": per_step,
        "ms_per_step_mean": mean_step,
        "samples_per_s": batch * 1e3 / per_step,
        "timed_steps": len(totals_ms),
        "steps_per_epoch": full,
        "batch_size": batch,
    }


def _peak_mem_mb(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    return torch.cuda.max_memory_allocated() / 2**20


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()


def _clip_args(tr) -> tuple[list[torch.Tensor], float]:
    params = [p for p in tr.policy.parameters() if p.requires_grad]
    clip = tr.cfg.train.grad_clip_norm
    return params, (clip if clip > 0 else float("inf"))


def run_eager(tr, opts: ModelOptions, desc: str) -> dict:
    """The trainer's step (fwd, zero_grad, bwd, clip, AdamW, schedule), timed and split.

    The same operations as :meth:`hpga_fast.train.Trainer.train_step`, spelled out rather than
    called: the split needs a mark where the backward starts and one where the optimizer starts
    (with ``train_step`` the loss glue of the backward would be charged to the forward, and clip
    plus AdamW to the encoder's backward). ``run_trace`` and ``run_graph`` call ``train_step``.
    """
    dev = tr.device
    params, max_norm = _clip_args(tr)
    rec = SplitRecorder(dev.type == "cuda")
    loss_fn = tr.policy.compute_loss
    autocast = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=tr.amp)
    last_loss: torch.Tensor | None = None

    def step(batch):
        nonlocal last_loss
        rec.begin("other_fwd")
        with torch.autocast(**autocast):
            loss, _terms = loss_fn(batch, generator=tr.gen, return_terms=True)
        rec.mark("other_bwd")
        tr.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        rec.mark("optimizer")
        torch.nn.utils.clip_grad_norm_(params, max_norm)
        tr.optimizer.step()
        tr.scheduler.step()
        rec.end()
        last_loss = loss.detach()

    timed, full = _steps_per_epoch(tr, opts)
    hooks = split_hooks(tr.policy, rec) if opts.split else contextlib.nullcontext([])
    with hooks:
        tr.policy.train()
        for idx in _perm_batches(tr, -1, opts.warmup):
            step(_gather(tr, idx))
        rec.resolve()
        _reset_peak(dev)
        per_step: list[dict[str, float]] = []
        epoch_sums = []
        for ep in range(opts.epochs):
            for idx in _tqdm(list(_perm_batches(tr, ep, timed)), desc=desc, leave=False):
                step(_gather(tr, idx))
            steps = rec.resolve()
            per_step += steps
            epoch_sums.append(sum(s["total"] for s in steps))
    out = _summarise([s["total"] for s in per_step], epoch_sums, timed, full, tr.batch_size)
    keys = sorted({k for s in per_step for k in s})
    split = {k: statistics.fmean([s.get(k, 0.0) for s in per_step]) for k in keys}
    out["split_ms"] = split
    out["peak_mem_mb"] = _peak_mem_mb(dev)
    out["final_loss"] = float(last_loss) if last_loss is not None else None
    return out


TRACE_TOP = 25


def run_trace(tr, opts: ModelOptions, desc: str) -> dict:
    """A few eager training steps under ``torch.profiler``: where the time goes, per kernel.

    Returns kernel launches per step, summed GPU kernel time per step, and the kernels (or, on a
    CPU, the torch ops) with the most self time, each with calls and ms per step. This is what
    tells launch-bound (many kernels, little time each) from compute-bound steps.
    """
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    dev = tr.device
    cuda = dev.type == "cuda"
    params, max_norm = _clip_args(tr)
    tr.policy.train()

    def step(batch):  # the trainer's own step
        tr.train_step(batch, params, max_norm)
        tr.scheduler.step()

    for idx in _perm_batches(tr, -1, max(1, opts.warmup)):
        step(_gather(tr, idx))
    n = TRACE_STEPS
    batches = [_gather(tr, idx) for idx in _perm_batches(tr, 0, n)]
    if cuda:
        torch.cuda.synchronize()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    t0 = time.perf_counter()
    with profile(activities=acts) as prof:
        for b in batches:
            step(b)
        if cuda:
            torch.cuda.synchronize()
    wall_ms = 1e3 * (time.perf_counter() - t0) / n
    rows = []
    for e in prof.key_averages():
        on_device = getattr(e, "device_type", None) == DeviceType.CUDA
        if cuda != on_device:
            continue
        us = event_time_us(e, cuda)
        rows.append({"name": e.key[:160], "calls": e.count / n, "ms": us / 1e3 / n})
    rows.sort(key=lambda r: -r["ms"])
    total = sum(r["ms"] for r in rows)
    for r in rows:
        r["share"] = r["ms"] / total if total > 0 else 0.0
    return {
        "trace_steps": n,
        "wall_ms_per_step": wall_ms,
        "timeline": "cuda kernels" if cuda else "cpu ops",
        "launches_per_step": sum(r["calls"] for r in rows),
        "busy_ms_per_step": total,
        "top": rows[:TRACE_TOP],
    }


def run_graph(tr, opts: ModelOptions, desc: str) -> dict:
    """Whole training step as one CUDA graph (:class:`hpga_fast.train.captured.CapturedStep`).

    Raises
    ------
    RuntimeError
        When the step is not capturable (it names the host sync), or the capture itself fails.
    """
    from hpga_fast.train.captured import CapturedStep, capturable_adamw

    dev = tr.device
    if dev.type != "cuda":
        raise RuntimeError("--graph needs a CUDA device")
    t = tr.cfg.train
    groups = [
        {"params": g["params"], "weight_decay": g["weight_decay"]}
        for g in tr.optimizer.param_groups
    ]
    opt = capturable_adamw(groups, t.lr, t.betas, dev)
    tr.optimizer = opt  # the trainer's own (non-capturable) state is not needed any more
    lambdas = list(tr.scheduler.lr_lambdas)
    params, max_norm = _clip_args(tr)
    tr.policy.train()
    sched_step = 0

    def set_lr() -> None:
        for g, lam in zip(opt.param_groups, lambdas, strict=True):
            g["lr"].fill_(float(t.lr) * lam(sched_step))

    def body(batch: dict[str, torch.Tensor]):  # the trainer's captured step
        return tr.train_step(batch, params, max_norm, capture=True)

    n_warm = max(3, opts.warmup)
    step = CapturedStep(
        body, tr.data, tr.batch_size, lambda: opt.zero_grad(set_to_none=True), warmup=n_warm
    )
    # warm-up eager steps, then one more call that captures (and runs) the graph
    for idx in _perm_batches(tr, -1, n_warm + 1):
        set_lr()
        step(idx)
        sched_step += 1
    timed, full = _steps_per_epoch(tr, opts)
    _reset_peak(dev)
    totals: list[float] = []
    epoch_sums = []
    for ep in range(opts.epochs):
        pairs = []
        for idx in _tqdm(list(_perm_batches(tr, ep, timed)), desc=desc, leave=False):
            step.load(idx)
            e0 = torch.cuda.Event(enable_timing=True)
            e1 = torch.cuda.Event(enable_timing=True)
            e0.record()
            set_lr()
            terms, _gnorm = step.run()
            e1.record()
            sched_step += 1
            pairs.append((e0, e1))
        torch.cuda.synchronize()
        ms = [a.elapsed_time(b) for a, b in pairs]
        totals += ms
        epoch_sums.append(sum(ms))
    out = _summarise(totals, epoch_sums, timed, full, tr.batch_size)
    out["split_ms"] = {"total": statistics.fmean(totals)}
    out["peak_mem_mb"] = _peak_mem_mb(dev)
    out["final_loss"] = float(terms["loss"]) if totals else None
    del step
    return out


def run_compile_step(tr, opts: ModelOptions, desc: str) -> dict:
    """``torch.compile(compute_loss, mode="reduce-overhead")``; eager backward and AdamW."""
    dev = tr.device
    params, max_norm = _clip_args(tr)
    loss_fn = torch.compile(tr.policy.compute_loss, mode="reduce-overhead")
    autocast = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=tr.amp)
    last: list[torch.Tensor] = []

    def step(batch, times=None):
        if dev.type == "cuda":
            torch.compiler.cudagraph_mark_step_begin()
        t0 = _stamp(dev)
        with torch.autocast(**autocast):
            loss, _terms = loss_fn(batch, generator=None, return_terms=True)
        tr.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, max_norm)
        tr.optimizer.step()
        tr.scheduler.step()
        t1 = _stamp(dev)
        last[:] = [loss.detach().clone()]
        if times is not None:
            times.append((t0, t1))

    tr.policy.train()
    for idx in _perm_batches(tr, -1, max(4, opts.warmup)):
        step(_gather(tr, idx))
    timed, full = _steps_per_epoch(tr, opts)
    _reset_peak(dev)
    totals: list[float] = []
    epoch_sums = []
    for ep in range(opts.epochs):
        times: list = []
        for idx in _tqdm(list(_perm_batches(tr, ep, timed)), desc=desc, leave=False):
            step(_gather(tr, idx), times)
        _sync(dev)
        ms = [_elapsed_ms(a, b) for a, b in times]
        totals += ms
        epoch_sums.append(sum(ms))
    out = _summarise(totals, epoch_sums, timed, full, tr.batch_size)
    out["split_ms"] = {"total": statistics.fmean(totals)}
    out["peak_mem_mb"] = _peak_mem_mb(dev)
    out["final_loss"] = float(last[0]) if last else None
    return out


def _stamp(dev: torch.device) -> Any:
    if dev.type == "cuda":
        ev = torch.cuda.Event(enable_timing=True)
        ev.record()
        return ev
    return time.perf_counter()


def _elapsed_ms(a: Any, b: Any) -> float:
    return a.elapsed_time(b) if isinstance(a, torch.cuda.Event) else (b - a) * 1e3


def capture_shims(policy: torch.nn.Module) -> list[str]:
    """Make ``nn.TransformerDecoder`` calls capture-safe without changing their result.

    ``TransformerDecoder.forward`` with ``tgt_is_causal=None`` compares ``tgt_mask`` with a
    causal mask and reads the answer on the host (``bool(tensor)``: a device sync in every
    call, fatal inside a CUDA graph). A forward pre-hook passes ``tgt_is_causal=False``: the
    explicit mask is applied exactly as before. Used for the ``graph`` and ``compile_step``
    modes only (eager stays the trainer's step). Returns a description per hooked module.
    """
    done = []
    for name, mod in policy.named_modules():
        if isinstance(mod, torch.nn.TransformerDecoder):

            def pre(_m, args, kwargs):
                if kwargs.get("tgt_is_causal") is None:
                    kwargs = dict(kwargs, tgt_is_causal=False)
                return args, kwargs

            mod.register_forward_pre_hook(pre, with_kwargs=True)
            done.append(f"{name}: tgt_is_causal=False")
    return done
