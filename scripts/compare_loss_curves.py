"""Per-epoch training loss of several runs, side by side: a plot and the largest gap.

    python scripts/compare_loss_curves.py RUN_A RUN_B [...] --out PNG [--labels a,b]

Each RUN is a run directory (or a folder holding its ``metrics.jsonl``, as the experiment
runner's ``--pack`` tar holds them under ``<grid>/runs/<cell>/``). Prints one line per epoch
(the losses and the relative gap of each run to the first) and the largest gap, and draws the
curves into ``--out``. Made for issue 31's check that the fused P-GATr block kernels train like
the per-op kernels (same seed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _fail(msg: str) -> None:
    sys.stderr.write(f"compare_loss_curves: {msg}\n")
    raise SystemExit(2)


def losses(run: Path) -> list[float]:
    """The per-epoch ``loss`` of a run's metrics.jsonl, in epoch order."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        _fail(f"no metrics.jsonl in {str(run)!r}")
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    recs = [r for r in recs if "loss" in r and "epoch" in r]
    if not recs:
        _fail(f"{str(path)!r} has no per-epoch loss")
    return [r["loss"] for r in sorted(recs, key=lambda r: r["epoch"])]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--labels", default="", help="comma list, one per run (default: folder names)")
    a = ap.parse_args(argv)
    if len(a.runs) < 2:
        _fail(f"need at least two runs to compare, got {len(a.runs)}")
    labels = a.labels.split(",") if a.labels else [r.name for r in a.runs]
    if len(labels) != len(a.runs):
        _fail(f"--labels has {len(labels)} names for {len(a.runs)} runs")
    if a.out.exists():
        _fail(f"{str(a.out)!r} exists; not overwriting it")
    curves = [losses(r) for r in a.runs]
    n = min(len(c) for c in curves)
    worst = 0.0
    for e in range(n):
        gaps = [abs(c[e] - curves[0][e]) / abs(curves[0][e]) for c in curves[1:]]
        worst = max(worst, *gaps)
        sys.stdout.write(f"epoch {e + 1:3d} " + " ".join(f"{c[e]:.5f}" for c in curves)
                         + " gap " + " ".join(f"{g:.2%}" for g in gaps) + "\n")  # fmt: skip
    sys.stdout.write(f"largest relative gap to {labels[0]} over {n} epochs: {worst:.2%}\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, c in zip(labels, curves, strict=True):
        ax.plot(range(1, len(c) + 1), c, label=label, marker=".")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss (epoch mean)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    tmp = a.out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
