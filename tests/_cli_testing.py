"""Helpers of the CLI guard tests: tiny runs, one-line error checks, file snapshots."""

from __future__ import annotations

import hashlib
import logging
import os
import sys
from pathlib import Path

from _fakes import fake_episode

REPO = Path(__file__).resolve().parents[1]


def tiny_argv(out: Path, *extra: str) -> list[str]:
    """A training run of seconds: tiny preset, synthetic demos, 3 steps per epoch."""
    return [
        "--preset=tiny",
        "--data.synthetic=true",
        "--data.synthetic_episodes=1",
        "--device=cpu",
        f"--out_dir={out}",
        "--train.epochs=1",
        "--train.batch_size=16",
        "--train.max_steps_per_epoch=3",
        "--train.progress=false",
        "--train.tensorboard=false",
        *extra,
    ]


def errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


def one_error(caplog, *needles: str) -> str:
    """The single ERROR record of a refused command: one line holding every needle."""
    errs = errors(caplog)
    assert len(errs) == 1, errs
    msg = errs[0]
    assert "\n" not in msg and "Traceback" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def snapshot(d: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``d`` (to show nothing was touched)."""
    if not d.exists():
        return {}
    return {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.rglob("*"))
        if p.is_file()
    }


def stderr_lines(text: str) -> list[str]:
    """Non-empty stderr lines of a child, without robosuite's import-time warnings."""
    return [x for x in text.splitlines() if x.strip() and "robosuite" not in x.lower()]


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *sys.path[1:]])
    env.setdefault("NUMBA_CACHE_DIR", "/tmp/hpga-numba-cache")
    env["OMP_NUM_THREADS"] = "1"
    return env


def write_fake_demos(
    path: Path, task: str = "lift", n: int = 3, T: int = 30, first: int = 0
) -> Path:
    """A small robomimic-layout file as the generator writes it (random poses; episode ``i``
    drawn from seed ``first + i``)."""
    from hpga_fast.data.hdf5 import write_demos

    env_args = {"env_name": task.capitalize(), "type": 1, "env_kwargs": {}, "task": task}
    eps = [fake_episode(T, i, task, object_vector=True) for i in range(first, first + n)]
    write_demos(path, task, eps, env_args)
    return path


def _state(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2 :].split()[0]


def alive(pids: list[int]) -> list[int]:
    """The pids that still run (not gone, not zombies)."""
    return [p for p in pids if _state(p) not in (None, "Z")]


def descendants(pid: int) -> list[int]:
    """Living descendant pids of ``pid`` (from /proc; zombies excluded)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] == "Z":
            continue
        children.setdefault(int(fields[1]), []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out
