"""Data-parallel scaling: ``python -m hpga_fast.profile ddp ...`` (issue 8).

The runs and the CLI; the plan (process counts, batches, steps, devices, threads) is checked
in :mod:`hpga_fast.profile.ddp_plan`, the numbers are computed in
:mod:`hpga_fast.profile.ddp_report`.

Trains the same preset with 1, 2, ... processes under ``torchrun`` (DistributedDataParallel,
:mod:`hpga_fast.train.distributed`) plus one plain single-process run, and reports the steady
samples/s of each, the scaling efficiency and how far each loss curve strays from the
1-process one::

    python -m hpga_fast.profile ddp [--task=stack] [--network=hpga_u] [--preset=NAME]
        [--nprocs=1,2] [--batch-per-proc=256] [--steps=500] [--log-every=10]
        [--scaling=weak|strong] [--device=auto|cpu|cuda] [--backend=auto]
        [--data.path=...] [--work-dir=runs/ddp] --out=JSON [--readme=FILE]
        [--extra='--train.lr=1e-4 ...']

Every run is a child process (``python -m torch.distributed.run --standalone
--nproc_per_node=N -m hpga_fast.train ...``, or plain ``python -m hpga_fast.train ...`` for the
``plain`` baseline); nothing of the trainer is imported here, so what is measured is exactly
what a user launches. Each run keeps its ``train.log``, ``intervals.jsonl`` and
``summary.json`` under ``<work-dir>/<preset>-<scaling>/<label>/``.

Scaling modes
    ``weak`` (default, what the issue asks): every process trains on ``--batch-per-proc`` rows,
    so N processes use the global batch ``N * batch_per_proc``. The loss curves then belong to
    different global batches: close in trend, not equal point by point.
    ``strong``: the global batch stays ``batch_per_proc * max(nprocs)`` for every N (it must
    divide by every N). By the design of :mod:`hpga_fast.train.distributed` the curves are then
    equal to float rounding (dropout aside), so the comparison doubles as a correctness check.

Steps
    Every run makes exactly ``--steps`` optimisation steps, as ``E`` epochs of ``S`` steps:
    ``S`` is the largest divisor of ``steps`` that is at most ``min(50, steps // 2)``, so there
    are always at least two epochs (the first is discarded as warm-up, see below) and the same
    step grid for every N. The run's ``summary.json`` must report ``steps`` steps; a dataset
    too small for ``S`` global batches per epoch is an error, not a silently shorter run.

Numbers
    steady samples/s: median of the per-interval global samples/s of ``intervals.jsonl``
    (wall clock between log lines, rank 0) after dropping the first epoch's intervals, which
    carry start-up, allocator warm-up, Triton autotuning and CUDA-graph capture.
    ms/step: median of the same intervals.
    efficiency(N) = sps(N) / (N * sps(1)), against the ``torchrun`` N=1 run, so the DDP
    machinery present at N=1 cancels; the ``plain`` run shows what that machinery costs.
    curve gap: at the logged steps both runs share, mean and max of ``|loss_N - loss_1|`` and of
    the same divided by ``|loss_1|`` (each logged loss is one step's global-batch loss, not an
    interval mean, so weak-scaling gaps include that step's sampling noise).

Threads on CPU
    The processes share the host's cores, so CPU numbers show gloo/DDP overhead and core
    contention, not GPU scaling. Each child gets ``OMP_NUM_THREADS = max(1, cpu_count // N)``
    and the same value as ``--cpu_threads`` (the trainer otherwise takes torch's default threads
    divided by the local ranks); ``--extra=--cpu_threads=K`` overrides the latter. On CUDA the
    environment is left as is (torchrun sets ``OMP_NUM_THREADS=1`` itself when unset) and N may
    not exceed the number of visible GPUs.

Results: the ``--out`` JSON (atomic write) and, only with ``--readme FILE``, a table in FILE
between ``<!-- ddp-<card>-x<maxN>:start/end -->`` markers.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pathlib
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence

import torch

from hpga_fast.atomic import atomic_write
from hpga_fast.cli import run_cli
from hpga_fast.flags import parse
from hpga_fast.profile.args import DdpArgs
from hpga_fast.profile.common import card_name, update_readme_section
from hpga_fast.profile.ddp_plan import (
    check_devices,
    global_batches,
    parse_nprocs,
    steps_per_epoch,
    threads_for,
)
from hpga_fast.profile.ddp_report import (
    build_result,
    loss_curve,
    markdown,
    read_intervals,
    steady_rate,
)

__all__ = ["RunFailed", "ScalingOptions", "main", "run_scaling", "train_command"]

log = logging.getLogger(__name__)

# Environment torchrun sets for its children; a parent that runs under torchrun itself must not
# hand them on, or the plain baseline would believe it is one rank of the parent's job.
_DIST_ENV = (
    "RANK",
    "WORLD_SIZE",
    "LOCAL_RANK",
    "LOCAL_WORLD_SIZE",
    "GROUP_RANK",
    "ROLE_RANK",
    "ROLE_WORLD_SIZE",
    "MASTER_ADDR",
    "MASTER_PORT",
    "TORCHELASTIC_RUN_ID",
)


class RunFailed(RuntimeError):
    """A training run exited non-zero or did not produce what was asked of it."""


# ------------------------------------------------------------------------------ running
@dataclasses.dataclass(frozen=True)
class ScalingOptions:
    """What :func:`run_scaling` measures (see the module docstring for each field)."""

    task: str = "stack"
    network: str = "hpga_u"
    preset: str | None = None
    nprocs: tuple[int, ...] = (1, 2)
    batch_per_proc: int = 256
    steps: int = 500
    log_every: int = 10
    scaling: str = "weak"
    device: str = "auto"
    backend: str = "auto"
    data_path: str | None = None
    work_dir: str = "runs/ddp"
    extra: tuple[str, ...] = ()
    plain: bool = True
    seed: int = 0

    @property
    def preset_name(self) -> str:
        return self.preset or f"{self.task}_{self.network}"


def _child_env(threads: int | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _DIST_ENV}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def _extra_cpu_threads(extra: Sequence[str]) -> int | None:
    """A ``--cpu_threads=K`` among the pass-through flags (the last one wins, as in the CLI)."""
    val = None
    for a in extra:
        if a.startswith("--cpu_threads="):
            val = int(a.split("=", 1)[1])
    return val


def train_command(
    opts: ScalingOptions,
    n: int | None,
    global_batch: int,
    out_dir: pathlib.Path,
    threads: int | None,
) -> list[str]:
    """argv of one run: torchrun with ``n`` processes, or the plain trainer when ``n`` is None."""
    spe = steps_per_epoch(opts.steps)
    launcher = (
        [sys.executable, "-m", "hpga_fast.train"]
        if n is None
        else [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            f"--nproc_per_node={n}",
            "-m",
            "hpga_fast.train",
        ]
    )
    flags = [
        f"--preset={opts.preset_name}",
        f"--task={opts.task}",
        f"--network={opts.network}",
        f"--device={opts.device}",
        f"--backend={opts.backend}",
        f"--seed={opts.seed}",
        f"--out_dir={out_dir}",
        "--overwrite",  # train.log is already there, and a rerun replaces the run
        f"--train.batch_size={global_batch}",
        f"--train.epochs={opts.steps // spe}",
        f"--train.max_steps_per_epoch={spe}",
        f"--train.log_every={opts.log_every}",
        # Only the last epoch's checkpoint; no exports, evaluations or bars between epochs.
        f"--train.checkpoint_every={opts.steps // spe}",
        "--train.export_every=0",
        "--train.eval_every=0",
        "--train.progress=false",
        "--train.tensorboard=false",
        "--eval.after_training=false",
    ]
    if threads is not None:
        # The trainer sets torch's threads to cpu_threads (default: its share of the cores) on
        # CPU, which would override OMP_NUM_THREADS; pass the same count so the recorded threads
        # are the ones used.
        flags.append(f"--cpu_threads={threads}")
    if opts.data_path:
        flags.append(f"--data.path={opts.data_path}")
    return launcher + flags + list(opts.extra)  # pass-through last: the user's flags win


def _tail(path: pathlib.Path, lines: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def run_one(opts: ScalingOptions, label: str, global_batch: int, root: pathlib.Path) -> dict:
    """Launch one run (``label`` "plain" or the process count), wait, and measure it.

    Raises
    ------
    RunFailed
        On a non-zero exit, missing outputs, or a step count other than ``opts.steps``; the
        message names the run and ends with the tail of its log.
    """
    n = 1 if label == "plain" else int(label)
    out_dir = root / ("plain" if label == "plain" else f"x{n}")
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("intervals.jsonl", "summary.json", "metrics.jsonl", "checkpoint.pt"):
        # A previous run's files must not pass for this one's (the trainer would also resume
        # from a stale checkpoint only with --resume, but the summary check below reads it).
        (out_dir / stale).unlink(missing_ok=True)
    threads = threads_for(n, opts.device)
    cmd = train_command(opts, None if label == "plain" else n, global_batch, out_dir, threads)
    log_path = out_dir / "train.log"
    what = "plain run (1 process, no torchrun)" if label == "plain" else f"torchrun N={n}"
    log.info(
        "%s: started, global batch %d, %s; log %s",
        what,
        global_batch,
        f"OMP_NUM_THREADS={threads}" if threads is not None else "threads untouched",
        log_path,
    )
    t0 = time.perf_counter()
    with open(log_path, "w") as fh:
        fh.write("$ " + shlex.join(cmd) + "\n")
        fh.flush()
        rc = subprocess.run(
            cmd, env=_child_env(threads), stdout=fh, stderr=subprocess.STDOUT
        ).returncode
    wall = time.perf_counter() - t0

    def fail(why: str) -> RunFailed:
        return RunFailed(f"{what} {why}; log {log_path}, last lines:\n{_tail(log_path)}")

    if rc != 0:
        raise fail(f"failed with exit code {rc}")
    intervals, summary_path = out_dir / "intervals.jsonl", out_dir / "summary.json"
    if not intervals.exists() or not summary_path.exists():
        raise fail("exited 0 but wrote no intervals.jsonl / summary.json")
    summary = json.loads(summary_path.read_text())
    if summary.get("steps") != opts.steps:
        raise fail(
            f"made {summary.get('steps')} steps, not {opts.steps}: the dataset holds fewer than "
            f"{steps_per_epoch(opts.steps)} global batches of {global_batch}"
        )
    ws = 1 if label == "plain" else n
    if summary.get("world_size") != ws:
        raise fail(f"reports world_size {summary.get('world_size')}, expected {ws}")
    records = read_intervals(intervals)
    try:
        rate = steady_rate(records)
    except ValueError as exc:
        raise fail(str(exc)) from None
    extra_threads = _extra_cpu_threads(opts.extra)
    entry = {
        "world_size": ws,
        "launcher": "plain" if label == "plain" else "torchrun",
        "global_batch": global_batch,
        "batch_per_proc": global_batch // ws,
        "samples_per_s": rate["samples_per_s"],
        "ms_per_step": rate["ms_per_step"],
        "steady_intervals": rate["intervals"],
        "warmup_intervals": rate["discarded"],
        "curve": loss_curve(records),
        "omp_threads": threads,
        "cpu_threads": extra_threads if extra_threads is not None else threads,
        "wall_s": wall,
        "met_s": summary.get("met_s"),
        "cuda_device": summary.get("cuda_device"),
        "out_dir": str(out_dir),
        # "python" for the interpreter's path: the JSON is committed, the log has the full argv.
        "command": shlex.join(["python", *cmd[1:]]),
    }
    log.info(
        "%s: done in %.0f s: %.0f samples/s, %.1f ms/step (median of %d intervals)",
        what,
        wall,
        entry["samples_per_s"],
        entry["ms_per_step"],
        rate["intervals"],
    )
    return entry


def run_scaling(opts: ScalingOptions, command: str) -> dict:
    """Run the plain baseline and every N of ``opts.nprocs``; return the result document.

    Raises
    ------
    ValueError
        On bad options (see :func:`global_batches`, :func:`check_devices`,
        :func:`steps_per_epoch`).
    RunFailed
        When a run fails.
    """
    device = check_devices(opts.nprocs, opts.device)
    opts = dataclasses.replace(opts, device=device)
    batches = global_batches(opts.nprocs, opts.batch_per_proc, opts.scaling)
    spe = steps_per_epoch(opts.steps)
    if opts.log_every < 1:
        raise ValueError(f"--log-every must be >= 1, got {opts.log_every}")
    ncpu = os.cpu_count() or 1
    if device == "cpu":
        log.warning(
            "CPU: the processes share this host's %d cores (each gets max(1, %d // N) threads), "
            "so these numbers show gloo/DDP overhead and core contention, not GPU scaling%s",
            ncpu,
            ncpu,
            f"; N={max(opts.nprocs)} oversubscribes the cores" if max(opts.nprocs) > ncpu else "",
        )
    root = pathlib.Path(opts.work_dir).resolve() / f"{opts.preset_name}-{opts.scaling}"
    labels = (["plain"] if opts.plain else []) + [str(n) for n in opts.nprocs]
    runs = {}
    for label in labels:
        gb = batches[1] if label == "plain" else batches[int(label)]
        runs[label] = run_one(opts, label, gb, root)
    cuda = next((r["cuda_device"] for r in runs.values() if r.get("cuda_device")), None)
    note = (
        "Weak scaling: each N trains a different global batch (N × rows/process), so the loss "
        "curves agree in trend, not point by point."
        if opts.scaling == "weak"
        else "Strong scaling: one global batch for every N, so by the DDP design the curves "
        "agree to float rounding (dropout aside)."
    )
    meta = {
        "card": "cpu" if device == "cpu" else card_name(),
        "device_name": cuda or (f"cpu ({ncpu} cores)" if device == "cpu" else card_name()),
        "torch": torch.__version__,
        "command": command,
        "task": opts.task,
        "network": opts.network,
        "preset": opts.preset_name,
        "device": device,
        "backend": opts.backend,
        "scaling": opts.scaling,
        "steps": opts.steps,
        "steps_per_epoch": spe,
        "epochs": opts.steps // spe,
        "log_every": opts.log_every,
        "batch_per_proc": opts.batch_per_proc,
        "cpu_count": ncpu,
        "extra": list(opts.extra),
        "steady": "median over the log intervals after epoch 1 (warm-up discarded)",
        "note": note,
    }
    return build_result(meta, runs)


# ------------------------------------------------------------------------------ CLI
def options_from_args(args: DdpArgs) -> ScalingOptions:
    """:class:`ScalingOptions` from parsed flags (validates ``--nprocs``)."""
    return ScalingOptions(
        task=args.task,
        network=args.network,
        preset=args.preset,
        nprocs=parse_nprocs(args.nprocs),
        batch_per_proc=args.batch_per_proc,
        steps=args.steps,
        log_every=args.log_every,
        scaling=args.scaling,
        device=args.device,
        backend=args.backend,
        data_path=args.data.path,
        work_dir=args.work_dir,
        extra=tuple(a for s in args.extra for a in shlex.split(s)),
        plain=not args.no_plain,
        seed=args.seed,
    )


def main(argv: list[str]) -> int:
    """``python -m hpga_fast.profile ddp`` (``argv``: the flags after ``ddp``)."""
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    args, _ = parse(argv, DdpArgs, dashes=True)
    command = "python -m hpga_fast.profile " + shlex.join(["ddp", *argv])
    try:
        opts = options_from_args(args)
        result = run_scaling(opts, command)
    except (ValueError, RunFailed) as exc:
        log.error("%s", exc)
        return 2
    out = pathlib.Path(args.out)
    atomic_write(out, json.dumps(result, indent=1))
    md = markdown(result)
    log.info("wrote %s\n%s", out, md)
    if args.readme:
        update_readme_section(
            f"ddp-{result['card']}-x{max(opts.nprocs)}", md, pathlib.Path(args.readme)
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    raise SystemExit(main(sys.argv[1:]))
