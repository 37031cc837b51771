"""Generate demonstrations with the scripted experts into a robomimic-layout hdf5 file.

``python -m hpga_fast.data.generate --task=stack --episodes=200 --seed=0 --out=data/stack.hdf5
[--workers=N]``

Attempt ``i`` uses episode seed ``seed + i``; only successful episodes are kept, and the file
holds the successes of the lowest attempt indices, so the output is a function of (task,
episodes, seed) whatever the number of workers. Attempts run in rounds over a process pool
(spawn); generation stops with an error when ``max_attempts`` attempts did not give enough
successes. The file is written to a temporary name in the destination folder and moved into
place with ``os.replace``.

The CLI checks its arguments and that ``--out`` can be written before any worker starts (one
line, exit 2), refuses an existing ``--out`` unless ``--overwrite``, and on Ctrl-C or SIGTERM
ends its workers and leaves no file behind.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import math
import os
import signal
import time
from pathlib import Path

from hpga_fast.cli import UserError, check_writable_file, die_with_parent, exit_on_sigterm, run_cli

log = logging.getLogger(__name__)

_W: dict = {}


def _init_worker(task: str, env_seed: int, max_steps: int | None, tail: int,
                 pool_worker: bool = False) -> None:
    if pool_worker:
        # Ctrl-C reaches the whole process group: the parent ends the pool, workers must not
        # die mid-task on their own; a parent killed outright takes them with it.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        die_with_parent()
    from hpga_fast.envs.registry import make_env

    _W.update(task=task, env=make_env(task, env_seed), max_steps=max_steps, tail=tail)


def _attempt(seed: int):
    from hpga_fast.envs.experts import run_expert_episode

    ep = run_expert_episode(_W["env"], _W["task"], seed, max_steps=_W["max_steps"],
                            tail=_W["tail"])
    if not ep.success:  # failures need not travel back through the pipe
        ep.actions = ep.states = ep.rewards = None
        ep.obs = {}
    return ep


def env_args_for(task: str, seed: int) -> dict:
    """robomimic env metadata (env_name, type 1 = robosuite, env_kwargs) plus our task name."""
    import robosuite

    from hpga_fast.envs.registry import env_kwargs, get_task

    spec = get_task(task)
    return {
        "env_name": spec.env_name,
        "type": 1,
        "env_kwargs": env_kwargs(spec, seed),
        "task": spec.name,
        "env_version": robosuite.__version__,
    }


def generate(task: str, episodes: int | None = None, seed: int = 0, out: str | os.PathLike = "",
             workers: int | None = None, max_attempts: int | None = None,
             max_steps: int | None = None, tail: int = 0, progress: bool = True) -> dict:
    """Generate ``episodes`` successful demos of ``task`` and write them to ``out``.

    Parameters
    ----------
    task : registry task name.
    episodes : successful demos to keep (default TaskSpec.default_demos).
    seed : first episode seed; also the env construction seed and the split seed.
    out : destination hdf5 path.
    workers : processes (default min(2, cpu count)); 1 runs in this process.
    max_attempts : cap on attempts (default max(2 * episodes, episodes + 20)).
    max_steps : episode limit (default TaskSpec.max_steps).
    tail : steps kept after the first success.
    progress : show a tqdm bar.

    Returns
    -------
    dict with ``path``, ``episodes``, ``attempts``, ``success_rate``, ``steps``, ``wall_s``,
    ``steps_per_s``.
    """
    import multiprocessing as mp

    from tqdm import tqdm

    from hpga_fast.data.hdf5 import write_demos
    from hpga_fast.envs.registry import get_task

    spec = get_task(task)
    episodes = spec.default_demos if episodes is None else int(episodes)
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if not out:
        raise ValueError("an output path is needed (out=...)")
    workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    max_attempts = max(2 * episodes, episodes + 20) if max_attempts is None else int(max_attempts)
    t0 = time.perf_counter()
    results: dict[int, object] = {}
    bar = tqdm(total=episodes, desc=f"demos {spec.name}", disable=not progress)
    pool = None
    try:
        if workers > 1:
            pool = mp.get_context("spawn").Pool(
                workers, initializer=_init_worker,
                initargs=(spec.name, seed, max_steps, tail, True))
        else:
            _init_worker(spec.name, seed, max_steps, tail)
        next_i = 0
        while True:
            n_ok = sum(1 for r in results.values() if r.success)
            if n_ok >= episodes:
                break
            if next_i >= max_attempts:
                raise RuntimeError(
                    f"{spec.name}: only {n_ok} of {episodes} demos succeeded within "
                    f"{max_attempts} attempts (seeds {seed}..{seed + max_attempts - 1}); "
                    f"raise max_attempts or check the expert")
            # Enough attempts for the missing demos at the success rate so far, in whole
            # multiples of the worker count so no worker idles.
            rate = max(n_ok / next_i, 0.2) if next_i else 1.0
            need = math.ceil((episodes - n_ok) / rate)
            n = min(max_attempts - next_i, max(workers, math.ceil(need / workers) * workers))
            seeds = [seed + i for i in range(next_i, next_i + n)]
            it = pool.imap_unordered(_attempt, seeds) if pool is not None else map(_attempt, seeds)
            for ep in it:
                results[ep.seed - seed] = ep
                if ep.success:
                    bar.update(1)
                bar.set_postfix(attempts=len(results))
            next_i += n
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        _W.clear()
        bar.close()
    ordered = [results[i] for i in sorted(results)]
    kept = [r for r in ordered if r.success][:episodes]
    # Attempts beyond the last kept success were extra work of the final round.
    last = kept[-1].seed - seed + 1
    attempts = last
    n_succ = sum(1 for r in ordered[:last] if r.success)
    write_demos(out, spec.name, kept, env_args_for(spec.name, seed), split_seed=seed)
    wall = time.perf_counter() - t0
    steps = sum(r.length for r in ordered)
    res = {
        "path": str(out),
        "episodes": len(kept),
        "attempts": attempts,
        "success_rate": n_succ / attempts,
        "steps": int(sum(len(r.actions) for r in kept)),
        "wall_s": wall,
        "steps_per_s": steps / max(wall, 1e-9),
    }
    log.info("%s: %d demos from %d attempts (expert success %.3f), %d steps, %.1f s, "
             "%.0f env steps/s -> %s", spec.name, res["episodes"], attempts,
             res["success_rate"], res["steps"], wall, res["steps_per_s"], out)
    return res


def replay_check(path, demos: list[str] | None = None, env=None) -> dict[str, bool]:
    """Replay stored demos' actions from their stored initial states; success per demo.

    The env is rebuilt from the file's ``env_args`` (same construction seed and kwargs) unless
    one is passed.
    """
    from hpga_fast.data.hdf5 import read_demos
    from hpga_fast.envs.experts import replay_actions
    from hpga_fast.envs.registry import make_env

    ds = read_demos(path, demos=demos)
    if env is None:
        kw = dict(ds[0].env_args.get("env_kwargs", {}))
        env = make_env(ds[0].task, kw.pop("seed", 0), **kw)
    out = {}
    for d in ds:
        if d.states is None:
            raise ValueError(f"{path}, demo {d.name!r}, key 'states': needed for replay")
        ok, _ = replay_actions(env, d.states[0], d.actions)
        out[d.name] = ok
    return out


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line (exit 2 via run_cli), not usage + message
        raise UserError(f"{message} (see --help)")


def _check_args(args) -> None:
    """Everything that can be refused before the first worker starts."""
    from hpga_fast.envs.registry import get_task

    try:
        spec = get_task(args.task)
    except ValueError as e:
        raise UserError(f"--task: {e}") from None
    for name, v, lo in (("episodes", args.episodes, 1), ("workers", args.workers, 1),
                        ("max-attempts", args.max_attempts, 1), ("tail", args.tail, 0),
                        ("seed", args.seed, 0)):
        if v is not None and v < lo:
            raise UserError(f"invalid value {v!r} for --{name}: expected >= {lo}")
    episodes = args.episodes or spec.default_demos
    if args.max_attempts is not None and args.max_attempts < episodes:
        raise UserError(f"invalid value {args.max_attempts!r} for --max-attempts: expected >= "
                        f"--episodes ({episodes})")
    out = check_writable_file(args.out, "--out")
    if out.exists() and not args.overwrite:
        raise UserError(f"--out {str(out)!r} exists; pass --overwrite to replace it")
    if importlib.util.find_spec("robosuite") is None:
        raise UserError("generating demos needs robosuite (pip install -e '.[sim]')")


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    exit_on_sigterm()  # the pool is terminated and the temp file removed, as for Ctrl-C
    return run_cli(lambda: _main(argv), log)


def _main(argv) -> int:
    p = _Parser(description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=None,
                   help="successful demos to keep (default: the task's default_demos)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=None, help="default min(2, cpu count)")
    p.add_argument("--max-attempts", type=int, default=None)
    p.add_argument("--tail", type=int, default=0, help="steps kept after first success")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = p.parse_args(argv)
    _check_args(args)
    res = generate(args.task, args.episodes, args.seed, Path(args.out), args.workers,
                   args.max_attempts, tail=args.tail, progress=not args.no_progress)
    log.info("result: %s", {k: (round(v, 3) if isinstance(v, float) else v)
                            for k, v in res.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
