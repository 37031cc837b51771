"""Cells in child processes: several at a time on one GPU, under a deadline, packed in one tar.

``python -m hpga_fast.experiment GRID --parallel=N --deadline-s=S --cell-s=C --pack=FILE.tar``
runs each selected cell as its own ``python -m hpga_fast.experiment GRID --cells=ID`` (the same
runs and records folders, device and workers), ``N`` at a time in the grid's order, each with
its own CUDA context (the cells of the fidelity measurement are launch-bound: four share an
H100 at little cost each). Its output goes to ``<runs_dir>/<cell>.log``.

* Recorded cells are skipped without a child.
* A cell is not started with fewer than ``C`` seconds left before the deadline ``S`` (seconds
  from the start of the call); at the deadline a running cell's process group gets SIGTERM
  (SIGKILL after a grace period). What it finished stays: its checkpoint, its cached
  evaluations; the next call resumes it (:mod:`.runner`).
* After every cell, and at the end, ``FILE.tar`` is rewritten (atomically) with the records of
  the selected cells and their runs' small files, so that a GPU host that returns only a few
  files from its output folder returns them all. Its layout is that of the records folder::

      <grid>/<cell>.json                      the records (as under --out-dir)
      <grid>/runs/<cell>.log                  the child's output
      <grid>/runs/<cell>.cell.json            the runner's marker (flags, invocations)
      <grid>/runs/<cell>/{summary.json,metrics.jsonl,config.yaml,export/config.json,
                          experiment-eval/*.json}
      <grid>/runs/status.json                 what this call did per cell, with wall times

  so ``tar -xf FILE.tar -C profiling/results/experiments`` puts the records where the report
  reads them.
"""

from __future__ import annotations

import io
import json
import logging
import os
import signal
import subprocess
import sys
import tarfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from hpga_fast.atomic import atomic_path
from hpga_fast.experiment.grid import Cell, Grid
from hpga_fast.experiment.records import record_path
from hpga_fast.experiment.runner import RunOptions

__all__ = ["child_command", "pack", "run_parallel"]

log = logging.getLogger("hpga_fast.experiment")

GRACE_S = 20.0  # between SIGTERM and SIGKILL at the deadline
# a run folder's files that come back (small); checkpoints and weights stay on the host
_SMALL = ("summary.json", "metrics.jsonl", "config.yaml", "export/config.json")


def child_command(grid: Grid, cell: Cell, opts: RunOptions) -> list[str]:
    """The command that runs ``cell`` alone, in-process, with this call's options."""
    cmd = [sys.executable, "-m", "hpga_fast.experiment", str(grid.path), f"--cells={cell.id}",
           f"--runs-dir={opts.runs_for(grid)}", f"--out-dir={opts.out_dir}",
           f"--eval-device={opts.eval_device}"]  # fmt: skip
    for flag, v in (("--workers", opts.workers), ("--device", opts.device),
                    ("--commit", opts.commit), ("--video", opts.video or None)):  # fmt: skip
        if v is not None:
            cmd.append(f"{flag}={v}")
    return cmd


def _files(grid: Grid, cell: Cell, opts: RunOptions) -> list[tuple[Path, str]]:
    runs = opts.runs_for(grid)
    run_dir = runs / cell.id
    pre = f"{grid.name}/runs/{cell.id}"
    out = [
        (record_path(opts.out_dir, grid.name, cell.id), f"{grid.name}/{cell.id}.json"),
        (runs / f"{cell.id}.log", f"{pre}.log"),
        (runs / f"{cell.id}.cell.json", f"{pre}.cell.json"),
    ]
    out += [(run_dir / f, f"{pre}/{f}") for f in _SMALL]
    ev = run_dir / "experiment-eval"
    out += [(p, f"{pre}/experiment-eval/{p.name}") for p in sorted(ev.glob("*.json"))]
    return [(p, a) for p, a in out if p.is_file()]


def pack(tar: Path, grid: Grid, cells: list[Cell], opts: RunOptions, status: dict) -> None:
    """Rewrite ``tar`` (atomically) with the cells' small files and ``status`` (see above)."""
    with atomic_path(tar) as tmp:
        with tarfile.open(tmp, "w") as tf:
            for c in cells:
                for p, arc in _files(grid, c, opts):
                    tf.add(p, arcname=arc)
            blob = json.dumps(status, indent=1).encode()
            info = tarfile.TarInfo(f"{grid.name}/runs/status.json")
            info.size, info.mtime = len(blob), int(time.time())
            tf.addfile(info, io.BytesIO(blob))


