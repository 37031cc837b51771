"""The numbers of ``python -m hpga_fast.profile ddp``: steady rate, efficiency, loss-curve gaps,
the result document and its markdown table (definitions in :mod:`hpga_fast.profile.ddp`)."""

from __future__ import annotations

import json
import math
import pathlib
import statistics
from collections.abc import Iterable, Sequence

__all__ = [
    "TARGET_EFFICIENCY_2",
    "build_result",
    "compare_curves",
    "efficiency",
    "loss_curve",
    "markdown",
    "read_intervals",
    "steady_rate",
]

TARGET_EFFICIENCY_2 = 0.9  # issue 8: at least 90 % at 2 GPUs


def read_intervals(path: pathlib.Path) -> list[dict]:
    """The records of an ``intervals.jsonl``."""
    return [json.loads(x) for x in pathlib.Path(path).read_text().splitlines() if x.strip()]


def steady_rate(records: Sequence[dict]) -> dict:
    """Median samples/s and ms/step of the intervals after the first epoch.

    Parameters
    ----------
    records : interval records with ``epoch``, ``samples_per_s`` and ``ms_per_step``

    Returns
    -------
    dict
        ``samples_per_s``, ``ms_per_step`` (medians), ``intervals`` (how many were used),
        ``discarded`` (first-epoch intervals dropped).

    Raises
    ------
    ValueError
        When no interval is left after the first epoch.
    """
    if not records:
        raise ValueError("no interval records (empty intervals.jsonl)")
    first = min(int(r["epoch"]) for r in records)
    steady = [r for r in records if int(r["epoch"]) > first]
    if not steady:
        raise ValueError(
            f"all {len(records)} intervals are in the first epoch (warm-up): run at least two "
            "epochs"
        )
    return {
        "samples_per_s": float(statistics.median(float(r["samples_per_s"]) for r in steady)),
        "ms_per_step": float(statistics.median(float(r["ms_per_step"]) for r in steady)),
        "intervals": len(steady),
        "discarded": len(records) - len(steady),
    }


def loss_curve(records: Iterable[dict]) -> list[list[float]]:
    """``[[step, loss], ...]`` in step order (a repeated step keeps its last record)."""
    by_step = {int(r["step"]): float(r["loss"]) for r in records}
    return [[s, by_step[s]] for s in sorted(by_step)]


def efficiency(sps_n: float, n: int, sps_1: float) -> float:
    """``sps_n / (n * sps_1)``: 1.0 is perfect linear scaling."""
    if n < 1 or sps_1 <= 0:
        raise ValueError(f"efficiency needs n >= 1 and a positive N=1 rate (n={n}, sps_1={sps_1})")
    return sps_n / (n * sps_1)


def compare_curves(curve: Sequence[Sequence[float]], ref: Sequence[Sequence[float]]) -> dict:
    """Gap between a loss curve and the reference (N=1) curve at the steps both logged.

    Returns
    -------
    dict
        ``matched`` (number of shared steps), ``only_in_run`` / ``only_in_ref`` (steps logged by
        one side only), ``mean_abs``, ``max_abs``, ``max_abs_step``, ``mean_rel``, ``max_rel``
        (relative to ``|loss_1|``); the gap fields are None when no step is shared.
    """
    a = {int(s): float(v) for s, v in curve}
    b = {int(s): float(v) for s, v in ref}
    shared = sorted(a.keys() & b.keys())
    out: dict = {
        "matched": len(shared),
        "only_in_run": len(a.keys() - b.keys()),
        "only_in_ref": len(b.keys() - a.keys()),
        "mean_abs": None,
        "max_abs": None,
        "max_abs_step": None,
        "mean_rel": None,
        "max_rel": None,
    }
    if not shared:
        return out
    gaps = [abs(a[s] - b[s]) for s in shared]
    # A zero reference loss would make the relative gap meaningless; count it as absolute.
    rels = [g / abs(b[s]) if b[s] else g for g, s in zip(gaps, shared)]
    worst = max(range(len(gaps)), key=gaps.__getitem__)
    out.update(
        mean_abs=sum(gaps) / len(gaps),
        max_abs=gaps[worst],
        max_abs_step=shared[worst],
        mean_rel=sum(rels) / len(rels),
        max_rel=max(rels),
    )
    return out


def _tail_mean(curve: Sequence[Sequence[float]], frac: float = 0.1) -> float | None:
    """Mean loss over the last ``frac`` of the logged points (at least one): the trend's end."""
    if not curve:
        return None
    k = max(1, math.ceil(frac * len(curve)))
    return sum(v for _, v in curve[-k:]) / k


