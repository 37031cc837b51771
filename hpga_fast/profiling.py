"""Policy-level profiling: ``python -m hpga_fast.profile {model,convergence} ...``.

``model``
    Times real training steps of each network (paper presets, the task's real data, batch 256)
    and splits every step into encoder / denoiser / decoder forward and backward, the glue in
    between (normalisation, noising, loss: ``other_fwd`` / ``other_bwd``) and the optimizer
    (grad-norm clip + AdamW + lr schedule)::

        python -m hpga_fast.profile model --task=stack \\
            --networks=unet,transformer,pgatr,hpga_u,hpga_t --backends=reference,compile,triton \\
            [--epochs=1] [--graph] [--compile-step] [--data.path=...] [--out=...]

    Timing: CUDA events on GPU, ``perf_counter`` on CPU. Forward regions come from module
    forward pre/post hooks, backward regions from ``register_full_backward_pre_hook`` /
    ``register_full_backward_hook`` on ``policy.encoder``, ``policy.denoiser``,
    ``policy.decoder``. Each interval between two consecutive marks of a step is charged to the
    region opened by the first of them, so the regions sum exactly to the step total. A module
    whose inputs need no gradient (the encoder; the baselines' denoiser) gets its full backward
    hook called before its backward runs; its backward region then lasts until the next mark.

    MET (the paper's definition): per-epoch sum of forward + backward + optimizer time, no
    batch gathering, EMA or evaluation; ``met_s`` is the mean over ``--epochs`` full epochs
    (``--max-steps`` truncates an epoch for smoke tests; ``met_s`` is then extrapolated from the
    mean step and ``met_extrapolated`` is true). A few warm-up steps run first, untimed.

    Modes, the same for every network (equal treatment):

    ``eager`` (always, unless ``--modes`` says otherwise): the trainer's own step, with the split.
    ``graph`` (``--graph``): the whole step (forward, backward, clip, AdamW) captured as one CUDA
        graph with :class:`hpga_fast.graphstep.CapturedStep` (the trainer's
        ``--train.cuda_graph`` path) and replayed on static batch buffers; the tensor lr of each
        group is refilled from the trainer's schedule before every replay.
        ``diffusion.decode_masked_only`` is switched off (its ``nonzero()`` syncs with the host;
        a fixed number of rows is decoded instead, masked first, the others weighted by zero:
        same loss value; ``decoder_rows`` records how many, see ``diffusion.decode_cap_sigma``).
        The last warm-up step runs under ``torch.cuda.set_sync_debug_mode("error")``; if the step
        still syncs, the run is retried with ``diffusion.active_blades_only=false`` (same work,
        noise on all 48 components) and the entry's ``graph_overrides`` says so. Only the step
        total is timed (no split).
    ``compile_step`` (``--compile-step``): ``torch.compile(compute_loss, mode="reduce-overhead")``
        with the same loss settings as ``graph``; backward and optimizer stay eager.
    ``trace`` (``--modes ...,trace``): five eager steps under ``torch.profiler``: kernel launches
        per step, summed kernel time, and the heaviest kernels (torch ops on a CPU). No MET.

    Backends change only the P-GATr parts (``pgatr``, ``hpga_u``, ``hpga_t``); every other network
    runs once per mode with ``backend: "none"``. Result keys: ``"<network>@<backend>"`` for eager
    and ``"<network>@<backend>+<mode>"`` otherwise (``"unet@none"``, ``"hpga_u@triton+graph"``),
    all in one file ``profiling/results/model-<card>.json`` (``--merge`` adds to an existing
    file). The markdown table goes into ``profiling/README.md`` (section ``model-<card>``).

``convergence``
    ``python -m hpga_fast.profile convergence RUN_DIR... [--out-dir=profiling/plots]`` reads each
    run's ``metrics.jsonl`` (per-epoch ``met_s``, cumulative ``train_time_s``, ``success`` where
    evaluated), ``summary.json`` / ``config.yaml`` (task, network) and ``eval*.json`` files
    (``python -m hpga_fast.eval`` output; a run with only a final eval JSON gets it as its last
    point), draws success-vs-epoch and success-vs-training-time PNGs per task, and writes the
    paper-layout table (rows networks, columns tasks, plus MET) to ``profiling/README.md``
    (section ``convergence``) and ``profiling/results/convergence.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import pathlib
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import torch

from hpga_fast.ops import FP32_PRECISIONS
from hpga_fast.profile import (
    PROFILING,
    atomic_write,
    card_name,
    event_time_us,
    update_readme_section,
)

__all__ = [
    "main",
    "run_model",
    "model_markdown",
    "read_run",
    "run_convergence",
    "convergence_markdown",
    "ConvergenceError",
    "RunRecord",
    "SplitRecorder",
    "entry_key",
]

log = logging.getLogger("hpga_fast.profiling")

RESULTS = PROFILING / "results"
PGA_NETWORKS = ("pgatr", "hpga_u", "hpga_t")
MODES = ("eager", "graph", "compile_step", "trace")
MODULES = ("encoder", "denoiser", "decoder")
# (numerator, denominator): paper ratio of MET (RTX 4090) and this project's target (issue 6).
RATIOS = {
    ("hpga_u", "unet"): (4.35 / 3.12, 1.10),
    ("hpga_t", "transformer"): (4.61 / 3.46, 1.10),
    ("pgatr", "unet"): (23.49 / 3.12, 2.0),
}
PAPER_LABEL = {
    ("hpga_u", "unet"): "1.39",
    ("hpga_t", "transformer"): "1.33",
    ("pgatr", "unet"): "7.5",
}
# Issue 6: our hPGA-U step should take at most half of Chi et al.'s eager U-Net step.
VS_EAGER_UNET_TARGET = 0.5
# Paper (state-based) success rates and MET in s/epoch (RTX 4090).
PAPER_SUCCESS = {
    "unet": {"lift": 0.54, "can": 0.48, "stack": 0.22, "square": 0.50, "mug": 0.48},
    "transformer": {"lift": 0.18, "can": 0.42, "stack": 0.62, "square": 0.56, "mug": 0.32},
    "pgatr": {"lift": 0.0, "can": 0.0, "stack": 0.0, "square": 0.0, "mug": 0.0},
    "hpga_u": {"lift": 0.98, "can": 0.96, "stack": 0.98, "square": 0.84, "mug": 0.72},
    "hpga_t": {"lift": 1.00, "can": 0.98, "stack": 0.82, "square": 0.70, "mug": 0.62},
}
PAPER_MET = {"unet": 3.12, "transformer": 3.46, "pgatr": 23.49, "hpga_u": 4.35, "hpga_t": 4.61}
NETWORK_ORDER = (
    "unet",
    "transformer",
    "pgatr",
    "hpga_u",
    "hpga_t",
    "mlp_u",
    "mlp_t",
    "trans_u",
    "trans_t",
)
TASK_ORDER = ("lift", "can", "stack", "square", "mug")


_PROGRESS = {"on": True}


def _tqdm(iterable, **kw):
    if not _PROGRESS["on"]:
        return iterable
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return iterable
    return tqdm(iterable, **kw)


def entry_key(network: str, backend: str, mode: str) -> str:
    """Result key: ``"<network>@<backend>"`` (eager) or ``"<network>@<backend>+<mode>"``."""
    return f"{network}@{backend}" + ("" if mode == "eager" else f"+{mode}")


# ============================================================================ step timing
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


def _tensors(obj) -> list[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, (list, tuple)):
        return [t for o in obj for t in _tensors(o)]
    if isinstance(obj, dict):
        return [t for o in obj.values() for t in _tensors(o)]
    return []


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
            no_input_grad[name] = not any(t.requires_grad for t in _tensors([args, kwargs]))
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


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


# ============================================================================ model runs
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


def build_config(opts: ModelOptions, network: str, extra: dict | None = None):
    """The run's Config: the task's paper preset (or ``--preset``) plus the overrides."""
    from hpga_fast.config import load_config

    preset = opts.preset or f"{opts.task}_{network}"
    argv = [f"--preset={preset}", f"--task={opts.task}", f"--network={network}"]
    argv += list(opts.overrides)
    cfg = load_config(argv, overrides=extra)
    cfg.train.progress = False
    cfg.train.tensorboard = False
    return cfg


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


def _make_trainer(cfg, data, layout, out_dir: str):
    from hpga_fast.train import Trainer

    cfg.out_dir = out_dir
    return Trainer(cfg, data, layout)


def _clip_args(tr) -> tuple[list[torch.Tensor], float]:
    params = [p for p in tr.policy.parameters() if p.requires_grad]
    clip = tr.cfg.train.grad_clip_norm
    return params, (clip if clip > 0 else float("inf"))


def run_eager(tr, opts: ModelOptions, desc: str) -> dict:
    """The trainer's step (fwd, zero_grad, bwd, clip, AdamW, schedule), timed and split."""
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


