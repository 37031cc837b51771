"""``python -m hpga_fast.experiment``: run a grid, list it, or report it.

::

    python -m hpga_fast.experiment GRID [--cells=PAT[,PAT...]] [--dry-run] [--runs-dir=DIR]
        [--out-dir=DIR] [--workers=N] [--device=cuda] [--eval-device=cpu] [--commit=SHA]
        [--parallel=N] [--deadline-s=SECONDS] [--cell-s=SECONDS] [--pack=FILE.tar]
    python -m hpga_fast.experiment report GRID [--readme=FILE] [--plots=DIR] [--out-dir=DIR]
        [--html=DIR]

``GRID`` is a grid or cells file name in ``configs/experiments/`` (``paper-table``) or
``configs/cells/`` (``fidelity-stack``), or a YAML path.
``--cells`` picks cells by fnmatch patterns on their ids (``'*-hpga_u-state-*,*-unet-state-*'``),
run in the grid's order. ``--dry-run`` lists the selected cells with their state and an estimate
of the GPU and CPU time still to spend (see :mod:`hpga_fast.experiment.estimate`).
``--runs-dir`` (default ``runs/experiments/<grid>``) holds one run folder per cell;
``--out-dir`` (default ``profiling/results/experiments``) the records, ``<grid>/<cell>.json``.
``--workers`` sets the rollout processes, ``--device`` the training device, ``--eval-device``
where rollout workers run the policy, ``--commit`` the tree's commit for the records where the
tree has no ``.git`` (a GPU host's copy).

``--parallel``, ``--deadline-s`` and ``--pack`` run each cell in a child process
(:mod:`hpga_fast.experiment.parallel`): ``--parallel`` at a time; no cell starts with fewer than
``--cell-s`` seconds left before ``--deadline-s`` (counted from the start), and a cell still
running at the deadline is ended (it resumes from its checkpoint next time); ``--pack`` rewrites
one tar of the records and the runs' small files after every cell (a GPU host returns few
files). Without them the cells run one after another in this process.

``report`` prints the markdown to stdout; ``--readme`` instead replaces the text between
``<!-- experiment:GRID:start -->`` and ``<!-- experiment:GRID:end -->`` in that file (appending
the block if absent); ``--plots`` writes the PNGs there; ``--html`` instead writes one static
page, ``DIR/<grid>.html``, with the table, the plots and each cell's videos
(:mod:`hpga_fast.experiment.html`). ``--plots`` and ``--html`` need matplotlib (the ``plot``
extra: ``pip install -e '.[plot]'``).

Exit codes: 0 done, 1 some cell failed, 2 bad input (one line naming it, before any work).
"""

from __future__ import annotations

import importlib.util
import logging
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from hpga_fast.cli import UserError, check_writable_file, exit_on_sigterm, run_cli
from hpga_fast.experiment.grid import GridError, load_grid, select_cells
from hpga_fast.experiment.records import DEFAULT_OUT, load_records
from hpga_fast.experiment.runner import RunOptions, cell_status, eval_points, run_grid
from hpga_fast.flags import help_text, parse

__all__ = ["main"]

log = logging.getLogger("hpga_fast.experiment")


@dataclass
class RunArgs:
    """``python -m hpga_fast.experiment GRID``: run (or list) a grid's cells."""

    cells: str | None = None  # fnmatch patterns on cell ids, comma-separated; None: every cell
    dry_run: bool = False  # list the selected cells with their state and a time estimate
    runs_dir: str | None = None  # one run folder per cell; None: runs/experiments/<grid>
    out_dir: str = str(DEFAULT_OUT)  # the records, <grid>/<cell>.json
    workers: int | None = None  # rollout processes; None: the grid's
    device: str | None = None  # the training device; None: the trainer's default
    eval_device: str = "cpu"  # where rollout workers run the policy
    commit: str | None = None  # the tree's commit for the records, where the tree has no .git
    parallel: int = 1  # cells at a time, each in a child process (several share one GPU)
    deadline_s: float | None = None  # end the call after this many seconds (cells in children)
    cell_s: float = 0.0  # start no cell with fewer seconds than this left before the deadline
    pack: str | None = None  # rewrite this tar of records and small run files after each cell
    # film the first N rollouts of each cell's final evaluation and keep one success and one
    # failure video beside the records (needs OpenGL and the imageio-ffmpeg wheel; 0: none)
    video: int = 0


@dataclass
class ReportArgs:
    """``python -m hpga_fast.experiment report GRID``: the grid's markdown report."""

    readme: str | None = None  # replace the grid's block in this file instead of printing
    plots: str | None = None  # write the PNGs into this folder
    html: str | None = None  # write DIR/<grid>.html (table, plots, videos) instead of printing
    out_dir: str = str(DEFAULT_OUT)  # where the records are read
    # the MET column from this `profile model` result (each network alone on its card, one
    # entry per network) instead of the cells' own, possibly shared-card, times
    met: str | None = None