def build_result(meta: dict, runs: dict[str, dict]) -> dict:
    """The result document from the run metadata and the measured runs.

    Parameters
    ----------
    meta : top-level fields (card, command, task, scaling, steps, ...), copied in
    runs : ``{"plain": {...}, "1": {...}, "2": {...}}``, each with at least ``world_size``,
        ``samples_per_s`` and ``curve``

    Returns
    -------
    dict
        ``meta`` plus ``runs`` (with ``efficiency`` and ``final_loss`` filled in),
        ``curve_vs_1`` (every run except ``"1"`` against ``"1"``), ``ddp_overhead_1`` (how much
        slower torchrun N=1 is than the plain run, as a fraction), ``target_efficiency_2`` and
        ``meets_target_2`` (None without an N=2 run).

    Raises
    ------
    ValueError
        Without a ``"1"`` run.
    """
    if "1" not in runs:
        raise ValueError(f"no torchrun N=1 run among {sorted(runs)}: efficiency needs it")
    ref = runs["1"]
    out_runs = {}
    for label, r in runs.items():
        r = dict(r)
        r["efficiency"] = (
            None
            if label == "plain"
            else efficiency(r["samples_per_s"], int(r["world_size"]), ref["samples_per_s"])
        )
        r["final_loss"] = _tail_mean(r["curve"])
        out_runs[label] = r
    vs1 = {}
    for label, r in out_runs.items():
        if label == "1":
            continue
        c = compare_curves(r["curve"], ref["curve"])
        f, f1 = r["final_loss"], out_runs["1"]["final_loss"]
        c["final_loss_gap"] = None if f is None or f1 is None else f - f1
        vs1[label] = c
    plain = out_runs.get("plain")
    overhead = 1.0 - ref["samples_per_s"] / plain["samples_per_s"] if plain else None
    eff2 = out_runs["2"]["efficiency"] if "2" in out_runs else None
    return {
        **meta,
        "runs": out_runs,
        "curve_vs_1": vs1,
        "ddp_overhead_1": overhead,
        "target_efficiency_2": TARGET_EFFICIENCY_2,
        "meets_target_2": None if eff2 is None else bool(eff2 >= TARGET_EFFICIENCY_2),
    }


def _f(x: float | None, fmt: str = "{:.0f}") -> str:
    return "" if x is None else fmt.format(x)


def _order(label: str) -> tuple[int, int]:
    return (0, 0) if label == "plain" else (1, int(label))


def markdown(result: dict) -> str:
    """The README block: header lines and one table row per run."""
    threads = sorted(
        {(lab, r.get("omp_threads"), r.get("cpu_threads")) for lab, r in result["runs"].items()},
        key=lambda t: _order(t[0]),
    )
    thr = ""
    if any(t[1] is not None for t in threads):
        thr = " · threads/process " + ", ".join(f"{lab}: {c}" for lab, _, c in threads)
    head = (
        f"Card: {result['device_name']} · torch {result['torch']} · {result['preset']} "
        f"({result['task']}/{result['network']}) · backend {result['backend']} · "
        f"{result['scaling']} scaling, {result['batch_per_proc']} rows/process · "
        f"{result['steps']} steps ({result['epochs']} × {result['steps_per_epoch']}, first epoch "
        f"discarded){thr}\n"
        f"Command: `{result['command']}`\n\n"
        "| run | processes | global batch | samples/s | ms/step | efficiency | mean / max "
        "abs loss gap vs N=1 | max rel gap | final loss |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for label in sorted(result["runs"], key=_order):
        r = result["runs"][label]
        c = result["curve_vs_1"].get(label)
        gap = "—" if c is None else f"{_f(c['mean_abs'], '{:.4f}')} / {_f(c['max_abs'], '{:.4f}')}"
        rel = "—" if c is None else _f(c["max_rel"], "{:.1%}")
        eff = "—" if r["efficiency"] is None else f"{r['efficiency']:.1%}"
        rows.append(
            f"| {'plain (no torchrun)' if label == 'plain' else 'torchrun'} | {r['world_size']} | "
            f"{r['global_batch']} | {_f(r['samples_per_s'])} | {_f(r['ms_per_step'], '{:.1f}')} "
            f"| {eff} | {gap} | {rel} | {_f(r['final_loss'], '{:.4f}')} |"
        )
    tail = []
    if result.get("ddp_overhead_1") is not None:
        o = result["ddp_overhead_1"]
        tail.append(
            f"torchrun N=1 is {abs(o):.1%} {'slower' if o >= 0 else 'faster'} than plain "
            "(DDP wrapper and process group; gloo on CPU, NCCL on GPU)."
        )
    if result.get("meets_target_2") is not None:
        tail.append(
            f"Target ≥ {result['target_efficiency_2']:.0%} at N=2: "
            f"{'met' if result['meets_target_2'] else 'not met'}."
        )
    if result.get("note"):
        tail.append(result["note"])
    return head + "\n".join(rows) + "\n\n" + " ".join(tail) + "\n"
