"""Generate demonstrations into a robomimic-layout hdf5 file.

``python -m hpga_fast.data.generate --task stack --episodes 200 --seed 0 --out data/stack.hdf5
[--workers=N] [--style=scripted|teleop] [--source=expert|mimicgen [--source-demos=FILE]
[--source-count=10]]``

Without ``--episodes``, ``--style`` and ``--source`` the paper's recipe applies
(:func:`default_recipe`): Lift and Can 200 teleop-style demos; Stack and Square 200, Mug 300
MimicGen-style demos re-targeted from 10 teleop-style source demos. ``--source=expert`` runs the
``--style`` expert on every episode; ``--source=mimicgen`` re-targets source demos
(:mod:`hpga_fast.data.mimicgen`) read from ``--source-demos`` or made on the fly.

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

import importlib.util
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hpga_fast.cli import UserError, check_writable_file, die_with_parent, exit_on_sigterm, run_cli

log = logging.getLogger(__name__)

STYLES = ("scripted", "teleop")
SOURCES = ("expert", "mimicgen")


@dataclass(frozen=True)
class Recipe:
    """How a task's demos are made: count, expert style, and source (the expert on every
    episode, or MimicGen-style re-targeting of ``source_count`` source demos of that style)."""

    episodes: int
    style: str
    source: str
    source_count: int = 10


# The paper's data: Lift and Can from robomimic's proficient-human sets, Stack, Square and Mug
# generated with MimicGen (Mug 300 demos, the others 200).
PAPER_SOURCES = {"lift": "expert", "can": "expert", "stack": "mimicgen", "square": "mimicgen",
                 "mug": "mimicgen"}


def default_recipe(task: str) -> Recipe:
    """The default demos of ``task`` (count from ``TaskSpec.default_demos``); tasks outside the
    paper get their scripted expert."""
    from hpga_fast.envs.registry import get_task

    spec = get_task(task)
    if spec.name in PAPER_SOURCES:
        return Recipe(spec.default_demos, "teleop", PAPER_SOURCES[spec.name])
    from hpga_fast.envs.teleop import TELEOP_EXPERTS  # needs scipy; the paper's tasks do not

    style = "teleop" if spec.name in TELEOP_EXPERTS else "scripted"
    return Recipe(spec.default_demos, style, "expert")


_W: dict = {}


def _init_worker(task: str, env_seed: int, max_steps: int | None, tail: int,
                 expert_cls=None, pool_worker: bool = False) -> None:
    if pool_worker:
        # Ctrl-C reaches the whole process group: the parent ends the pool, workers must not
        # die mid-task on their own; a parent killed outright takes them with it.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        die_with_parent()
    from hpga_fast.envs.gl import NO_GL, use_backend

    use_backend(NO_GL)  # generation renders nothing: no OpenGL library needed (envs.gl)
    from hpga_fast.envs.registry import make_env

    _W.update(task=task, env=make_env(task, env_seed), max_steps=max_steps, tail=tail,
              expert_cls=expert_cls)


def _pool_init(*args) -> None:
    from hpga_fast.envs.pool import guarded_start

    guarded_start(_W, _init_worker, *args)


def _attempt(seed: int):
    from hpga_fast.envs.experts import run_expert_episode
    from hpga_fast.envs.pool import check_started

    check_started(_W, "demo generation")  # a worker that could not start ends generate()

    ep = run_expert_episode(_W["env"], _W["task"], seed, max_steps=_W["max_steps"],
                            tail=_W["tail"], expert_cls=_W.get("expert_cls"))
    if not ep.success:  # failures need not travel back through the pipe
        ep.actions = ep.states = ep.rewards = None
        ep.obs = {}
        ep.final_obs = {}
    return ep


def _episode_maker(task: str, style: str, source: str, source_demos, source_count: int,
                   seed: int):
    """The ``expert_cls`` of every attempt, and what the file records about it."""
    import functools

    from hpga_fast.envs.teleop import expert_class

    if source == "expert":
        return expert_class(task, style), {}
    from hpga_fast.data import mimicgen

    if source_demos is not None:
        sources = mimicgen.load_sources(source_demos, task)
        info = {"source_demos": str(source_demos)}
    else:
        sources = mimicgen.make_sources(task, source_count, seed, style=style)
        info = {"source_demos": f"{len(sources)} {style} episodes, seeds from "
                                f"{mimicgen.SOURCE_SEED_OFFSET + seed}"}
    info["source_count"] = len(sources)
    return functools.partial(mimicgen.MimicGenExpert, sources=sources), info


def _controller_type(env_args: dict) -> str:
    try:
        arm = env_args["env_kwargs"]["controller_configs"]["body_parts"]
        arm = arm["right"] if "right" in arm else arm["arms"]["right"]
        return str(arm["type"])
    except (KeyError, TypeError):
        return "unknown"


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
             max_steps: int | None = None, tail: int = 0, progress: bool = True,
             style: str | None = None, source: str | None = None, source_demos=None,
             source_count: int | None = None) -> dict:
    """Generate ``episodes`` successful demos of ``task`` and write them to ``out``.

    Parameters
    ----------
    task : registry task name.
    episodes : successful demos to keep (default TaskSpec.default_demos).
    seed : first episode seed; also the env construction seed and the split seed.
    out : destination hdf5 path.
    workers : processes (default min(2, cpu count)); 1 runs in this process.
    max_attempts : cap on attempts (default max(2 * episodes, episodes + 20), with 3 * episodes
        for MimicGen-style sources).
    max_steps : episode limit (default TaskSpec.max_steps).
    tail : steps kept after the first success.
    progress : show a tqdm bar.
    style, source, source_count : see :class:`Recipe` (None: :func:`default_recipe`).
    source_demos : hdf5 file of source demos for ``source="mimicgen"`` (None: made on the fly).

    Returns
    -------
    dict with ``path``, ``episodes``, ``attempts``, ``success_rate``, ``steps``, ``wall_s``,
    ``steps_per_s``.
    """
    from tqdm import tqdm

    from hpga_fast.data.hdf5 import write_demos
    from hpga_fast.envs.gl import NO_GL, use_backend
    from hpga_fast.envs.pool import WorkerPool

    use_backend(NO_GL)  # before robosuite is imported here (the source demos, the env args)
    from hpga_fast.envs.registry import get_task

    spec = get_task(task)
    recipe = default_recipe(spec.name)
    style = recipe.style if style is None else style
    source = recipe.source if source is None else source
    source_count = recipe.source_count if source_count is None else int(source_count)
    if style not in STYLES:
        raise ValueError(f"style must be one of {list(STYLES)}, got {style!r}")
    if source not in SOURCES:
        raise ValueError(f"source must be one of {list(SOURCES)}, got {source!r}")
    if source_demos is not None and source != "mimicgen":
        raise ValueError(f"source_demos={str(source_demos)!r} needs source='mimicgen'")
    episodes = recipe.episodes if episodes is None else int(episodes)
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if not out:
        raise ValueError("an output path is needed (out=...)")
    workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    # MimicGen-style re-targeting fails more often than an expert (Square: ~0.6 here)
    factor = 3 if source == "mimicgen" else 2
    max_attempts = (max(factor * episodes, episodes + 20) if max_attempts is None
                    else int(max_attempts))
    t0 = time.perf_counter()
    expert_cls, made_from = _episode_maker(spec.name, style, source, source_demos, source_count,
                                           seed)
    results: dict[int, object] = {}
    bar = tqdm(total=episodes, desc=f"demos {spec.name}", disable=not progress)
    pool = None
    try:
        if workers > 1:
            from hpga_fast.envs.gl import NO_GL, use_backend

            use_backend(NO_GL)  # workers inherit it (an `import robosuite` here rewrites it)
            pool = WorkerPool(workers, _pool_init,
                              (spec.name, seed, max_steps, tail, expert_cls, True),
                              "demo generation")  # fmt: skip
        else:
            _init_worker(spec.name, seed, max_steps, tail, expert_cls)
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
        _W.clear()
        bar.close()
    ordered = [results[i] for i in sorted(results)]
    kept = [r for r in ordered if r.success][:episodes]
    # Attempts beyond the last kept success were extra work of the final round.
    last = kept[-1].seed - seed + 1
    attempts = last
    n_succ = sum(1 for r in ordered[:last] if r.success)
    env_args = env_args_for(spec.name, seed)
    attrs = {"action_convention": "absolute", "controller_type": _controller_type(env_args),
             "demo_style": style, "demo_source": source, **made_from}
    write_demos(out, spec.name, kept, env_args, split_seed=seed, attrs=attrs)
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
        "style": style,
        "source": source,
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


@dataclass
class GenerateArgs:
    """The flags of ``python -m hpga_fast.data.generate``."""

    task: str | None = None  # required: lift, can, stack, square or mug
    episodes: int | None = None  # successful demos to keep; None: the task's default_demos
    seed: int = 0  # attempt i uses episode seed seed + i
    out: str | None = None  # required: the hdf5 file to write
    workers: int | None = None  # generating processes; None: min(2, cpu count)
    max_attempts: int | None = None  # give up after this many attempts (>= --episodes)
    tail: int = 0  # steps kept after the first success
    no_progress: bool = False  # no progress bar
    overwrite: bool = False  # replace an existing --out
    style: str | None = None  # expert style, scripted or teleop; None: the task's recipe
    source: str | None = None  # expert on every episode, or mimicgen re-targeting
    # hdf5 of source demos for --source=mimicgen; None: made on the fly
    source_demos: str | None = None
    source_count: int | None = None  # source demos made on the fly for --source=mimicgen (10)


def _check_args(args) -> None:
    """Everything that can be refused before the first worker starts."""
    from hpga_fast.envs.registry import get_task

    for name in ("task", "out"):
        if getattr(args, name) is None:
            raise UserError(f"--{name} is required (see --help)")
    for name, value, allowed in (("style", args.style, STYLES), ("source", args.source, SOURCES)):
        if value is not None and value not in allowed:
            raise UserError(f"invalid value {value!r} for --{name}: expected one of {allowed}")
    try:
        spec = get_task(args.task)
    except ValueError as e:
        raise UserError(f"--task: {e}") from None
    for name, v, lo in (("episodes", args.episodes, 1), ("workers", args.workers, 1),
                        ("max-attempts", args.max_attempts, 1), ("tail", args.tail, 0),
                        ("seed", args.seed, 0)):
        if v is not None and v < lo:
            raise UserError(f"invalid value {v!r} for --{name}: expected >= {lo}")
    episodes = args.episodes or default_recipe(spec.name).episodes
    if args.max_attempts is not None and args.max_attempts < episodes:
        raise UserError(f"invalid value {args.max_attempts!r} for --max-attempts: expected >= "
                        f"--episodes ({episodes})")
    out = check_writable_file(args.out, "--out")
    if out.exists() and not args.overwrite:
        raise UserError(f"--out {str(out)!r} exists; pass --overwrite to replace it")
    if args.source_demos is not None and args.source == "expert":
        raise UserError(f"--source-demos={args.source_demos} needs --source=mimicgen")
    if args.source_demos is not None:
        args.source = "mimicgen"
        if not Path(args.source_demos).is_file():
            raise UserError(f"--source-demos={args.source_demos}: no such file")
    if args.source_count is not None and args.source_count <= 0:
        raise UserError(f"invalid value {args.source_count!r} for --source-count: expected >= 1")
    if importlib.util.find_spec("robosuite") is None:
        raise UserError("generating demos needs robosuite (pip install -e '.[sim]')")


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    exit_on_sigterm()  # the pool is terminated and the temp file removed, as for Ctrl-C
    return run_cli(lambda: _main(argv), log)


def _main(argv) -> int:
    from hpga_fast.envs.gl import NO_GL, use_backend
    from hpga_fast.flags import help_text, parse

    use_backend(NO_GL)  # before the checks import robosuite (the Mug task's module)

    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        sys.stdout.write(help_text(GenerateArgs, __doc__, dashes=True))
        return 0
    args, _ = parse(argv, GenerateArgs, dashes=True)
    _check_args(args)
    res = generate(args.task, args.episodes, args.seed, Path(args.out), args.workers,
                   args.max_attempts, tail=args.tail, progress=not args.no_progress,
                   style=args.style, source=args.source, source_demos=args.source_demos,
                   source_count=args.source_count)
    log.info("result: %s", {k: (round(v, 3) if isinstance(v, float) else v)
                            for k, v in res.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