def _parse(argv: list[str], cls: type):
    args, p = parse(argv, cls, positional=1, dashes=True)
    if not p.positional:
        raise UserError("a grid is required: python -m hpga_fast.experiment GRID (see --help)")
    return args, p.positional[0]


def _check_device(flag: str, value: str | None) -> None:
    if value is None or value in ("auto", "cpu") or value.startswith("cuda"):
        return
    raise GridError(f"invalid {flag} {value!r}: expected 'auto', 'cpu' or 'cuda[:N]'")


def _demos(cfg) -> str:
    """synthetic | present | to generate | missing (the trainer generates demos only at the
    task's default path, or where ``data.generate`` says so)."""
    if cfg.data.synthetic:
        return "synthetic"
    path = cfg.resolved_data_path()
    if path.exists():
        return "present"
    gen = cfg.data.generate
    return "to generate" if gen or (gen is None and path == cfg.default_data_path()) else "missing"


def _check_demos(grid, cells, opts: RunOptions) -> None:
    """A cell that is not recorded and whose demo file can be neither read nor generated, or
    whose validation demos (``data.val_path``, never generated) are missing, fails before any
    cell runs (e.g. a cells file's data: not carried to the GPU host); so does a grid that will
    roll out where robosuite cannot be imported (a GPU host without the simulator bundle)."""
    from hpga_fast.train.data import robosuite_available

    simulator = robosuite_available()
    for c in cells:
        if cell_status(grid, c, opts).state == "recorded":
            continue
        cfg = grid.config(c, "runs/_check", opts.device)
        if _demos(cfg) == "missing":
            raise GridError(
                f"cell {c.id}: demo file {str(cfg.resolved_data_path())!r} not found (demos "
                f"are generated only at {str(cfg.default_data_path())!r} or with "
                "--data.generate=true)"
            )
        if cfg.data.val_path is not None and not Path(cfg.data.val_path).is_file():
            raise GridError(
                f"cell {c.id}: validation demos {cfg.data.val_path!r} (data.val_path) not found"
            )
        if not simulator:  # every cell rolls out (eval.rollouts >= 1)
            raise GridError(
                f"cell {c.id}: its {grid.eval.rollouts} rollouts need robosuite, which cannot "
                "be imported here (pip install -e '.[sim]'; on a GPU host without a package "
                "index carry .simbundle/ for scripts/offline_host.sh)"
            )


def _dry_run(grid, cells, opts: RunOptions) -> None:
    from hpga_fast.experiment.estimate import ESTIMATE_BASIS, estimate_cell

    # estimates exist for the paper presets only (a cells file's cells name theirs)
    paper = all(grid.preset_for(c) == f"{c.task}_{c.network}" for c in cells)
    rows, gpu_tot, cpu_tot = [], 0.0, 0.0
    for c in cells:
        st = cell_status(grid, c, opts)
        cfg = grid.config(c, st.run_dir, opts.device)
        epochs = cfg.train.epochs
        evals = []
        if st.state != "recorded":
            cache = st.run_dir / "experiment-eval"
            for pt in eval_points(grid, epochs, st.run_dir):
                if not (cache / f"{pt['name']}.json").is_file():
                    evals.append(
                        (grid.eval.rollouts, pt["steps"] or cfg.diffusion.num_inference_steps)
                    )
        done = epochs if st.state in ("recorded", "trained") else st.epochs_done
        est = estimate_cell(c.task, c.network, epochs, done, evals, paper)
        if est is None:
            gpu = cpu = "n/a"
        else:
            gpu_tot += est[0]
            cpu_tot += est[1]
            gpu, cpu = f"{est[0]:.0f}", f"{est[1]:.0f}"
        data = _demos(cfg)
        state = st.state + (f" (epoch {st.epochs_done})" if st.state == "checkpoint" else "")
        rows.append(f"| {c.id} | {state} | {epochs} | {len(evals)} | {gpu} | {cpu} | {data} |")
    out = sys.stdout
    out.write(f"grid {grid.name}: {len(cells)} of {len(grid.cells)} cells selected\n\n")
    out.write(
        "| cell | state | epochs | evaluations left | GPU s (est.) | CPU core-s (est.) | "
        "demos |\n|---|---|---|---|---|---|---|\n"
    )
    out.write("\n".join(rows) + "\n\n")
    if paper:
        w = opts.workers or (grid.config(cells[0], "runs/_check").eval.workers if cells else 1)
        out.write(
            f"Total still to spend: GPU ≈ {gpu_tot / 60:.1f} min, CPU ≈ {cpu_tot / 3600:.1f} "
            f"core-h (≈ {cpu_tot / 3600 / w:.1f} h wall on {w} rollout worker(s)).\n"
            f"These are {ESTIMATE_BASIS}.\n"
        )
    else:
        paper_names = {f"{c.task}_{c.network}" for c in cells}
        other = sorted({grid.preset_for(c) for c in cells} - paper_names)
        out.write(f"No estimate: preset(s) {', '.join(other)} are not the paper presets.\n")


