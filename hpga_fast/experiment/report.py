"""Markdown (and optional PNGs) of a grid's records, with the paper's numbers beside ours.

Always rendered from whatever records exist: a cell without a record shows as "missing" and the
closing note lists every cell still unrun. Sections, as the grid has them:

* the paper-layout table: rows network × condition (× variant), columns tasks, plus MET;
* pooled success ± SE and the validation ε-loss per seed (records with a validation loss);
* the success-vs-epoch curve (grids with ``eval.curve_every``);
* the η sweep (grids sweeping ``diffusion.eta``);
* the layout ablation, codec × denoiser (grids with MLP / Transformer codec networks).

Success is ``mean ± std`` over the seeds recorded (sample std, n ≥ 2), with ``(recorded/planned)``
where several seeds are planned or some are missing, and ``@Nep`` where our epochs differ from
the paper's budget for the task; the paper's value follows in brackets.
"""

from __future__ import annotations

import json
import os
import statistics
from dataclasses import dataclass
from pathlib import Path

from hpga_fast.atomic import atomic_path
from hpga_fast.config import PAPER_EPOCHS
from hpga_fast.experiment.grid import BASE, Cell, Grid
from hpga_fast.profile.common import ROOT
from hpga_fast.profile.paper import (
    CODEC_NETWORKS,
    CONDITION_LABEL,
    NETWORK_LABEL,
    NETWORK_ORDER,
    PAPER_ABLATION,
    PAPER_CURVE_TEXT,
    PAPER_ETA_TEXT,
    TASK_ORDER,
    ordered,
    paper_met,
    paper_success,
)

__all__ = ["CleanMet", "load_clean_met", "render", "short_card"]

ETA_KEY = "diffusion.eta"


def _shown(path: Path | str) -> str:
    """A path as the report prints it: relative to the repository when inside it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(path)


@dataclass(frozen=True)
class CleanMet:
    """Per-network MET from one ``python -m hpga_fast.profile model`` result (each network
    alone on its card), for the report's MET column instead of the cells' own times (cells run
    with ``--parallel`` share their card)."""

    path: str
    card: str
    task: str  # the task whose epoch was timed (the paper's MET averages over all tasks)
    met_s: dict[str, float]  # network -> s/epoch
    entry: dict[str, str]  # network -> the profile entry it came from ("hpga_u@triton+graph")

    def cell(self, network: str) -> str:
        m = self.met_s.get(network)
        return "not profiled" if m is None else f"{m:.2f} ({short_card(self.card)}, alone)"


def load_clean_met(path: str | Path) -> CleanMet:
    """The MET of every network in a ``profile model`` result file.

    A network with several timed entries (backends or modes) is ambiguous: the file must hold
    one entry per network (``profile model --networks=... --backends=B --modes=M``).

    Raises
    ------
    ValueError
        The file is missing, not a ``profile model`` result, or ambiguous (one line).
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        nets = data["networks"]
        card = str(data.get("device_name") or data.get("card") or "?")
        task = str(data.get("task", "?"))
    except FileNotFoundError:
        raise ValueError(f"--met {str(p)!r}: no such file") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--met {str(p)!r}: not a `profile model` result ({e})") from None
    met: dict[str, float] = {}
    entry: dict[str, str] = {}
    for key, e in nets.items():
        if not isinstance(e, dict) or e.get("met_s") is None:
            continue
        net = str(e.get("network", key.split("@")[0]))
        if net in met:
            raise ValueError(
                f"--met {str(p)!r}: network {net!r} has several entries ({entry[net]}, {key}); "
                "give a file with one entry per network"
            )
        met[net], entry[net] = float(e["met_s"]), key
    if not met:
        raise ValueError(f"--met {str(p)!r}: no entry with a MET")
    return CleanMet(str(path), card, task, met, entry)


def short_card(name: str | None) -> str:
    n = (name or "cpu").lower()
    for key in ("h200", "h100", "a100", "l40s", "4090"):
        if key in n:
            return key.upper()
    return name or "cpu"


def _fmt(vals: list[float], planned: int) -> str:
    if not vals:
        return "missing"
    txt = f"{statistics.fmean(vals):.2f}"
    if len(vals) > 1:
        txt += f" ± {statistics.stdev(vals):.2f}"
    if planned > 1 or len(vals) < planned:
        txt += f" ({len(vals)}/{planned})"
    return txt


def _row_label(network: str, condition: str, variant: str) -> str:
    lab = f"{NETWORK_LABEL.get(network, network)} ({CONDITION_LABEL[condition]})"
    return lab if variant == BASE else f"{lab}, {variant}"


