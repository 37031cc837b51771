"""Convergence plots: success rate against epoch and against training time, per task."""

from __future__ import annotations

import logging
import pathlib

from hpga_fast.atomic import atomic_path
from hpga_fast.profile.paper import NETWORK_ORDER, ordered

__all__ = ["plot_runs"]

log = logging.getLogger(__name__)


def plot_runs(runs: list, out_dir: pathlib.Path) -> dict[str, list[pathlib.Path]]:
    """Per task: ``convergence-<task>-epoch.png`` and ``convergence-<task>-time.png``.

    ``runs`` are :class:`hpga_fast.profile.convergence.RunRecord` s; returns the PNG paths per
    task (none without matplotlib).
    """
    try:
        import matplotlib
    except ImportError:
        log.warning("matplotlib is not installed (pip install matplotlib): no convergence plots")
        return {}
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    by_task: dict[str, list] = {}
    for r in runs:
        by_task.setdefault(r.task, []).append(r)
    written: dict[str, list[pathlib.Path]] = {}
    for task, rs in by_task.items():
        written[task] = []
        for kind in ("epoch", "time"):
            fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
            for r in sorted(rs, key=lambda r: (ordered([r.network], NETWORK_ORDER), r.run_dir)):
                pts = r.points
                if kind == "time":
                    pts = [p for p in pts if p[1] is not None]
                    xs = [p[1] / 60.0 for p in pts]
                else:
                    xs = [p[0] for p in pts]
                if not pts:
                    continue
                label = (
                    r.network
                    if len([x for x in rs if x.network == r.network]) == 1
                    else (f"{r.network} ({pathlib.Path(r.run_dir).name})")
                )
                ax.plot(xs, [p[2] for p in pts], marker="o", label=label)
            ax.set_xlabel("epoch" if kind == "epoch" else "training time (fwd+bwd), min")
            ax.set_ylabel("success rate")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{task}: success vs {'epoch' if kind == 'epoch' else 'training time'}")
            ax.grid(alpha=0.3)
            ax.legend()
            fig.tight_layout()
            path = out_dir / f"convergence-{task}-{kind}.png"
            with atomic_path(path) as tmp:
                fig.savefig(tmp)
            plt.close(fig)
            written[task].append(path)
    return written