TRACE_STEPS = 5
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
    """Whole training step as one CUDA graph (:class:`hpga_fast.graphstep.CapturedStep`).

    Raises
    ------
    RuntimeError
        When the step is not capturable (it names the host sync), or the capture itself fails.
    """
    from hpga_fast.graphstep import CapturedStep, capturable_adamw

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


def _backend_ctx(backend: str):
    if backend == "none":
        return contextlib.nullcontext()
    import hpga_fast

    return hpga_fast.backend(backend)


def _mode_overrides(mode: str) -> dict:
    """Config changes that make the loss capture-safe (fixed shapes, no host sync)."""
    if mode in ("eager", "trace"):
        return {}
    return {"diffusion": {"decode_masked_only": False}}


def profile_one(network: str, backend: str, mode: str, opts: ModelOptions, data, layout) -> dict:
    """Build, warm up and time one network × backend × mode; returns its result entry."""
    runner = {
        "eager": run_eager,
        "graph": run_graph,
        "compile_step": run_compile_step,
        "trace": run_trace,
    }[mode]
    attempts = [_mode_overrides(mode)]
    if mode == "graph":
        fallback = json.loads(json.dumps(attempts[0]))
        fallback["diffusion"]["active_blades_only"] = False
        attempts.append(fallback)
    errors = []
    for i, extra in enumerate(attempts):
        entry: dict[str, Any] = {"network": network, "backend": backend, "mode": mode}
        tmp = tempfile.mkdtemp(prefix="hpga-profile-")
        tr = None
        try:
            cfg = build_config(opts, network, extra)
            with _backend_ctx(backend):
                tr = _make_trainer(cfg, data, layout, tmp)
                entry["parameters"] = tr.param_counts
                entry["device"] = str(tr.device)
                entry["amp"] = cfg.train.amp
                if extra:
                    entry["graph_overrides" if mode != "eager" else "overrides"] = extra
                if mode not in ("eager", "trace"):
                    if tr.policy.decoder is not None:
                        entry["decoder_rows"] = tr.policy.decoder_rows(tr.batch_size)
                    shims = capture_shims(tr.policy)
                    if shims:
                        entry["shims"] = shims
                desc = entry_key(network, backend, mode)
                entry.update(runner(tr, opts, desc))
            if errors:
                entry["graph_errors"] = errors
            return entry
        except Exception as exc:  # record and go on: one failure must not hide the rest
            msg = f"{type(exc).__name__}: {exc}"[:600]
            retry = mode == "graph" and i + 1 < len(attempts) and "cannot be captured" in msg
            log.log(
                logging.WARNING if retry else logging.ERROR,
                "%s failed%s: %s",
                entry_key(network, backend, mode),
                " (retrying with active_blades_only=false)" if retry else "",
                msg,
            )
            errors.append({"overrides": extra, "error": msg})
            if not retry:
                entry["error"] = msg
                if len(errors) > 1:
                    entry["graph_errors"] = errors
                return entry
        finally:
            del tr
            if torch.cuda.is_available():
                torch.cuda.synchronize()
                torch.cuda.empty_cache()
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    raise AssertionError("unreachable")  # pragma: no cover