def _rows(grid: Grid) -> list[tuple[str, str, str]]:
    keys = {(c.network, c.condition, c.variant.name) for c in grid.cells}
    nets = ordered([k[0] for k in keys], NETWORK_ORDER)
    conds = ordered([k[1] for k in keys], ("state", "6d"))
    variants = list(dict.fromkeys(c.variant.name for c in grid.cells))
    return [(n, c, v) for n in nets for c in conds for v in variants if (n, c, v) in keys]


def _group(grid: Grid, records: dict, **match) -> tuple[list[Cell], list[dict]]:
    cells = [
        c
        for c in grid.cells
        if all(
            getattr(c, k) == v if k != "variant" else c.variant.name == v for k, v in match.items()
        )
    ]
    return cells, [records[c.id] for c in cells if c.id in records]


def _open_loop(recs: list[dict], key: str = "open_loop") -> str | None:
    """Mean open-loop position / rotation error of the records that have one (None: none);
    ``key="open_loop_val"``: the fit on the held-out demos."""
    fits = [r[key] for r in recs if "action_pos" in (r.get(key) or {})]
    if not fits:
        return None
    pos = statistics.fmean(f["action_pos"] for f in fits)
    rot = statistics.fmean(f["rot_deg"] for f in fits)
    return f"{pos:.4f} m, {rot:.1f}°" + (f" ({len(fits)})" if len(fits) > 1 else "")


def _success_table(grid: Grid, records: dict, clean: CleanMet | None = None) -> str:
    tasks = ordered({c.task for c in grid.cells}, TASK_ORDER)
    # the open-loop column where some record has a fit (older records have none)
    fit_col = _open_loop(list(records.values())) is not None
    head = "| network | " + " | ".join(tasks) + " | MET s/epoch |"
    head += " open-loop error (pos, rot) |" if fit_col else ""
    lines = [head, "|---" * (len(tasks) + 2 + fit_col) + "|"]
    for net, cond, var in _rows(grid):
        cols = []
        for t in tasks:
            cells, recs = _group(grid, records, network=net, condition=cond, variant=var, task=t)
            if not cells:
                cols.append("–")
                continue
            txt = _fmt([r["success"] for r in recs], len(cells))
            # the paper's number is for its epoch budget: say so where ours differs
            ours = sorted({r["epochs"] for r in recs if r.get("epochs") is not None})
            if ours and ours != [PAPER_EPOCHS[t]]:
                txt += " @" + "/".join(str(e) for e in ours) + "ep"
            p = paper_success(net, cond, t) if var == BASE else None
            cols.append(txt + (f" [{p:.2f}]" if p is not None else ""))
        _, recs = _group(grid, records, network=net, condition=cond, variant=var)
        if clean is not None:
            met = clean.cell(net)
        else:
            mets = [r["met_s"] for r in recs if r.get("met_s") is not None]
            cards = sorted({short_card(r.get("card")) for r in recs})
            met = f"{statistics.fmean(mets):.2f} ({', '.join(cards)})" if mets else "missing"
        pm = paper_met(net, cond) if var == BASE else None
        met += f" [{pm:.2f}]" if pm is not None else ""
        if fit_col:
            met += f" | {_open_loop(recs) or 'missing'}"
        lines.append(f"| {_row_label(net, cond, var)} | " + " | ".join(cols) + f" | {met} |")
    return "\n".join(lines) + "\n"