def _end(proc: subprocess.Popen) -> None:
    """SIGTERM to the child's process group (its rollout workers too), SIGKILL after a grace.

    The group is SIGKILLed once the child has gone, too: a grandchild that ignores SIGTERM, or has
    not yet run since it was signalled, would otherwise outlive the cell."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(GRACE_S)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def run_parallel(
    grid: Grid,
    cells: list[Cell],
    opts: RunOptions,
    parallel: int = 1,
    deadline_s: float | None = None,
    cell_s: float = 0.0,
    tar: Path | None = None,
    child_cmd: Callable[[Grid, Cell, RunOptions], list[str]] = child_command,
) -> dict[str, list[str]]:
    """Run ``cells`` as child processes (see the module docstring).

    Returns ``{"recorded", "skipped", "failed", "not_started", "cut"}`` lists of cell ids
    (``cut``: ended at the deadline; also counted in ``failed`` for the exit code).
    """
    t0 = time.monotonic()
    t_end = None if deadline_s is None else t0 + deadline_s
    runs = opts.runs_for(grid)
    runs.mkdir(parents=True, exist_ok=True)
    lock = threading.Lock()
    running: dict[str, subprocess.Popen] = {}
    starting = threading.Lock()  # a child starts, or all are ended: never both at once
    stop = threading.Event()
    status: dict = {
        "grid": grid.name,
        "deadline_s": deadline_s,
        "cell_s": cell_s,
        "parallel": parallel,
        "cells": {c.id: {"state": "waiting"} for c in cells},
    }

    def repack() -> None:
        if tar is not None:
            with lock:
                pack(tar, grid, cells, opts, status)

    def one(cell: Cell) -> str:
        st = status["cells"][cell.id]
        if record_path(opts.out_dir, grid.name, cell.id).is_file():
            st["state"] = "skipped"
            return "skipped"
        left = None if t_end is None else t_end - time.monotonic()
        if left is not None and left < cell_s:
            st["state"] = "not_started"
            log.info("cell %s: not started, %.0f s left (< --cell-s %.0f)", cell.id, left, cell_s)
            return "not_started"
        cmd = child_cmd(grid, cell, opts)
        with starting:
            if stop.is_set():  # interrupted meanwhile
                st["state"] = "not_started"
                return "not_started"
            log.info("cell %s: started (%s)", cell.id, runs / f"{cell.id}.log")
            st["state"] = "running"
            c0 = time.monotonic()
            with open(runs / f"{cell.id}.log", "w") as fh:  # the child holds its own copy
                # its own session: the deadline ends the cell's whole process group
                proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                        start_new_session=True)  # fmt: skip
            running[cell.id] = proc
        try:
            rc = proc.wait(left)
        except subprocess.TimeoutExpired:
            _end(proc)
            rc = None
        finally:
            running.pop(cell.id, None)
        st["wall_s"] = round(time.monotonic() - c0, 1)
        recorded = record_path(opts.out_dir, grid.name, cell.id).is_file()
        if rc is None or stop.is_set():  # ended at the deadline, or by an interrupt
            st["state"] = "recorded" if recorded else "cut"
        else:
            st["state"], st["rc"] = ("recorded" if rc == 0 and recorded else "failed"), rc
        log.info("cell %s: %s after %.0f s", cell.id, st["state"], st["wall_s"])
        repack()
        return st["state"]

    repack()
    ex = ThreadPoolExecutor(parallel)
    try:
        states = list(ex.map(one, cells))
    except BaseException:  # Ctrl-C or SIGTERM: no new cell, and the running ones are ended
        ex.shutdown(wait=False, cancel_futures=True)
        with starting:
            stop.set()
            procs = dict(running)
        for cid, proc in procs.items():
            _end(proc)
            status["cells"][cid]["state"] = "cut"
        status["interrupted"] = True
        repack()  # what finished still comes back
        raise
    ex.shutdown()
    kinds = ("recorded", "skipped", "failed", "not_started", "cut")
    done: dict[str, list[str]] = {k: [] for k in kinds}
    for c, s in zip(cells, states):
        done[s].append(c.id)
    done["failed"] += done["cut"]
    status["wall_s"] = round(time.monotonic() - t0, 1)
    repack()
    for c, s in zip(cells, states):
        rec = record_path(opts.out_dir, grid.name, c.id)
        succ = json.loads(rec.read_text()).get("success") if rec.is_file() else None
        log.info("%-40s %-12s %s", c.id, s, "" if succ is None else f"success {succ:.2f}")
    return done
