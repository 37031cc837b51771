"""Run a grid's cells: generate-if-missing -> train -> evaluate -> record, one cell at a time.

Per cell (``<runs_dir>/<cell>/`` holds the run, ``<runs_dir>/<cell>.cell.json`` says this runner
made it and with which trainer flags):

* recorded (``<out_dir>/<grid>/<cell>.json`` exists): skipped.
* trained (``summary.json`` and ``export/`` present): only the missing evaluations run.
* killed with a checkpoint: the trainer continues it (``--resume``), then evaluation.
* killed before its first checkpoint (run folder of this runner, no ``checkpoint.pt``): the folder
  is removed and the cell starts afresh. A run folder this runner did not make is never touched
  (the cell fails with a message instead).
* new: demos are generated if missing (the trainer's generator, seed 0 for every cell, so that
  which cell runs first does not change the data), then training.

After training, the final export's open-loop fit (``eval.open_loop_frames`` sampled chunks
against the cell's demos, :mod:`hpga_fast.openloop`; the record's ``open_loop`` column) runs
before the rollouts; a fit that fails is recorded as ``{"error": ...}`` and the rollouts still
run. Evaluation results are cached in the run folder (``experiment-eval/<point>.json``,
``experiment-eval/open-loop.json``), so a kill during a long evaluation loses only that one.
The record is written once, atomically, at the end. A cell that fails is logged and the next
one runs; ``run_grid`` reports which failed.

Seams for tests: ``train_fn(argv) -> exit code`` (default :func:`hpga_fast.train.main`),
``eval_fn(export_dir, **kw) -> result`` (default :func:`hpga_fast.eval.run_rollouts`) and
``fit_fn(export_dir, **kw) -> result`` (default :func:`hpga_fast.openloop.open_loop_fit`).
Cells in child processes, several at a time and under a deadline: :mod:`.parallel`.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hpga_fast.atomic import atomic_write
from hpga_fast.cli import OneLineError
from hpga_fast.experiment.grid import Cell, Grid, train_command
from hpga_fast.experiment.records import (
    DEFAULT_OUT,
    DEFAULT_RUNS,
    met_stats,
    provenance,
    record_path,
    write_record,
)
from hpga_fast.policy.export import is_export_dir

__all__ = [
    "CellError",
    "CellStatus",
    "RunOptions",
    "cell_status",
    "eval_points",
    "run_cell",
    "run_grid",
]

log = logging.getLogger("hpga_fast.experiment")

TrainFn = Callable[[list[str]], int]
EvalFn = Callable[..., dict]
FitFn = Callable[..., dict]


class CellError(RuntimeError):
    """A cell that cannot run as asked (message names the cell and the reason)."""


@dataclass
class RunOptions:
    """Where and how cells run (the CLI's flags)."""

    runs_dir: Path | None = None  # default runs/experiments/<grid>
    out_dir: Path = DEFAULT_OUT
    workers: int | None = None  # rollout worker processes (default: the config's eval.workers)
    device: str | None = None  # training device (default: the config's, "auto")
    eval_device: str = "cpu"  # where rollout workers run the policy
    commit: str | None = None  # the tree's commit where .git is absent (GPU host copies)
    command: str = ""  # the experiment command line, for the records
    # film the first N rollouts of each cell's final evaluation; one success and one failure
    # are kept beside the records (<out_dir>/<grid>/videos/), for the results page
    video: int = 0

    def runs_for(self, grid: Grid) -> Path:
        return Path(self.runs_dir) if self.runs_dir else DEFAULT_RUNS / grid.name


@dataclass
class CellStatus:
    """Where a cell stands. ``state``: recorded | trained | checkpoint | partial | foreign | new."""

    state: str
    run_dir: Path
    record: Path
    epochs_done: int = 0
    argv: list[str] = field(default_factory=list)


def _marker(run_dir: Path) -> Path:
    return run_dir.with_name(run_dir.name + ".cell.json")


def _epochs_logged(run_dir: Path) -> int:
    p = run_dir / "metrics.jsonl"
    if not p.is_file():
        return 0
    try:
        return met_stats(p)["epochs"]
    except (ValueError, KeyError):
        return 0


def cell_status(grid: Grid, cell: Cell, opts: RunOptions) -> CellStatus:
    run_dir = opts.runs_for(grid) / cell.id
    rec = record_path(opts.out_dir, grid.name, cell.id)
    argv = grid.train_argv(cell, run_dir, opts.device)
    st = CellStatus("new", run_dir, rec, argv=argv)
    if rec.is_file():
        st.state = "recorded"
    elif run_dir.exists():
        if not _marker(run_dir).is_file():
            st.state = "foreign"
        elif (run_dir / "summary.json").is_file() and is_export_dir(run_dir / "export"):
            st.state = "trained"
        elif (run_dir / "checkpoint.pt").is_file():
            st.state = "checkpoint"
        else:
            st.state = "partial"
        st.epochs_done = _epochs_logged(run_dir)
    return st


def _without_device(argv: list[str]) -> list[str]:
    # A killed cell may be resumed on another machine: where it trains is not part of the run.
    return [a for a in argv if not a.startswith("--device=")]


def _check_marker(cell: Cell, run_dir: Path, argv: list[str]) -> dict:
    m = json.loads(_marker(run_dir).read_text())
    if _without_device(m["train_argv"]) != _without_device(argv):
        raise CellError(
            f"cell {cell.id}: run folder {str(run_dir)!r} was started with other trainer flags "
            f"({train_command(m['train_argv'])}); remove it or pass another --runs-dir"
        )
    return m


def _write_marker(
    cell: Cell, run_dir: Path, argv: list[str], m: dict | None, resume: bool, data: dict
) -> None:
    m = m or {"cell": cell.id, "train_argv": argv, "data": data, "invocations": []}
    m["invocations"].append(
        {
            "argv": argv + (["--resume"] if resume else []),
            "at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
    )
    atomic_write(_marker(run_dir), json.dumps(m, indent=1) + "\n")


def _release_memory() -> None:
    """Free the last cell's GPU memory (graphs, caches) before the next cell trains."""
    import gc
    import sys

    gc.collect()
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()


def _run_flags(argv: list[str]) -> list[str]:
    # What defines the run: not where it trains, nor where its folder is.
    return [a for a in _without_device(argv) if not a.startswith("--out_dir=")]


def _warn_if_flags_changed(cell: Cell, st: CellStatus) -> None:
    try:
        old = json.loads(st.record.read_text()).get("train_argv")
    except (OSError, json.JSONDecodeError):
        return
    if old is not None and _run_flags(old) != _run_flags(st.argv):
        log.warning(
            "cell %s: recorded with other trainer flags than the grid now gives (%s); remove "
            "%s to rerun it",
            cell.id,
            train_command(old),
            st.record,
        )


def _default_train(argv: list[str]) -> int:
    from hpga_fast.train import main

    return main(argv)


def _default_eval(export_dir: Path, **kw) -> dict:
    from hpga_fast.eval import run_rollouts

    return run_rollouts(export_dir, **kw)


def _ensure_data(cfg) -> dict[str, Any]:
    """Generate the task's demos if missing, through the trainer's own loader (seed 0 for every
    cell, so that which cell runs first does not change the data); describe the file."""
    if cfg.data.synthetic:
        return {"synthetic": True, "synthetic_episodes": cfg.data.synthetic_episodes}
    path = cfg.resolved_data_path()
    generated = False
    if not path.exists():
        from hpga_fast.train import load_training_tensors

        # the trainer's rules for where demos may be generated apply; exact poses: no noise
        # to compute for data that is thrown away
        data0 = dataclasses.replace(cfg.data, condition="state")
        load_training_tensors(dataclasses.replace(cfg, seed=0, data=data0))
        generated = True
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return {"path": str(path), "sha256": h.hexdigest(), "generated_here": generated}


def _default_fit(export_dir: Path, **kw) -> dict:
    from hpga_fast.openloop import open_loop_fit

    return open_loop_fit(export_dir, **kw)


def _open_loop(
    grid: Grid,
    cell: Cell,
    run_dir: Path,
    opts: RunOptions,
    fit_fn: FitFn,
    data: str | None = None,
):
    """The final export's open-loop fit (cached), ``{"error": ...}`` if it fails, or None.

    On the run's training demos, or with ``data`` on that file (the held-out demos of
    ``data.val_path``: a network that fits its training demos tighter need not fit new ones
    better)."""
    ev = grid.eval
    if not ev.open_loop_frames:
        return None
    kw = {"frames": ev.open_loop_frames, "steps": ev.open_loop_steps, "device": opts.eval_device}
    if data is not None:
        kw["data_path"] = str(data)
    f = run_dir / "experiment-eval" / ("open-loop.json" if data is None else "open-loop-val.json")
    if f.is_file():
        cached = json.loads(f.read_text())
        if cached.get("settings") == kw:
            return cached["result"]
    log.info(
        "cell %s: open-loop fit (%d frames of %s, DDPM-%d)",
        cell.id,
        kw["frames"],
        "the training demos" if data is None else data,
        kw["steps"],
    )
    try:
        res = fit_fn(run_dir / "export", **kw)
    except Exception as e:  # a diagnostic: its failure must not cost the cell its rollouts
        log.exception("cell %s: the open-loop fit failed: %s", cell.id, e)
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}
    atomic_write(f, json.dumps({"settings": kw, "result": res}) + "\n")
    return res


def eval_points(grid: Grid, epochs: int, run_dir: Path) -> list[dict]:
    """The evaluations of one cell: the final export, plus every export of a curve."""
    ev = grid.eval
    pts = [
        {
            "name": "final",
            "export": run_dir / "export",
            "epoch": epochs,
            "sampler": ev.sampler,
            "steps": ev.steps,
        }
    ]
    if ev.curve_every:
        for e in range(ev.curve_every, epochs, ev.curve_every):
            pts.append(
                {
                    "name": f"epoch{e}",
                    "export": run_dir / f"export_epoch{e}",
                    "epoch": e,
                    "sampler": ev.curve_sampler,
                    "steps": ev.curve_steps,
                }
            )
        if (ev.curve_sampler, ev.curve_steps) != (ev.sampler, ev.steps):
            pts.append(
                {
                    "name": "curve-final",
                    "export": run_dir / "export",
                    "epoch": epochs,
                    "sampler": ev.curve_sampler,
                    "steps": ev.curve_steps,
                }
            )
    return pts


def _evaluate(
    grid: Grid, cell: Cell, run_dir: Path, epochs: int, opts: RunOptions, eval_fn: EvalFn
) -> dict[str, dict]:
    out = {}
    cache = run_dir / "experiment-eval"
    for pt in eval_points(grid, epochs, run_dir):
        kw = {
            "rollouts": grid.eval.rollouts,
            "workers": opts.workers,
            "max_steps": grid.eval.max_steps,
            "batch": grid.eval.batch,
            "sampler": pt["sampler"],
            "steps": pt["steps"],
            "device": opts.eval_device,
        }
        f = cache / f"{pt['name']}.json"
        if f.is_file():
            cached = json.loads(f.read_text())
            if cached.get("settings") == {k: kw[k] for k in kw if k != "workers"}:
                out[pt["name"]] = dict(cached["result"], epoch=pt["epoch"])
                continue
        if not is_export_dir(pt["export"]):
            raise CellError(f"cell {cell.id}: no export at {str(pt['export'])!r} to evaluate")
        log.info("cell %s: evaluating %s (%d rollouts)", cell.id, pt["name"], kw["rollouts"])
        settings = {k: kw[k] for k in kw if k != "workers"}
        film = opts.video > 0 and pt["name"] == "final"
        if film:  # filming changes no outcome: not part of the cached settings
            kw = dict(kw, video=opts.video, video_dir=cache / f"{pt['name']}_videos")
        res = eval_fn(pt["export"], **kw)
        if film:
            from hpga_fast.experiment.html import keep_cell_videos

            keep_cell_videos(res, opts.out_dir, grid.name, cell.id)
        atomic_write(f, json.dumps({"settings": settings, "result": res}) + "\n")
        out[pt["name"]] = dict(res, epoch=pt["epoch"])
    return out


def _outcome_fields(res: dict) -> dict:
    outs = res.get("outcomes", [])
    return {
        "success": float(res["success_rate"]),
        "n_rollouts": int(res.get("n_rollouts", len(outs))),
        "outcomes": [bool(o["success"]) for o in outs],
        "rollout_seeds": [int(o["seed"]) for o in outs],
        "lengths": [int(o["length"]) for o in outs],
    }


def run_cell(
    grid: Grid,
    cell: Cell,
    opts: RunOptions,
    train_fn: TrainFn | None = None,
    eval_fn: EvalFn | None = None,
    fit_fn: FitFn | None = None,
) -> str:
    """Bring one cell to "recorded"; returns what was done ("skipped" or "recorded")."""
    train_fn = train_fn or _default_train
    eval_fn = eval_fn or _default_eval
    fit_fn = fit_fn or _default_fit
    st = cell_status(grid, cell, opts)
    if st.state == "recorded":
        log.info("cell %s: recorded already (%s), skipped", cell.id, st.record)
        _warn_if_flags_changed(cell, st)
        return "skipped"
    if st.state == "foreign":
        raise CellError(
            f"cell {cell.id}: {str(st.run_dir)!r} exists but was not made by this runner; "
            "remove it or pass another --runs-dir"
        )
    run_dir, argv = st.run_dir, st.argv
    cfg = grid.config(cell, run_dir, opts.device)
    marker = _check_marker(cell, run_dir, argv) if st.state != "new" else None
    if st.state == "partial":
        log.warning(
            "cell %s: %s has no checkpoint (killed early): starting afresh", cell.id, run_dir
        )
        shutil.rmtree(run_dir)
    if st.state != "trained":
        resume = st.state == "checkpoint"
        data = _ensure_data(cfg)
        if marker and marker.get("data", data) != data:
            log.warning(
                "cell %s: the demos changed since the run started (%s, was %s)",
                cell.id,
                data,
                marker["data"],
            )
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        _write_marker(cell, run_dir, argv, marker, resume, data)
        log.info(
            "cell %s: %s: %s",
            cell.id,
            "resuming" if resume else "training",
            train_command(argv + (["--resume"] if resume else [])),
        )
        t0 = time.perf_counter()
        rc = train_fn(argv + (["--resume"] if resume else []))
        if rc != 0:
            raise CellError(f"cell {cell.id}: the trainer exited with code {rc}")
        log.info("cell %s: trained in %.1f s", cell.id, time.perf_counter() - t0)
        if not (run_dir / "summary.json").is_file():
            raise CellError(f"cell {cell.id}: the trainer wrote no summary.json in {run_dir}")
    marker = json.loads(_marker(run_dir).read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    trained_cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    if not is_export_dir(run_dir / "export"):
        raise CellError(f"cell {cell.id}: no export at {str(run_dir / 'export')!r} to evaluate")
    open_loop = _open_loop(grid, cell, run_dir, opts, fit_fn)
    val_path = cfg.data.val_path
    open_loop_val = _open_loop(grid, cell, run_dir, opts, fit_fn, val_path) if val_path else None
    evals = _evaluate(grid, cell, run_dir, int(summary["epochs"]), opts, eval_fn)
    final = evals["final"]
    record: dict[str, Any] = {
        "grid": grid.name,
        "cell": cell.id,
        "task": cell.task,
        "network": cell.network,
        "condition": cell.condition,
        "seed": cell.seed,
        "variant": cell.variant.name,
        "overrides": dict(grid.set, **cell.variant.as_dict()),
        **_outcome_fields(final),
        "eval": {
            "policy": final.get("policy"),
            "max_steps": final.get("max_steps"),
            "workers": final.get("workers"),
            "wall_s": final.get("wall_s"),
            "device": opts.eval_device,
        },
        "open_loop": open_loop,
        **({"open_loop_val": open_loop_val} if val_path else {}),
        **met_stats(run_dir / "metrics.jsonl"),
        "parameters": summary.get("parameters"),
        "card": summary.get("cuda_device") or "cpu",
        "train_device": summary.get("device"),
        "train_wall_s_last_call": summary.get("train_wall_s"),
        "train_argv": argv,
        "command": {
            "train": train_command(argv),
            "experiment": opts.command,
            "invocations": marker["invocations"],
        },
        "data": marker.get("data"),
        "run_dir": str(run_dir),
        "config": trained_cfg,
        **provenance(opts.commit),
    }
    if grid.eval.curve_every:
        key = "final" if "curve-final" not in evals else "curve-final"
        pts = [v for k, v in evals.items() if k.startswith("epoch")] + [evals[key]]
        record["curve"] = [
            {
                "epoch": int(p["epoch"]),
                "success": float(p["success_rate"]),
                "n_rollouts": int(p.get("n_rollouts", 0)),
                "sampler": (p.get("policy") or {}).get("sampler"),
                "steps": (p.get("policy") or {}).get("inference_steps"),
            }
            for p in sorted(pts, key=lambda p: p["epoch"])
        ]
    write_record(st.record, record)
    log.info(
        "cell %s: success %.3f over %d rollouts -> %s",
        cell.id,
        record["success"],
        record["n_rollouts"],
        st.record,
    )
    return "recorded"


def run_grid(
    grid: Grid,
    cells: list[Cell],
    opts: RunOptions,
    train_fn: TrainFn | None = None,
    eval_fn: EvalFn | None = None,
    fit_fn: FitFn | None = None,
) -> dict[str, list[str]]:
    """Run ``cells`` in order, in this process; a failing cell is logged and the next one runs.

    Returns ``{"recorded": [...], "skipped": [...], "failed": [...], "not_started": []}``
    (cell ids; ``not_started`` is filled by :func:`.parallel.run_parallel` under a deadline).
    An interrupt (KeyboardInterrupt, a kill) stops the grid at once; finished cells are
    already recorded.
    """
    done: dict[str, list[str]] = {"recorded": [], "skipped": [], "failed": [], "not_started": []}
    for i, cell in enumerate(cells):
        log.info("=== cell %d/%d: %s", i + 1, len(cells), cell.id)
        try:
            done[run_cell(grid, cell, opts, train_fn, eval_fn, fit_fn)].append(cell.id)
        except Exception as e:  # one bad cell must not cost the rest of a GPU call
            # a dead worker's message is the whole story (hpga_fast.cli.OneLineError)
            (log.error if isinstance(e, OneLineError) else log.exception)(
                "cell %s failed: %s", cell.id, e
            )
            done["failed"].append(cell.id)
        finally:
            _release_memory()
    log.info(
        "grid %s: %d recorded, %d skipped, %d failed%s",
        grid.name,
        len(done["recorded"]),
        len(done["skipped"]),
        len(done["failed"]),
        f" ({', '.join(done['failed'])})" if done["failed"] else "",
    )
    return done