def _pooled_section(grid: Grid, records: dict) -> str:
    """Per row and task: every seed's success, the rollouts pooled (success ± its binomial SE)
    and the validation ε-loss (``data.val_path``) per seed: the comparison of cells that differ
    by a few rollouts, where a mean ± std over 2-3 seeds says little."""
    out = [
        "**Pooled success and validation ε-loss**",
        "",
        "Pooled: every rollout of the recorded seeds, p ± √(p(1−p)/N). Validation ε-loss: the "
        "last epoch's, on the held-out demos of `data.val_path` (lower is better); where "
        "recorded, the open-loop fit on those demos (mean over the seeds).",
        "",
    ]
    held_out = _open_loop(list(records.values()), "open_loop_val") is not None
    out += [
        "| network | task | seeds | success per seed | pooled success ± SE (N) "
        "| validation ε-loss per seed (mean) |"
        + (" open-loop error on the held-out demos (pos, rot) |" if held_out else ""),
        "|---" * (6 + held_out) + "|",
    ]
    tasks = ordered({c.task for c in grid.cells}, TASK_ORDER)
    for net, cond, var in _rows(grid):
        for t in tasks:
            cells, recs = _group(grid, records, network=net, condition=cond, variant=var, task=t)
            if not cells:
                continue
            recs = sorted(recs, key=lambda r: r.get("seed", 0))
            cols = [_row_label(net, cond, var), t]
            if not recs:
                cols += [f"0/{len(cells)}"] + ["missing"] * (3 + held_out)
                out.append("| " + " | ".join(cols) + " |")
                continue
            seeds = ", ".join(str(r.get("seed", "?")) for r in recs)
            cols += [f"{seeds} ({len(recs)}/{len(cells)})"]
            cols += [" / ".join(f"{r['success']:.2f}" for r in recs)]
            n = [int(r.get("n_rollouts") or 0) for r in recs]
            if all(n):
                p, total = sum(r["success"] * k for r, k in zip(recs, n)) / sum(n), sum(n)
                cols += [f"{p:.3f} ± {(p * (1 - p) / total) ** 0.5:.3f} ({total})"]
            else:
                cols += ["missing (no rollout count)"]
            vals = [r["val_loss_eps"] for r in recs if r.get("val_loss_eps") is not None]
            cols += [
                " / ".join(f"{v:.4f}" for v in vals) + f" ({statistics.fmean(vals):.4f})"
                if vals
                else "missing"
            ]
            if held_out:
                cols += [_open_loop(recs, "open_loop_val") or "missing"]
            out.append("| " + " | ".join(cols) + " |")
    return "\n".join(out) + "\n"


def _series_plot(path: Path, title: str, xlabel: str, series: dict[str, dict[float, list]]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for label, pts in series.items():
        xs = sorted(pts)
        m = [statistics.fmean(pts[x]) for x in xs]
        s = [statistics.stdev(pts[x]) if len(pts[x]) > 1 else 0.0 for x in xs]
        ax.plot(xs, m, marker="o", label=label)
        ax.fill_between(xs, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)], alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def _link(path: Path, link_dir: Path | None) -> str:
    return os.path.relpath(path, link_dir) if link_dir is not None else str(path)


def _curve_section(grid: Grid, records: dict, plots: Path | None, link_dir: Path | None) -> str:
    out = ["**Success vs epoch**", ""]
    for task in ordered({c.task for c in grid.cells}, TASK_ORDER):
        series: dict[str, dict[float, list]] = {}
        for net, cond, var in _rows(grid):
            _, recs = _group(grid, records, network=net, condition=cond, variant=var, task=task)
            pts: dict[float, list] = {}
            for r in recs:
                for p in r.get("curve", []):
                    pts.setdefault(p["epoch"], []).append(p["success"])
            if pts:
                series[_row_label(net, cond, var)] = pts
        epochs = sorted({e for pts in series.values() for e in pts})
        if not series:
            out += [f"{task}: no curve recorded yet.", ""]
            continue
        out.append(f"| {task}: network | " + " | ".join(f"ep {e:g}" for e in epochs) + " |")
        out.append("|---" * (len(epochs) + 1) + "|")
        for label, pts in series.items():
            out.append(
                f"| {label} | "
                + " | ".join(_fmt(pts.get(e, []), len(pts.get(e, [])) or 1) for e in epochs)
                + " |"
            )
        out.append("")
        if plots is not None:
            png = plots / f"{grid.name}-{task}-curve.png"
            _series_plot(png, f"{task}: success vs epoch", "epoch", series)
            out += [f"![{task} curve]({_link(png, link_dir)})", ""]
    out += [PAPER_CURVE_TEXT, ""]
    return "\n".join(out)


def _eta_section(grid: Grid, records: dict, plots: Path | None, link_dir: Path | None) -> str:
    etas = sorted(float(v) for v in grid.sweep[ETA_KEY])
    out = ["**η sweep** (success vs decoder-loss threshold η)", ""]
    out.append("| network | " + " | ".join(f"η={e:g}" for e in etas) + " |")
    out.append("|---" * (len(etas) + 1) + "|")
    by_label: dict[str, dict[float, list]] = {}
    keys = {(c.network, c.condition, c.task) for c in grid.cells}
    for net, cond, task in sorted(keys, key=lambda k: (NETWORK_ORDER.index(k[0]), k[1], k[2])):
        cols, pts = [], {}
        for e in etas:
            cells = [
                c
                for c in grid.cells
                if (c.network, c.condition, c.task) == (net, cond, task)
                and float(c.variant.as_dict().get(ETA_KEY, -1)) == e
            ]
            vals = [records[c.id]["success"] for c in cells if c.id in records]
            cols.append(_fmt(vals, len(cells)))
            if vals:
                pts[e] = vals
        label = f"{_row_label(net, cond, BASE)}, {task}"
        out.append(f"| {label} | " + " | ".join(cols) + " |")
        if pts:
            by_label[label] = pts
    out.append("")
    if plots is not None and by_label:
        png = plots / f"{grid.name}-eta.png"
        _series_plot(png, "success vs η", "η", by_label)
        out += [f"![eta sweep]({_link(png, link_dir)})", ""]
    out += [PAPER_ETA_TEXT, ""]
    return "\n".join(out)