def _main_run(argv: list[str]) -> int:
    a, grid_name = _parse(argv, RunArgs)
    try:
        _check_device("--device", a.device)
        _check_device("--eval-device", a.eval_device)
        if a.workers is not None and a.workers < 1:
            raise GridError(f"invalid --workers {a.workers!r}: expected an int >= 1")
        if a.parallel < 1:
            raise GridError(f"invalid --parallel {a.parallel!r}: expected an int >= 1")
        if a.video < 0:
            raise GridError(f"invalid --video {a.video!r}: expected an int >= 0")
        if a.deadline_s is not None and not a.deadline_s > 0:
            raise GridError(f"invalid --deadline-s {a.deadline_s!r}: expected seconds > 0")
        if not a.cell_s >= 0:
            raise GridError(f"invalid --cell-s {a.cell_s!r}: expected seconds >= 0")
        if a.cell_s and a.deadline_s is None:
            raise GridError(f"--cell-s {a.cell_s!r} needs --deadline-s")
        if a.pack is not None:
            if not a.pack.endswith(".tar"):
                raise GridError(f"invalid --pack {a.pack!r}: expected a FILE.tar")
            if Path(a.pack).exists():
                raise GridError(f"--pack {a.pack!r} exists; remove it or name another file")
            check_writable_file(a.pack, "--pack")
        grid = load_grid(grid_name)
        cells = select_cells(grid, a.cells)
    except GridError as e:
        log.error("%s", e)
        return 2
    opts = RunOptions(
        runs_dir=Path(a.runs_dir) if a.runs_dir is not None else None,
        out_dir=Path(a.out_dir),
        workers=a.workers,
        device=a.device,
        eval_device=a.eval_device,
        commit=a.commit,
        command=shlex.join(["python", "-m", "hpga_fast.experiment", *argv]),
        video=a.video,
    )
    if a.dry_run:
        _dry_run(grid, cells, opts)
        return 0
    try:
        _check_demos(grid, cells, opts)
    except GridError as e:
        log.error("%s", e)
        return 2
    if a.parallel > 1 or a.deadline_s is not None or a.pack is not None:
        from hpga_fast.experiment.parallel import run_parallel

        pack = Path(a.pack) if a.pack is not None else None
        done = run_parallel(grid, cells, opts, a.parallel, a.deadline_s, a.cell_s, pack)
    else:
        done = run_grid(grid, cells, opts)
    return 1 if done["failed"] else 0


def _check_matplotlib(flag: str) -> None:
    """The report's plots (``--html``, ``--plots``) need matplotlib, which the ``plot`` extra
    carries and the main job's ``.[sim,log]`` does not: refuse before anything is written."""
    if importlib.util.find_spec("matplotlib") is None:
        raise UserError(f"{flag}: the report's plots need matplotlib (pip install -e '.[plot]')")


def _main_report(argv: list[str]) -> int:
    from hpga_fast.experiment.report import load_clean_met, render
    from hpga_fast.profile.common import update_readme_section

    a, grid_name = _parse(argv, ReportArgs)
    readme = Path(a.readme) if a.readme is not None else None
    plots = Path(a.plots) if a.plots is not None else None
    clean_met = None
    try:
        grid = load_grid(grid_name)
        if readme is not None and readme.exists() and not readme.is_file():
            raise GridError(f"--readme {str(readme)!r} is not a file")
        if a.met is not None:
            clean_met = load_clean_met(a.met)
    except ValueError as e:  # a GridError, or load_clean_met's
        log.error("%s", e)
        return 2
    if a.html is not None or plots is not None:
        _check_matplotlib("--html" if a.html is not None else "--plots")
    records = load_records(Path(a.out_dir), grid.name)
    if a.html is not None:
        from hpga_fast.cli import check_writable_dir
        from hpga_fast.experiment.html import write_html

        page = write_html(grid, records, check_writable_dir(a.html, "--html"), Path(a.out_dir),
                          clean_met)
        log.info("wrote %s", page)
        return 0
    link_dir = readme.resolve().parent if readme is not None else None
    md = render(
        grid,
        records,
        plots=plots.resolve() if plots is not None and link_dir else plots,
        link_dir=link_dir,
        records_dir=str(a.out_dir),
        clean_met=clean_met,
    )
    if readme is None:
        sys.stdout.write(md)
    else:
        update_readme_section(f"experiment:{grid.name}", md, readme)
        log.info("wrote section experiment:%s of %s", grid.name, readme)
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        report = bool(argv) and argv[0] == "report"
        cls, usage = (ReportArgs, "report GRID") if report else (RunArgs, "GRID")
        head = f"{__doc__}\nFlags of python -m hpga_fast.experiment {usage}:"
        sys.stdout.write(help_text(cls, head, dashes=True))
        return 0
    if not argv:
        log.error("a grid is required: python -m hpga_fast.experiment GRID (see --help)")
        return 2
    if argv[0] == "report":
        return run_cli(lambda: _main_report(argv[1:]), log)
    exit_on_sigterm()  # a deadline's SIGTERM ends rollout workers and child cells, as Ctrl-C
    return run_cli(lambda: _main_run(argv), log)
