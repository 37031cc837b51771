"""Training-run convergence: ``python -m hpga_fast.profile convergence RUN_DIR... --out=JSON``.

``python -m hpga_fast.profile convergence RUN_DIR... --out=JSON [--out-dir=DIR]`` reads each
run's ``metrics.jsonl`` (per-epoch ``met_s``, cumulative ``train_time_s``, ``success`` where
evaluated), ``summary.json`` / ``config.yaml`` (task, network) and ``eval*.json`` files
(``python -m hpga_fast.eval`` output; a run with only a final eval JSON gets it as its last
point), draws success-vs-epoch and success-vs-training-time PNGs per task, and writes the
paper-layout table (rows networks, columns tasks, plus MET) to ``--out`` (JSON; the PNGs go
to ``--out-dir``, default the JSON's folder) and, only when ``--readme FILE`` is given, into
that file's ``convergence`` block.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pathlib
import statistics

from hpga_fast.atomic import atomic_write
from hpga_fast.profile.common import update_readme_section
from hpga_fast.profile.paper import NETWORK_ORDER, PAPER_MET, PAPER_SUCCESS, TASK_ORDER, ordered
from hpga_fast.profile.plots import plot_runs

__all__ = [
    "ConvergenceError",
    "RunRecord",
    "convergence_markdown",
    "convergence_table",
    "read_run",
    "run_convergence",
]

log = logging.getLogger(__name__)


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
    tasks = ordered({t for v in table.values() for t in v}, TASK_ORDER)
    nets = ordered(table, NETWORK_ORDER)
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
    for task in ordered(plots, TASK_ORDER):
        imgs += f"\n**{task}**\n\n" + "".join(f"![{task}]({p})\n" for p in plots[task])
    return head + "\n".join(lines) + "\n" + imgs


def run_convergence(args) -> dict:
    runs = [read_run(d, args.evals) for d in args.run_dirs]
    out = pathlib.Path(args.out)
    out_dir = pathlib.Path(args.out_dir) if args.out_dir else out.parent
    plots = plot_runs(runs, out_dir)
    table = convergence_table(runs)
    readme = pathlib.Path(args.readme) if args.readme else None
    # image links relative to the markdown file that will hold them (or to the working folder)
    base = readme.parent if readme else pathlib.Path.cwd()
    rel = {task: [os.path.relpath(p, base) for p in paths] for task, paths in plots.items()}
    result = {
        "command": args.command,
        "table": table,
        "runs": [dataclasses.asdict(r) for r in runs],
        "plots": {t: [str(p) for p in ps] for t, ps in plots.items()},
    }
    md = convergence_markdown(table, rel, args.command)
    atomic_write(out, json.dumps(result, indent=1))
    log.info("wrote %s and %d plots\n%s", out, sum(len(v) for v in plots.values()), md)
    if readme is not None:
        update_readme_section("convergence", md, readme)
    return result
