"""One training run from a config: the run directory (lock, resume), data, the epoch loop with
its checkpoints, exports and evaluations, and the summary (:func:`train`)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from hpga_fast import ops
from hpga_fast.cli import UserError
from hpga_fast.config import Config
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import distributed as ddp
from hpga_fast.train.captured import resolve_cuda_graph
from hpga_fast.train.checkpoint import load_checkpoint_file
from hpga_fast.train.data import (
    load_training_tensors,
    load_validation_tensors,
    robosuite_available,
)
from hpga_fast.train.rundir import open_run_dir, resume_config
from hpga_fast.train.trainer import _TB, Trainer, _append_jsonl, resolve_device

__all__ = ["TrainingInterrupted", "evaluate_export", "train"]

log = logging.getLogger("hpga_fast.train")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`, with what a resume would continue from.

    Attributes
    ----------
    out_dir : Path
        The run directory.
    checkpoint : Path or None
        The last checkpoint written (by this call or the run it resumed), None before the first.
    saved_at : (epoch, step) or None
        Where that checkpoint stands.
    epoch, epochs : int or None
        The epochs completed when interrupted (None before the trainer existed) and the total.
    """

    def __init__(self, out_dir: Path, checkpoint: Path | None, saved_at: tuple[int, int] | None,
                 epoch: int | None, epochs: int) -> None:  # fmt: skip
        super().__init__(f"training interrupted in {out_dir}")
        self.out_dir, self.checkpoint, self.saved_at = out_dir, checkpoint, saved_at
        self.epoch, self.epochs = epoch, epochs


def _backend_ctx(name: str):
    """``hpga_fast.backend(name)``; "auto" leaves the library's default in place."""
    if name == "auto":
        return contextlib.nullcontext()
    import hpga_fast

    return hpga_fast.backend(name)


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


def evaluate_export(
    cfg: Config, export_dir: Path, rollouts: int | None = None, video_dir: Path | None = None
) -> dict | None:
    """Rollouts of an exported policy (CPU worker processes); None when robosuite is missing.

    With ``eval.video=N`` the first N rollouts are filmed into ``video_dir``
    (:mod:`hpga_fast.envs.video`), whose name the result's ``video_dir`` then holds.
    """
    if not robosuite_available():
        log.warning(
            "robosuite is not importable: skipping rollout evaluation (evaluate later on a CPU "
            "host with: python -m hpga_fast.eval --checkpoint=%s)",
            export_dir,
        )
        return None
    from hpga_fast.eval import run_rollouts

    video = cfg.eval.video if video_dir is not None else 0
    res = run_rollouts(export_dir, cfg, rollouts=rollouts, video=video, video_dir=video_dir)
    if video:
        res["video_dir"] = Path(video_dir).name  # beside the run's JSON files: relative to them
    return res


def train(
    cfg: Config,
    data: dict[str, torch.Tensor] | None = None,
    layout: TokenLayout | None = None,
    stop_after_epochs: int | None = None,
    given: set[str] | None = None,
) -> dict:
    """Run (or resume) training as configured; returns a summary dict.

    ``data``/``layout`` may be given directly (tests); otherwise they are loaded per ``cfg``.
    Ctrl-C raises :class:`TrainingInterrupted` (a KeyboardInterrupt) naming the last checkpoint.
    ``stop_after_epochs`` ends this call after that many epochs *of this call* without the
    final export/evaluation, as if the process had been killed right after a checkpoint
    (tests use it to check that ``--resume`` reproduces an unbroken run). ``given``: the dotted
    keys the command line set (:func:`hpga_fast.config.given_keys`), which a resumed run
    compares with its checkpoint's config; None: all of ``cfg``'s.

    Raises
    ------
    UserError
        The run directory, the checkpoint, the data or the resume flags do not fit
        (:mod:`hpga_fast.train.rundir`); nothing is trained then.
    NonFiniteLoss
        A loss or gradient norm was NaN/Inf; the last good checkpoint is kept.

    Under ``torchrun`` (``WORLD_SIZE`` set) this joins the process group and trains with
    DistributedDataParallel (:mod:`hpga_fast.train.distributed`); only rank 0 writes files.
    """
    with ddp.process_group(ddp.device_for_rank(resolve_device(cfg.device))):
        ddp.quiet_other_ranks()
        out_dir = cfg.resolved_out_dir()
        ckpt = out_dir / "checkpoint.pt"
        state = None
        if cfg.resume:  # the checkpoint's config wins (hpga_fast.train.rundir)
            state = _on_main(lambda: load_checkpoint_file(ckpt) if ckpt.exists() else None)
        if state is not None:
            cfg = resume_config(state["config"], cfg, given, ckpt, int(state["epoch"]))
        elif cfg.resume:
            log.warning("--resume given but %s does not exist: starting a new run", ckpt)
        # Refuses a non-empty out_dir (unless resume/overwrite) and locks it while training.
        run = _on_main(lambda: open_run_dir(out_dir, cfg.resume, cfg.overwrite), share=False)
        # Done with: a config.yaml reused with --config must not overwrite another run unasked.
        cfg = dataclasses.replace(cfg, overwrite=False)
        progress: dict = {}  # the trainer, once it exists (for an interrupt's report)
        try:
            return _train(cfg, data, layout, stop_after_epochs, state, progress)
        except KeyboardInterrupt:
            raise _interrupted(cfg, out_dir, ckpt, state, progress.get("trainer")) from None
        finally:
            progress.clear()  # the trainer and its DDP wrapper go before the group (process_group)
            if run is not None:
                run.close()