def _ratio_rows(networks: dict[str, dict], eager_unet: dict | None) -> list[dict]:
    rows = []
    for key, e in networks.items():
        if "error" in e or e.get("mode") == "trace":
            continue
        for (num, den), (paper, target) in RATIOS.items():
            if e["network"] != num:
                continue
            base = networks.get(entry_key(den, "none", e["mode"]))
            if base is None or "error" in base:
                continue
            rows.append(
                {
                    "ratio": f"{num}/{den}",
                    "numerator": key,
                    "denominator": entry_key(den, "none", e["mode"]),
                    "met_ratio": e["met_s"] / base["met_s"],
                    "step_ratio": e["ms_per_step"] / base["ms_per_step"],
                    "paper": paper,
                    "paper_label": PAPER_LABEL[(num, den)],
                    "target": target,
                    "met": e["met_s"] / base["met_s"] <= target,
                }
            )
        if e["network"] == "hpga_u" and e["mode"] != "eager" and eager_unet is not None:
            r = e["ms_per_step"] / eager_unet["ms_per_step"]
            rows.append(
                {
                    "ratio": "hpga_u/eager unet (step)",
                    "numerator": key,
                    "denominator": entry_key("unet", "none", "eager"),
                    "met_ratio": e["met_s"] / eager_unet["met_s"],
                    "step_ratio": r,
                    "paper": None,
                    "paper_label": "–",
                    "target": VS_EAGER_UNET_TARGET,
                    "met": r <= VS_EAGER_UNET_TARGET,
                }
            )
    return rows


