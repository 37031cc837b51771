"""Statistics of demonstration files: how long, how smooth, how varied.

``python -m hpga_fast.data.stats FILE [FILE ...] [--out stats.json] [--plot DIR]``

Per file (robomimic-layout hdf5, see :mod:`hpga_fast.data.hdf5`), over its demos:

* ``length_mean``, ``length_std``: steps per demo;
* ``still_frac``: share of steps whose end-effector speed is below 1 cm/s;
* ``path_ratio``: path length of the end effector over the straight-line distance from its
  first to its last position (mean over demos);
* ``jerk``: mean norm of the end-effector jerk (third difference of positions at 20 Hz, m/s^3);
* ``strategies``: distinct (grasp-yaw bin, approach side) pairs held by at least 5 % of the
  demos. The grasp yaw is the commanded wrist yaw at the first gripper close relative to the
  episode's first commanded yaw, modulo the gripper's 180 deg symmetry, in 4 bins of 45 deg
  centred on 0 (which face pair of a symmetric object was taken shows here: the yaw relative
  to the object is fixed by the faces); the approach side is where the hand was, seen from
  the grasp point, when it was last 5 cm away sideways within the 3 s before the close
  (``top`` when it came straight down).

Prints a markdown table; ``--out`` writes the numbers (and the strategy histograms) as JSON,
``--plot DIR`` one PNG per file with overlaid end-effector paths and speed profiles. Nothing
is written elsewhere.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from hpga_fast.cli import UserError, run_cli
from hpga_fast.envs import geometry as G
from hpga_fast.flags import help_text, parse

log = logging.getLogger(__name__)

FREQ = 20.0
STILL_SPEED = 0.01  # m/s
YAW_BINS = 4
APPROACH_WINDOW = 60  # steps before the close
APPROACH_DIST = 0.05  # m sideways from the grasp point
COLUMNS = ("demos", "length_mean", "length_std", "still_frac", "path_ratio", "jerk",
           "strategies")


def _first_close(grip: np.ndarray) -> int | None:
    closed = np.nonzero(np.asarray(grip).reshape(-1) > 0)[0]
    return int(closed[0]) if len(closed) else None


def demo_strategy(demo) -> tuple[str, str] | None:
    """(grasp-yaw bin, approach side) of one demo (None without a gripper close)."""
    t = _first_close(demo.actions[:, 6])
    if t is None:
        return None
    _, q, _ = G.action_to_pose(demo.actions[[0, t]])
    rel = float(G.quat_yaw(q[1]) - G.quat_yaw(q[0]))
    width = np.pi / YAW_BINS
    yaw_bin = int(np.floor(((rel + 0.5 * width) % np.pi) / width)) % YAW_BINS
    p = demo.obs["eef_pos"]
    back = p[max(0, t - APPROACH_WINDOW):t + 1, :2][::-1] - p[t, :2]
    far = np.nonzero(np.linalg.norm(back, axis=1) > APPROACH_DIST)[0]
    if len(far) == 0:
        side = "top"
    else:  # where the hand came from, in the world frame (the robot stands at -x)
        d = back[far[0]]
        ang = np.degrees(np.arctan2(d[1], d[0]))
        side = ("from+x", "from+y", "from-x", "from-y")[int(((ang + 45) % 360) // 90)]
    return f"yaw{int(round((yaw_bin * width) * 180 / np.pi))}", side


def demo_motion(eef_pos: np.ndarray) -> dict[str, float]:
    """Motion statistics of one end-effector path (T, 3)."""
    p = np.asarray(eef_pos, dtype=np.float64)
    v = np.diff(p, axis=0) * FREQ
    speed = np.linalg.norm(v, axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    straight = float(np.linalg.norm(p[-1] - p[0]))
    jerk = np.linalg.norm(np.diff(p, n=3, axis=0), axis=1) * FREQ**3 if len(p) > 3 else []
    return {
        "still": float(np.sum(speed < STILL_SPEED)), "steps": float(len(speed)),
        "path_ratio": path / straight if straight > 0.01 else float("nan"),
        "jerk_sum": float(np.sum(jerk)), "jerk_n": float(len(jerk)),
    }


def file_stats(path) -> dict:
    """The statistics of one file (see the module docstring), plus ``strategy_counts``."""
    import h5py

    from hpga_fast.data.hdf5 import read_demos
    from hpga_fast.envs.registry import get_task

    demos = read_demos(path)
    spec = get_task(demos[0].task)
    lengths = np.array([len(d) for d in demos], dtype=np.float64)
    motion = [demo_motion(d.obs["eef_pos"]) for d in demos]
    strat = Counter(s for d in demos if (s := demo_strategy(d)) is not None)
    need = max(1, int(np.ceil(0.05 * len(demos))))
    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f["data"].attrs.items()
                 if k in ("action_convention", "controller_type", "demo_style", "demo_source")}
    ratios = [m["path_ratio"] for m in motion if np.isfinite(m["path_ratio"])]
    return {
        "file": str(path), "task": spec.name, **{k: str(v) for k, v in attrs.items()},
        "demos": len(demos),
        "length_mean": float(lengths.mean()), "length_std": float(lengths.std()),
        "still_frac": sum(m["still"] for m in motion) / max(sum(m["steps"] for m in motion), 1),
        "path_ratio": float(np.mean(ratios)) if ratios else float("nan"),
        "jerk": sum(m["jerk_sum"] for m in motion) / max(sum(m["jerk_n"] for m in motion), 1),
        "strategies": sum(1 for c in strat.values() if c >= need),
        "strategy_counts": {f"{a}/{b}": c for (a, b), c in sorted(strat.items())},
    }


def markdown_table(rows: list[dict]) -> str:
    """The rows as a markdown table (file, task, style/source, then COLUMNS)."""
    head = ["file", "task", "made by", *COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        made = f"{r.get('demo_style', '?')}/{r.get('demo_source', '?')}"
        cells = [Path(r["file"]).name, r["task"], made]
        for c in COLUMNS:
            v = r[c]
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_file(path, out_dir: Path, max_demos: int = 20) -> Path:
    """PNG of overlaid end-effector paths (top and side view) and speed profiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hpga_fast.data.hdf5 import read_demos

    demos = read_demos(path)[:max_demos]
    fig, ax = plt.subplots(1, 3, figsize=(10, 3))
    for d in demos:
        p = d.obs["eef_pos"]
        ax[0].plot(p[:, 0], p[:, 1], lw=0.8, alpha=0.7)
        ax[1].plot(p[:, 0], p[:, 2], lw=0.8, alpha=0.7)
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) * FREQ
        ax[2].plot(np.arange(len(speed)) / FREQ, speed, lw=0.6, alpha=0.7)
    ax[0].set(xlabel="x (m)", ylabel="y (m)", title="top view")
    ax[1].set(xlabel="x (m)", ylabel="z (m)", title="side view")
    ax[2].set(xlabel="t (s)", ylabel="speed (m/s)", title="end-effector speed")
    fig.suptitle(f"{Path(path).name}: {len(demos)} demos", fontsize=9)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    dest = out_dir / f"{Path(path).stem}.png"
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=50)
    plt.close(fig)
    os.replace(tmp, dest)
    return dest


def _write_json(dest: Path, obj) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, dest)


@dataclass
class StatsArgs:
    """The flags of ``python -m hpga_fast.data.stats FILE...``."""

    out: str | None = None  # write the statistics as JSON here
    plot: str | None = None  # folder for one PNG per file


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        usage = "python -m hpga_fast.data.stats FILE... [--out JSON] [--plot DIR]\n\n" + __doc__
        sys.stdout.write(help_text(StatsArgs, usage))
        return 0
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    parsed, p = parse(argv, StatsArgs, positional=None)
    args = SimpleNamespace(**vars(parsed), files=p.positional)
    if not args.files:
        raise UserError("give at least one demo hdf5 file (see --help)")
    for f in args.files:
        if not Path(f).is_file():
            raise UserError(f"demo file {f!r} does not exist")
    if args.out is not None and Path(args.out).is_dir():
        raise UserError(f"--out={args.out!r} is a folder; give a file name")
    rows = []
    for f in args.files:
        try:
            rows.append(file_stats(f))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(markdown_table(rows))
    if args.out is not None:
        _write_json(Path(args.out), rows)
        log.info("wrote %s", args.out)
    if args.plot is not None:
        for f in args.files:
            log.info("wrote %s", plot_file(f, Path(args.plot)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
