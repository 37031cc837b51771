"""One JSON record per finished cell, and where the runs and records live.

``<out_dir>/<grid>/<cell>.json`` (default ``profiling/results/experiments/``) is written once,
atomically, when a cell's training and evaluations are done; its presence means "recorded" and
the runner skips the cell. Records hold what a reader of the table needs to trust a number:
the trained config, the per-rollout outcomes, MET and training time from the trainer's
``metrics.jsonl``, the card, the torch version, the git commit and the commands.
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

from hpga_fast.atomic import atomic_write
from hpga_fast.profile.common import PROFILING, ROOT

__all__ = [
    "DEFAULT_OUT",
    "DEFAULT_RUNS",
    "git_commit",
    "load_records",
    "met_stats",
    "provenance",
    "record_path",
    "write_record",
]

log = logging.getLogger("hpga_fast.experiment")

DEFAULT_OUT = PROFILING / "results" / "experiments"
DEFAULT_RUNS = Path("runs") / "experiments"


def record_path(out_dir: Path, grid: str, cell_id: str) -> Path:
    return Path(out_dir) / grid / f"{cell_id}.json"


def write_record(path: Path, record: dict) -> None:
    atomic_write(path, json.dumps(record, indent=1) + "\n")


def load_records(out_dir: Path, grid: str) -> dict[str, dict]:
    """Every record of ``grid`` by cell id (unreadable files are skipped with a warning)."""
    d = Path(out_dir) / grid
    out = {}
    for f in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            rec = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as e:
            log.warning("skipping unreadable record %s (%s)", f, e)
            continue
        out[rec.get("cell", f.stem)] = rec
    return out


def git_commit(root: Path = ROOT) -> tuple[str | None, bool | None]:
    """(HEAD commit, tracked files modified) of the source tree, or (None, None) without git."""
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=20,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            timeout=20,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    return head or None, bool(dirty)


def provenance(commit: str | None = None) -> dict[str, Any]:
    """Versions, host and commit for a record; ``commit`` (given) wins over git's answer.

    GPU hosts get a copy of the tree without ``.git``: pass the commit the copy was made from.
    """
    import torch

    head, dirty = git_commit()
    try:
        import triton

        triton_v = triton.__version__
    except ImportError:
        triton_v = None
    return {
        "git_commit": commit or head,
        "git_dirty": None if commit else dirty,
        "torch": torch.__version__,
        "triton": triton_v,
        "python": platform.python_version(),
        "host_cpus": os.cpu_count(),
        "recorded_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def met_stats(metrics_path: Path) -> dict[str, Any]:
    """MET (forward + backward + optimizer seconds per epoch) from a run's ``metrics.jsonl``.

    Returns ``met_s`` (mean over epochs, the paper's MET and the trainer's summary value),
    ``met_median_s`` (steady state: the first epoch holds JIT compilation and graph capture),
    ``met_first_epoch_s``, ``epochs``, ``train_time_s`` (sum of MET) and ``epoch_wall_s``
    (summed wall time of the epochs, over every invocation of a resumed run); and, of the last
    epoch, ``loss_eps`` (the training ε-loss) and ``val_loss_eps`` (the held-out ε-loss,
    ``data.val_path``; None without it).
    """
    import statistics

    recs = []
    for line in Path(metrics_path).read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        if "met_s" in r and not r.get("final_eval"):
            recs.append(r)
    recs.sort(key=lambda r: r["epoch"])
    mets = [float(r["met_s"]) for r in recs]
    if not mets:
        return {"met_s": None, "met_median_s": None, "met_first_epoch_s": None, "epochs": 0}
    last = recs[-1]
    return {
        "met_s": statistics.fmean(mets),
        "met_median_s": statistics.median(mets),
        "met_first_epoch_s": mets[0],
        "epochs": int(recs[-1]["epoch"]),
        "train_time_s": float(sum(mets)),
        "epoch_wall_s": float(sum(float(r.get("epoch_wall_s", 0.0)) for r in recs)),
        "loss_eps": last.get("loss_eps"),
        "val_loss_eps": last.get("val_loss_eps"),
    }