def run_model(
    opts: ModelOptions, command: str, on_entry: Callable[[dict], None] | None = None
) -> dict:
    """Profile every requested network × backend × mode; returns the result document.

    ``on_entry`` receives the partial document (``"partial": true``) after every entry, so a
    run cut short by a time limit still leaves its finished entries behind.
    """
    from hpga_fast.config import NETWORKS

    for n in opts.networks:
        if n not in NETWORKS:
            raise ValueError(f"unknown network {n!r} in --networks; choose from {list(NETWORKS)}")
    import hpga_fast.ops as ops

    for b in opts.backends:
        if b not in ops.BACKENDS:
            raise ValueError(f"unknown backend {b!r} in --backends; choose from {ops.BACKENDS}")
    for m in opts.modes:
        if m not in MODES:
            raise ValueError(f"unknown mode {m!r}; choose from {list(MODES)}")
    ops.set_fp32_precision(opts.precision)
    from hpga_fast.train import load_training_tensors

    data, layout = load_training_tensors(build_config(opts, opts.networks[0]))
    n_samples = int(next(iter(data.values())).shape[0])
    networks: dict[str, dict] = {}
    plan = []
    for mode in opts.modes:
        for net in opts.networks:
            if net in PGA_NETWORKS:
                plan += [(net, b, mode) for b in opts.backends]
            else:
                plan.append((net, "none", mode))
    skipped = [n for n in opts.networks if n not in PGA_NETWORKS]
    if skipped and len(opts.backends) > 1:
        log.info(
            "%s have no P-GATr parts: run once per mode (backend 'none'), not per backend",
            ", ".join(skipped),
        )
    for net, backend, mode in plan:
        key = entry_key(net, backend, mode)
        log.info("profiling %s (%d samples of %s)", key, n_samples, opts.task)
        networks[key] = profile_one(net, backend, mode, opts, data, layout)
        e = networks[key]
        if "error" not in e and mode == "trace":
            log.info(
                "%s: %.0f %s per step, %.2f ms busy per step; top: %s",
                key,
                e["launches_per_step"],
                e["timeline"],
                e["busy_ms_per_step"],
                "; ".join(f"{r['name'][:40]} {r['ms']:.2f} ms" for r in e["top"][:3]),
            )
        elif "error" not in e:
            log.info(
                "%s: %.2f ms/step, MET %.2f s, %.0f samples/s, peak %s MB",
                key,
                e["ms_per_step"],
                e["met_s"],
                e["samples_per_s"],
                "–" if e["peak_mem_mb"] is None else f"{e['peak_mem_mb']:.0f}",
            )
        if on_entry is not None:
            on_entry(_model_doc(opts, command, n_samples, networks, partial=True))
    return _model_doc(opts, command, n_samples, networks, partial=False)


_ENV_KEYS = ("HPGA_AUTOTUNE", "HPGA_BACKEND")


def _model_doc(
    opts: ModelOptions, command: str, n_samples: int, networks: dict, partial: bool
) -> dict:
    eager_unet = networks.get(entry_key("unet", "none", "eager"))
    if eager_unet is not None and "error" in eager_unet:
        eager_unet = None
    cuda = torch.cuda.is_available()
    doc = {
        "card": card_name(),
        "device_name": torch.cuda.get_device_name() if cuda else "cpu",
        "torch": torch.__version__,
        "triton": _triton_version(),
        "command": command,
        "task": opts.task,
        "samples": n_samples,
        "epochs": opts.epochs,
        "modes": list(opts.modes),
        "precision": opts.precision,
        "tf32": torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32,
        "key_format": "<network>@<backend>[+<mode>]; backend 'none' = no P-GATr parts",
        # settings that change what the numbers mean (autotuning, the backend)
        "env": {k: os.environ[k] for k in _ENV_KEYS if k in os.environ},
        "networks": dict(networks),
        "ratios": _ratio_rows(networks, eager_unet),
    }
    if partial:
        doc["partial"] = True
    return doc


def _triton_version() -> str | None:
    try:
        import triton
    except Exception:  # noqa: BLE001 - optional dependency
        return None
    return getattr(triton, "__version__", None)


# ============================================================================ model report
def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


_PRECISION_TEXT = {
    "tf32": "TF32 for every network (torch matmuls, cuDNN convolutions, Triton GEMMs)",
    "ieee": "exact fp32 for every network (TF32 off in torch, cuDNN and the Triton GEMMs)",
    "torch": "torch defaults (cuDNN convolutions in TF32; matmuls and Triton GEMMs exact fp32)",
}


def _result_precision(result: dict) -> str:
    # results written before --precision existed carry only the tf32 flag
    return result.get("precision") or ("tf32" if result.get("tf32") else "torch")


def _precision_text(result: dict) -> str:
    return _PRECISION_TEXT[_result_precision(result)]


