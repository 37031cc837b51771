"""Train a diffusion policy: ``python -m hpga_fast.train [--key=value | --key value ...]``.

Flags are dotted keys into :class:`hpga_fast.config.Config` (:mod:`hpga_fast.flags`)::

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
Ctrl-C prints one line naming the last checkpoint and the command that resumes it (exit 130).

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

import logging
import shlex
import sys
import time

from hpga_fast.cli import UserError, exit_on_sigterm, run_cli
from hpga_fast.config import Config, given_keys, load_config
from hpga_fast.flags import help_text
from hpga_fast.train import distributed as ddp
from hpga_fast.train.run import TrainingInterrupted, train
from hpga_fast.train.trainer import NonFiniteLoss, resolve_device

__all__ = ["main"]

log = logging.getLogger("hpga_fast.train")

EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell's convention for Ctrl-C

_EXTRAS = {
    "preset": ("str", "configs/NAME.yaml (or a YAML path), applied over the defaults"),
    "config": ("str", "a YAML file applied over the preset; flags win over both"),
}


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ddp.quiet_other_ranks()  # under torchrun: INFO logs from rank 0 only
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        # Usage plus every settable key with its type, default and help line.
        sys.stdout.write(help_text(Config, __doc__, extras=_EXTRAS))
        return 0
    exit_on_sigterm()  # finally blocks run: the lock, temp files, a demo generator child
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    import yaml

    from hpga_fast.envs.gl import NO_GL, use_backend

    # this process renders nothing (rollout workers set their own; OSMesa's LLVM here would
    # also crash the later triton import: hpga_fast.envs.gl)
    use_backend(NO_GL)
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
    except TrainingInterrupted as e:  # Ctrl-C: one line from rank 0, nothing from the others
        if ddp.env_info().rank == 0:  # (the process group is gone by now: torchrun's env)
            log.error("%s", interrupt_message(e, argv))
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:  # before the run directory was opened (nothing trained)
        if ddp.env_info().rank == 0:
            log.error("training interrupted before the run started: nothing was trained")
        return EXIT_INTERRUPTED
    log.info("total wall time %.1f s", time.perf_counter() - t0)
    if "success_rate" in summary:
        log.info("success rate %.3f", summary["success_rate"])
    return 0


def interrupt_message(e: TrainingInterrupted, argv: list[str]) -> str:
    """The one line a Ctrl-C of ``train`` prints: where training stood, the last checkpoint and
    the command that continues from it (or, before the first checkpoint, starts again)."""
    launch = "python -m hpga_fast.train"
    if ddp.env_info().launched:
        launch = "torchrun [the same launch options] -m hpga_fast.train"
    where = "" if e.epoch is None else f" during epoch {e.epoch + 1} of {e.epochs}"
    if e.epoch is not None and e.epoch >= e.epochs:
        where = " after the last epoch (exporting or evaluating)"
    if e.checkpoint is None:
        again = shlex.join([*[a for a in argv if a not in ("--resume", "--overwrite")],
                            "--overwrite"])  # fmt: skip
        return (
            f"training interrupted{where}, before the first checkpoint: nothing to resume in "
            f"{str(e.out_dir)!r}; start again with: {launch} {again}"
        )
    epoch, step = e.saved_at
    out = shlex.quote(f"--out_dir={e.out_dir}")
    return (
        f"training interrupted{where}; last checkpoint {str(e.checkpoint)!r} (epoch {epoch}, "
        f"step {step}); continue with: {launch} {out} --resume"
    )