def _interrupted(cfg: Config, out_dir: Path, ckpt: Path, state: dict | None,
                 trainer: Trainer | None) -> TrainingInterrupted:  # fmt: skip
    saved_at = None if trainer is None else trainer.saved_at
    if saved_at is None and state is not None:  # resumed, interrupted before the state loaded
        saved_at = (int(state["epoch"]), int(state["step"]))
    epoch = None if trainer is None else max(trainer.epoch, saved_at[0] if saved_at else 0)
    return TrainingInterrupted(out_dir, ckpt if saved_at is not None else None, saved_at,
                               epoch, cfg.train.epochs)  # fmt: skip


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


def _fuses_blocks(cfg: Config) -> bool:
    """``train.fused_blocks`` resolved: as given, else fused exactly where steps run eager (the
    per-op kernels measured faster in a captured step, the fused ones in an eager step)."""
    t = cfg.train
    if t.fused_blocks is not None:
        return bool(t.fused_blocks)
    device = ddp.device_for_rank(resolve_device(cfg.device))
    return not resolve_cuda_graph(t.cuda_graph, device, ddp.is_distributed(), t.compile)


def _train(
    cfg: Config,
    data: dict[str, torch.Tensor] | None,
    layout: TokenLayout | None,
    stop_after_epochs: int | None,
    state: dict | None,
    progress: dict,
) -> dict:
    with _backend_ctx(cfg.backend), ops.fused_blocks(_fuses_blocks(cfg)):
        if cfg.eval.video and robosuite_available():  # a missing GL library: now, not at eval
            from hpga_fast.envs.gl import render_backend
            from hpga_fast.envs.video import check_render

            _on_main(lambda: check_render(render_backend()))
        if data is None or layout is None:
            with ddp.main_first():  # rank 0 generates missing demos before the others read
                data, layout = load_training_tensors(cfg)
        if state is not None and state.get("layout") and TokenLayout(**state["layout"]) != layout:
            raise UserError(
                f"--resume: the data's token layout {layout} differs from the checkpoint's "
                f"{TokenLayout(**state['layout'])} ({str(cfg.resolved_out_dir())!r})"
            )
        val_data = load_validation_tensors(cfg, layout)
        trainer = Trainer(cfg, data, layout, val_data)
        progress["trainer"] = trainer
        cfg = trainer.cfg  # as resolved by the setup: what config.yaml and the exports record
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
            rec.update(trainer.validate())
            e = trainer.epoch
            log.info(
                "epoch %d/%d done: loss %.5f%s | MET %.2f s (wall %.2f s) | %.1f ms/step",
                e,
                cfg.train.epochs,
                rec["loss"],
                f" val_loss_eps {rec['val_loss_eps']:.5f}" if "val_loss_eps" in rec else "",
                rec["met_s"],
                rec["epoch_wall_s"],
                rec["ms_per_step"],
            )
            for k in ("val_loss_eps", "val_loss_dec", "val_loss"):
                if k in rec:
                    tb.scalar(f"epoch/{k}", rec[k], e)
            tb.scalar("epoch/loss", rec["loss"], e)
            tb.scalar("epoch/met_s", rec["met_s"], e)
            tb.scalar("epoch/wall_s", rec["epoch_wall_s"], e)
            evaluate_now = cfg.train.eval_every and e % cfg.train.eval_every == 0
            export_now = cfg.train.export_every and e % cfg.train.export_every == 0
            if main_rank and export_now and e < cfg.train.epochs and not evaluate_now:
                trainer.export(f"export_epoch{e}")
            if main_rank and evaluate_now and e < cfg.train.epochs:
                vdir = trainer.out_dir / f"eval_epoch{e}_videos"
                res = evaluate_export(cfg, trainer.export(f"export_epoch{e}"), video_dir=vdir)
                if res is not None:
                    rec["success"] = res["success_rate"]
                    tb.scalar("eval/success", res["success_rate"], e)
                    tb.videos(res, vdir, e)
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
        # every line is an epoch's here (the final evaluation's line comes after the summary)
        epochs = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
        mets = [r["met_s"] for r in epochs]
        summary = {
            "task": cfg.task,
            "network": cfg.network,
            "epochs": trainer.epoch,
            "steps": trainer.step,
            "met_s": float(np.mean(mets)) if mets else None,
            "val_loss_eps": epochs[-1].get("val_loss_eps") if epochs else None,
            "train_time_s": trainer.train_time_s,
            "train_wall_s": train_wall,
            "parameters": trainer.param_counts,
            "export": str(export_dir),
            "device": str(trainer.device),
            "world_size": trainer.world_size,
            "cuda_device": torch.cuda.get_device_name() if trainer.device.type == "cuda" else None,
        }
        if cfg.eval.after_training:
            vdir = trainer.out_dir / "eval_videos"  # hpga_fast.eval.video_dir_for(eval.json)
            last_eval = evaluate_export(cfg, export_dir, video_dir=vdir)
            if last_eval is not None:
                (trainer.out_dir / "eval.json").write_text(json.dumps(last_eval, indent=2))
                summary["success_rate"] = last_eval["success_rate"]
                tb.scalar("eval/success", last_eval["success_rate"], trainer.epoch)
                tb.videos(last_eval, vdir, trainer.epoch)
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