def model_markdown(result: dict) -> str:
    """The ``model`` result as markdown: one row per entry, then the ratios against the paper."""
    head = (
        f"Card: {result['device_name']} · torch {result['torch']} · triton {result['triton']} · "
        f"task {result['task']} ({result['samples']} samples) · "
        f"{_precision_text(result)}"
        f" · modes {', '.join(result['modes'])}\n"
        f"Command: `{result['command']}`"
        + "".join(f" · {k}={v}" for k, v in result.get("env", {}).items())
        + "\n\n"
        + (f"**Caveat:** {result['caveat']}\n\n" if result.get("caveat") else "")
        + "Split columns: mean ms per step, forward+backward of each part; other = normalisation, "
        "noising and loss glue; opt = clip + AdamW + schedule. Graph / compile rows time only "
        "the whole step.\n\n"
        "| entry | params | ms/step | MET s | samples/s | peak MB | encoder | denoiser | decoder "
        "| other | opt |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    traces = []
    for key, e in result["networks"].items():
        if e.get("mode") == "trace":
            traces.append((key, e))
            continue
        if "error" in e:
            lines.append(f"| {key} | error: {e['error'][:120]} | | | | | | | | | |")
            continue
        s = e.get("split_ms", {})

        def part(name, s=s):
            if f"{name}_fwd" not in s and f"{name}_bwd" not in s:
                return "–"
            return _f(s.get(f"{name}_fwd", 0.0) + s.get(f"{name}_bwd", 0.0))

        note = (
            " †"
            if e.get("graph_overrides", {}).get("diffusion", {}).get("active_blades_only") is False
            else ""
        )
        met = _f(e["met_s"]) + ("*" if e.get("met_extrapolated") else "")
        lines.append(
            f"| {key}{note} | {e['parameters']['total'] / 1e6:.1f}M | {_f(e['ms_per_step'])} | "
            f"{met} | {_f(e['samples_per_s'], '{:.0f}')} | {_f(e['peak_mem_mb'], '{:.0f}')} | "
            f"{part('encoder')} | {part('denoiser')} | {part('decoder')} | {part('other')} | "
            f"{_f(s.get('optimizer'))} |"
        )
    foot = (
        "\n\\* MET extrapolated from the mean step (truncated epoch). † captured with "
        "`diffusion.active_blades_only=false` (the active-blade ε-MSE is not capturable).\n"
    )
    rat = ""
    if result.get("ratios"):
        rat = (
            "\n| ratio | numerator | MET ratio | step ratio | paper | target | met |\n"
            "|---|---|---|---|---|---|---|\n"
            + "\n".join(
                f"| {r['ratio']} | {r['numerator']} | {r['met_ratio']:.2f}× | "
                f"{r['step_ratio']:.2f}× | {r['paper_label']} | ≤ {r['target']:.2f}× | "
                f"{'yes' if r['met'] else 'no'} |"
                for r in result["ratios"]
            )
            + "\n"
        )
    return head + "\n".join(lines) + "\n" + foot + rat + _trace_markdown(traces)


def _trace_markdown(traces: list[tuple[str, dict]], top: int = 8) -> str:
    """The ``trace`` entries: launches and busy time per step, then the heaviest kernels."""
    if not traces:
        return ""
    out = [
        "\n### Where the step's time goes (`--modes trace`, torch.profiler, "
        f"{traces[0][1].get('trace_steps', TRACE_STEPS)} eager steps)\n",
        "| entry | launches / step | busy ms / step | wall ms / step "
        "| heaviest (ms / step, calls) |",
        "|---|---|---|---|---|",
    ]
    for key, e in traces:
        if "error" in e:
            out.append(f"| {key} | error: {e['error'][:120]} | | | |")
            continue
        heavy = "; ".join(
            f"`{r['name'][:48]}` {r['ms']:.2f} ({r['calls']:.0f})" for r in e["top"][:top]
        )
        out.append(
            f"| {key} | {e['launches_per_step']:.0f} {e['timeline']} | "
            f"{e['busy_ms_per_step']:.2f} | {e['wall_ms_per_step']:.2f} | {heavy} |"
        )
    return "\n".join(out) + "\n"


# ============================================================================ convergence
class ConvergenceError(ValueError):
    """A run directory cannot be read (names the directory and the missing/bad file)."""


@dataclasses.dataclass
class RunRecord:
    """What the convergence report needs from one training run.

    ``points`` are ``(epoch, train_time_s, success)`` sorted by epoch; ``train_time_s`` is the
    cumulative forward+backward(+optimizer) time at that epoch (None when unknown).
    """

    run_dir: str
    task: str
    network: str
    points: list[tuple[int, float | None, float]]
    met_s: float | None
    epochs: int

    @property
    def final_success(self) -> float:
        return self.points[-1][2]


def _read_json(path: pathlib.Path, run_dir: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConvergenceError(
            f"run {str(run_dir)!r}: {path.name} is not valid JSON ({exc})"
        ) from None


def read_run(run_dir: str | pathlib.Path, evals: str = "eval*.json") -> RunRecord:
    """Read one run directory (``metrics.jsonl`` + ``summary.json``/``config.yaml`` + the
    evaluation JSONs matching ``evals``, each at the epoch its ``policy.epoch`` names).

    Success measured with different samplers (e.g. DDIM-16 for intermediate exports, DDPM-100
    for the final one) should not share a curve unless meant to: choose with ``evals``.

    Raises
    ------
    ConvergenceError
        Naming the run directory and the missing or malformed file.
    """
    d = pathlib.Path(run_dir)
    if not d.is_dir():
        raise ConvergenceError(f"run {str(d)!r}: not a directory")
    mpath = d / "metrics.jsonl"
    if not mpath.exists():
        raise ConvergenceError(
            f"run {str(d)!r}: missing metrics.jsonl (written by python -m hpga_fast.train)"
        )
    recs = []
    for n, line in enumerate(mpath.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            recs.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ConvergenceError(
                f"run {str(d)!r}: metrics.jsonl line {n} is not JSON ({exc})"
            ) from None
    summary = _read_json(d / "summary.json", d) if (d / "summary.json").exists() else {}
    task, network = summary.get("task"), summary.get("network")
    if (task is None or network is None) and (d / "config.yaml").exists():
        import yaml

        cfg = yaml.safe_load((d / "config.yaml").read_text()) or {}
        task, network = task or cfg.get("task"), network or cfg.get("network")
    if task is None or network is None:
        raise ConvergenceError(
            f"run {str(d)!r}: missing summary.json and config.yaml (needed for task and network)"
        )
    epochs = [r for r in recs if not r.get("final_eval") and "epoch" in r]
    if not epochs:
        raise ConvergenceError(f"run {str(d)!r}: metrics.jsonl holds no epoch records")
    time_at = {int(r["epoch"]): r.get("train_time_s") for r in epochs}
    points: dict[int, tuple[int, float | None, float]] = {}
    for r in recs:
        if r.get("success") is not None:
            e = int(r["epoch"])
            points[e] = (e, r.get("train_time_s", time_at.get(e)), float(r["success"]))
    last_epoch = max(time_at)
    for p in sorted(d.glob(evals)):
        ev = _read_json(p, d)
        if "success_rate" not in ev:
            raise ConvergenceError(f"run {str(d)!r}: {p.name} has no 'success_rate'")
        e = (ev.get("policy") or {}).get("epoch")
        e = int(e) if e is not None else last_epoch
        if e not in points:
            points[e] = (e, time_at.get(e), float(ev["success_rate"]))
    if not points:
        raise ConvergenceError(
            f"run {str(d)!r}: no success measurements (no 'success' in metrics.jsonl and no "
            "eval*.json; evaluate with python -m hpga_fast.eval --checkpoint=RUN_DIR "
            "--out=RUN_DIR/eval.json)"
        )
    mets = [float(r["met_s"]) for r in epochs if r.get("met_s") is not None]
    met = summary.get("met_s")
    if met is None and mets:
        met = statistics.fmean(mets)
    return RunRecord(
        str(d),
        str(task),
        str(network),
        [points[e] for e in sorted(points)],
        None if met is None else float(met),
        last_epoch,
    )


def _order(items, order) -> list:
    return sorted(items, key=lambda x: (order.index(x) if x in order else len(order), x))


def convergence_table(runs: list[RunRecord]) -> dict:
    """Mean final success per (network, task) and mean MET per (network, task)."""
    cells: dict[str, dict[str, dict]] = {}
    for r in runs:
        c = cells.setdefault(r.network, {}).setdefault(
            r.task, {"success": [], "met_s": [], "epochs": [], "runs": []}
        )
        c["success"].append(r.final_success)
        if r.met_s is not None:
            c["met_s"].append(r.met_s)
        c["epochs"].append(r.epochs)
        c["runs"].append(r.run_dir)
    table = {}
    for net, by_task in cells.items():
        table[net] = {}
        for task, c in by_task.items():
            table[net][task] = {
                "success": statistics.fmean(c["success"]),
                "met_s": statistics.fmean(c["met_s"]) if c["met_s"] else None,
                "epochs": max(c["epochs"]),
                "n_runs": len(c["success"]),
                "runs": c["runs"],
            }
    return table


def convergence_markdown(table: dict, plots: dict[str, list[str]], command: str) -> str:
    """Paper layout: rows networks, columns tasks (success, paper value in brackets), MET."""
    tasks = _order({t for v in table.values() for t in v}, TASK_ORDER)
    nets = _order(table, NETWORK_ORDER)
    head = (
        f"Command: `{command}`\n\n"
        "Success = last evaluated success rate of each run (mean over runs; paper's state-based "
        "value in brackets). MET = mean s/epoch of forward+backward+optimizer on the run's card "
        "(paper: RTX 4090, mean over all tasks).\n\n"
        "| network | " + " | ".join(tasks) + " | MET s/epoch |\n"
        "|---|" + "---|" * len(tasks) + "---|\n"
    )
    lines = []
    for net in nets:
        cells = []
        mets = []
        for t in tasks:
            c = table[net].get(t)
            paper = PAPER_SUCCESS.get(net, {}).get(t)
            ref = f" ({paper:.2f})" if paper is not None else ""
            if c is None:
                cells.append("–" + ref)
                continue
            n = f" n={c['n_runs']}" if c["n_runs"] > 1 else ""
            cells.append(f"{c['success']:.2f}{ref} @{c['epochs']}ep{n}")
            if c["met_s"] is not None:
                mets.append(f"{t} {c['met_s']:.2f}")
        pm = PAPER_MET.get(net)
        met = ", ".join(mets) or "–"
        if pm is not None:
            met += f" ({pm:.2f})"
        lines.append(f"| {net} | " + " | ".join(cells) + f" | {met} |")
    imgs = ""
    for task in _order(plots, TASK_ORDER):
        imgs += f"\n**{task}**\n\n" + "".join(f"![{task}]({p})\n" for p in plots[task])
    return head + "\n".join(lines) + "\n" + imgs


def plot_runs(runs: list[RunRecord], out_dir: pathlib.Path) -> dict[str, list[pathlib.Path]]:
    """Per task: ``convergence-<task>-epoch.png`` and ``convergence-<task>-time.png``."""
    try:
        import matplotlib
    except ImportError:
        log.warning("matplotlib is not installed (pip install matplotlib): no convergence plots")
        return {}
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    by_task: dict[str, list[RunRecord]] = {}
    for r in runs:
        by_task.setdefault(r.task, []).append(r)
    written: dict[str, list[pathlib.Path]] = {}
    for task, rs in by_task.items():
        written[task] = []
        for kind in ("epoch", "time"):
            fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
            for r in sorted(rs, key=lambda r: (_order([r.network], NETWORK_ORDER), r.run_dir)):
                pts = r.points
                if kind == "time":
                    pts = [p for p in pts if p[1] is not None]
                    xs = [p[1] / 60.0 for p in pts]
                else:
                    xs = [p[0] for p in pts]
                if not pts:
                    continue
                label = (
                    r.network
                    if len([x for x in rs if x.network == r.network]) == 1
                    else (f"{r.network} ({pathlib.Path(r.run_dir).name})")
                )
                ax.plot(xs, [p[2] for p in pts], marker="o", label=label)
            ax.set_xlabel("epoch" if kind == "epoch" else "training time (fwd+bwd), min")
            ax.set_ylabel("success rate")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{task}: success vs {'epoch' if kind == 'epoch' else 'training time'}")
            ax.grid(alpha=0.3)
            ax.legend()
            fig.tight_layout()
            path = out_dir / f"convergence-{task}-{kind}.png"
            tmp = path.with_name(path.stem + ".tmp.png")
            fig.savefig(tmp)
            plt.close(fig)
            os.replace(tmp, path)
            written[task].append(path)
    return written


def run_convergence(args) -> dict:
    runs = [read_run(d, args.evals) for d in args.run_dirs]
    out_dir = pathlib.Path(args.out_dir)
    plots = plot_runs(runs, out_dir)
    table = convergence_table(runs)
    readme = pathlib.Path(args.readme)
    rel = {}
    for task, paths in plots.items():
        rel[task] = [os.path.relpath(p, readme.parent) for p in paths]
    result = {
        "command": args.command,
        "table": table,
        "runs": [dataclasses.asdict(r) for r in runs],
        "plots": {t: [str(p) for p in ps] for t, ps in plots.items()},
    }
    md = convergence_markdown(table, rel, args.command)
    atomic_write(pathlib.Path(args.out), json.dumps(result, indent=1))
    log.info("wrote %s and %d plots\n%s", args.out, sum(len(v) for v in plots.values()), md)
    if not args.no_readme:
        update_readme_section("convergence", md, readme)
    return result


# ============================================================================ CLI
def _csv(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def _model_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpga_fast.profile model",
        description="policy training-step profiling (see module doc)",
    )
    p.add_argument("--task", default="stack")
    p.add_argument("--networks", default="unet,transformer,pgatr,hpga_u,hpga_t")
    p.add_argument("--backends", default="reference,compile,triton")
    p.add_argument("--epochs", type=int, default=1, help="timed full epochs per entry")
    p.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    p.add_argument(
        "--max-steps",
        type=int,
        default=0,
        help="cap timed steps per epoch (MET then extrapolated); 0 = full epochs",
    )
    p.add_argument("--graph", action="store_true", help="also time a CUDA-graph captured step")
    p.add_argument(
        "--compile-step",
        action="store_true",
        help="also time torch.compile(compute_loss, mode='reduce-overhead')",
    )
    p.add_argument(
        "--modes",
        default="",
        help="explicit modes, e.g. graph,trace (overrides --graph/--compile-step); trace = "
        "torch.profiler of a few eager steps: launches and the heaviest kernels",
    )
    p.add_argument(
        "--no-split", dest="split", action="store_false", help="eager without the split hooks"
    )
    p.add_argument(
        "--precision",
        choices=FP32_PRECISIONS,
        default="tf32",
        help="fp32 math, the same for every network: tf32 (default) = TF32 matmuls, cuDNN convs "
        "and Triton GEMMs; ieee = exact fp32 everywhere; torch = torch's mixed defaults "
        "(cuDNN convs TF32, matmuls exact)",
    )
    p.add_argument(
        "--tf32", dest="precision", action="store_const", const="tf32", help="--precision=tf32"
    )
    p.add_argument(
        "--preset",
        default=None,
        help="preset instead of <task>_<network> (e.g. tiny), same for every network",
    )
    p.add_argument("--out", default=None, help="json (default profiling/results/model-<card>.json)")
    p.add_argument("--merge", action="store_true", help="add entries to an existing --out file")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm bars")
    p.add_argument(
        "--render",
        default=None,
        metavar="JSON",
        help="only write the README table of an existing result file",
    )
    p.add_argument("--readme", default=str(PROFILING / "README.md"))
    p.add_argument("--no-readme", action="store_true")
    return p


def _convergence_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpga_fast.profile convergence",
        description="success vs epoch / training time from run dirs",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument(
        "--evals",
        default="eval*.json",
        help="which evaluation JSONs of each run to read (glob), e.g. 'ddim16-*.json'",
    )
    p.add_argument("--out-dir", default=str(PROFILING / "plots"), help="PNG folder")
    p.add_argument("--out", default=str(RESULTS / "convergence.json"))
    p.add_argument("--readme", default=str(PROFILING / "README.md"))
    p.add_argument("--no-readme", action="store_true")
    return p


def main(argv: list[str]) -> int:
    """``argv[0]`` is ``model`` or ``convergence``; the rest are that command's flags."""
    if not argv or argv[0] not in ("model", "convergence"):
        raise SystemExit("usage: python -m hpga_fast.profile {model,convergence} ...")
    cmd, rest = argv[0], list(argv[1:])
    command = "python -m hpga_fast.profile " + " ".join([cmd, *rest])
    if cmd == "convergence":
        args = _convergence_parser().parse_args(rest)
        args.command = command
        try:
            run_convergence(args)
        except ConvergenceError as exc:
            log.error("%s", exc)
            return 2
        return 0
    args, overrides = _model_parser().parse_known_args(rest)
    bad = [o for o in overrides if not o.startswith("--")]
    if bad:
        log.error("unexpected arguments %s (config overrides look like --data.path=...)", bad)
        return 2
    if args.render:
        result = json.loads(pathlib.Path(args.render).read_text())
        md = model_markdown(result)
        log.info("%s", md)
        update_readme_section(f"model-{result['card']}", md, pathlib.Path(args.readme))
        return 0
    modes = _csv(args.modes) or (
        ("eager",)
        + (("graph",) if args.graph else ())
        + (("compile_step",) if args.compile_step else ())
    )
    opts = ModelOptions(
        task=args.task,
        networks=_csv(args.networks),
        backends=_csv(args.backends),
        modes=modes,
        epochs=args.epochs,
        warmup=args.warmup,
        max_steps=args.max_steps,
        preset=args.preset,
        overrides=tuple(overrides),
        precision=args.precision,
        split=args.split,
    )
    _PROGRESS["on"] = args.progress
    out = pathlib.Path(args.out) if args.out else RESULTS / f"model-{card_name()}.json"
    previous = json.loads(out.read_text()) if args.merge and out.exists() else None
    if previous is not None:
        was = _result_precision(previous)
        if was != opts.precision:
            log.error("--merge: %s was measured with --precision=%s, this run uses %s; write "
                      "another --out instead", out, was, opts.precision)
            return 2

    def write_partial(doc: dict) -> None:
        if previous is None:  # a merge target is only rewritten once, complete
            atomic_write(out, json.dumps(doc, indent=1))

    try:
        result = run_model(opts, command, on_entry=write_partial)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    if previous is not None:
        old = previous
        old_nets = old.get("networks", {})
        for k, v in old_nets.items():
            result["networks"].setdefault(k, v)
        eager_unet = result["networks"].get(entry_key("unet", "none", "eager"))
        if eager_unet is not None and "error" in eager_unet:
            eager_unet = None
        result["ratios"] = _ratio_rows(result["networks"], eager_unet)
        result["command"] = f"{old.get('command', '')} ; {command}"
    atomic_write(out, json.dumps(result, indent=1))
    md = model_markdown(result)
    log.info("wrote %s\n%s", out, md)
    if not args.no_readme:
        update_readme_section(f"model-{result['card']}", md, pathlib.Path(args.readme))
    return 0