def _ablation_section(grid: Grid, records: dict) -> str:
    out = ["**Layout ablation** (rows: denoiser; columns: encoder & decoder)", ""]
    out += ["| denoiser | MLP | Trans. | P-GATr |", "|---|---|---|---|"]
    for den, lab in (("unet", "U-Net"), ("transformer", "Trans.")):
        cols = []
        for codec in ("mlp", "trans", "pgatr"):
            net = CODEC_NETWORKS[(codec, den)]
            cells, recs = _group(grid, records, network=net, condition="state", variant=BASE)
            pm, ps = PAPER_ABLATION[(codec, den)]
            ours = _fmt([r["success"] for r in recs], len(cells)) if cells else "–"
            cols.append(f"{ours} [{pm:.2f} ± {ps:.2f}]")
        out.append(f"| {lab} | " + " | ".join(cols) + " |")
    return "\n".join(out) + "\n"


def _provenance(records: dict) -> str:
    if not records:
        return ""
    recs = list(records.values())

    def uniq(key):
        return ", ".join(sorted({str(r.get(key)) for r in recs}))

    return (
        f"Records from: card {uniq('card')}; commit {uniq('git_commit')}; torch {uniq('torch')}; "
        f"rollouts per evaluation {uniq('n_rollouts')}.\n"
    )


def render(
    grid: Grid,
    records: dict[str, dict],
    plots: Path | None = None,
    link_dir: Path | None = None,
    records_dir: Path | str = "profiling/results/experiments",
    clean_met: CleanMet | None = None,
) -> str:
    """The grid's report as markdown; PNGs go to ``plots`` (none when None). ``clean_met``:
    the MET column from a ``profile model`` result instead of the cells' own times."""
    ids = [c.id for c in grid.cells]
    have = [i for i in ids if i in records]
    out = [f"### Experiment `{grid.name}`", ""]
    if grid.description:
        out += [grid.description, ""]
    out += [
        f"Run: `python -m hpga_fast.experiment {_shown(grid.path)}`; report: "
        f"`python -m hpga_fast.experiment report {_shown(grid.path)}`. Records: "
        f"`{_shown(records_dir)}/{grid.name}/` "
        f"({len(have)} of {len(ids)} cells).",
        "",
        "Ours: mean ± std (sample std) over the recorded seeds, (recorded/planned) where several "
        "are planned, @Nep where our epochs differ from the paper's; [paper]. "
        + (
            "MET: s/epoch of forward + backward + optimizer of each network alone on its card, "
            f"from `{_shown(clean_met.path)}` ({clean_met.task} epochs; entries "
            + ", ".join(f"`{v}`" for v in clean_met.entry.values())
            + "); [paper, RTX 4090]. The cells' own times stay in their records."
            if clean_met is not None
            else "MET: mean s/epoch of forward + backward + optimizer over the row's recorded "
            "cells (first epoch included), with the card; [paper, RTX 4090]. Cells run with "
            "`--parallel` share their card, so their MET is a per-epoch cost only where a cell "
            "trained alone (the runs' `status.json` says how many ran at once); `--met=FILE` "
            "takes the column from a `profile model` result instead."
        ),
        "",
        _success_table(grid, records, clean_met),
    ]
    if any(r.get("val_loss_eps") is not None for r in records.values()):
        out.append(_pooled_section(grid, records))
    if grid.eval.curve_every:
        out.append(_curve_section(grid, records, plots, link_dir))
    if ETA_KEY in grid.sweep:
        out.append(_eta_section(grid, records, plots, link_dir))
    if any(c.network in ("mlp_u", "mlp_t", "trans_u", "trans_t") for c in grid.cells):
        out.append(_ablation_section(grid, records))
    prov = _provenance({i: records[i] for i in have})
    if prov:
        out.append(prov)
    missing = [i for i in ids if i not in records]
    if missing:
        out.append(f"Still unrun ({len(missing)}): " + ", ".join(f"`{i}`" for i in missing) + ".\n")
    else:
        out.append("Every cell of the grid is recorded.\n")
    return "\n".join(out)
