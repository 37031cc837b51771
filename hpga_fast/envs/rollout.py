"""Vectorised policy evaluation: N seeded episodes over worker processes.

``evaluate(task, policy_factory, n_rollouts, seed0, workers)`` runs episode ``i`` with seed
``EVAL_SEED_OFFSET + seed0 + i`` (disjoint from the demo seeds ``seed .. seed + k`` the generator
uses), counts an episode as a success if the task's success predicate holds at any step, and
stops it at success or at the task's ``max_steps``.

Policy protocol: ``policy_factory`` is a picklable zero-argument callable (a module-level
function, a ``functools.partial`` of one, or an instance of a module-level class) returning an
object with ``reset()`` and ``act(obs_history: list[dict]) -> np.ndarray (n, 7)``: a chunk of
absolute OSC_POSE actions executed one by one (receding horizon); the policy is queried again
when the chunk is used up. ``obs_history`` holds the :func:`extract_obs` dicts of the episode so
far, the current one last (after ``obs_wrapper``, if any).

Workers use the ``spawn`` start method (safe with torch and MuJoCo); ``workers=1`` runs in this
process. Each worker builds its env and policy once and reuses them across its episodes.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hpga_fast.envs.noise import PoseNoise, PoseNoiseConfig
from hpga_fast.envs.registry import extract_obs, get_task, make_env, reset_env, task_success

log = logging.getLogger(__name__)

EVAL_SEED_OFFSET = 10_000_000

# Per-process state of a worker (env and policy are built once per process).
_W: dict[str, Any] = {}


def _make_wrapper(obs_wrapper, seed: int):
    if obs_wrapper is None:
        return None
    if isinstance(obs_wrapper, PoseNoiseConfig):
        return PoseNoise(obs_wrapper, seed=seed)
    if isinstance(obs_wrapper, PoseNoise):
        obs_wrapper.reset(seed)
        return obs_wrapper
    # A factory: seed -> callable(obs) -> obs
    return obs_wrapper(seed)


def _init_worker(task: str, policy_factory: Callable, env_seed: int, env_kw: dict,
                 n_threads: int | None) -> None:
    _W.clear()
    _W["task"] = task
    _W["env"] = make_env(task, env_seed, **env_kw)
    _W["policy"] = policy_factory()
    if n_threads is not None and "torch" in sys.modules:
        # Several workers on few cores: torch's default one-thread-per-core oversubscribes.
        sys.modules["torch"].set_num_threads(n_threads)


def _run_one(args) -> dict:
    seed, max_steps, obs_wrapper = args
    task, env, policy = _W["task"], _W["env"], _W["policy"]
    wrapper = _make_wrapper(obs_wrapper, seed)
    t_pol = t_sim = 0.0
    t0 = time.perf_counter()
    raw = reset_env(env, seed)
    if hasattr(policy, "reset"):
        policy.reset()

    def observe(raw):
        o = extract_obs(task, raw)
        return wrapper(o) if wrapper is not None else o

    history = [observe(raw)]
    queue: list[np.ndarray] = []
    success, length, calls = False, 0, 0
    for _ in range(max_steps):
        if not queue:
            tp = time.perf_counter()
            chunk = np.asarray(policy.act(history), dtype=np.float64)
            t_pol += time.perf_counter() - tp
            calls += 1
            if chunk.ndim == 1:
                chunk = chunk[None]
            if chunk.ndim != 2 or chunk.shape[1] != 7 or len(chunk) == 0:
                raise ValueError(f"policy.act must return (n, 7) actions, got {chunk.shape}")
            queue = list(chunk)
        a = queue.pop(0)
        ts = time.perf_counter()
        raw, _, _, _ = env.step(a)
        length += 1
        if task_success(env):
            success = True
        t_sim += time.perf_counter() - ts
        if success:
            break
        history.append(observe(raw))
    return {
        "seed": int(seed),
        "success": bool(success),
        "length": int(length),
        "policy_calls": calls,
        "policy_s": t_pol,
        "sim_s": t_sim,
        "episode_s": time.perf_counter() - t0,
    }


def evaluate(
    task: str,
    policy_factory: Callable[[], Any],
    n_rollouts: int,
    seed0: int = 0,
    workers: int = 1,
    max_steps: int | None = None,
    obs_wrapper=None,
    progress: bool = True,
    env_kw: dict | None = None,
) -> dict:
    """Evaluate a policy on ``n_rollouts`` seeded episodes.

    Parameters
    ----------
    task : registered task name.
    policy_factory : picklable zero-arg callable returning the policy (see module docstring).
    n_rollouts : number of episodes.
    seed0 : first evaluation seed is ``EVAL_SEED_OFFSET + seed0``.
    workers : processes (1: in this process).
    max_steps : per-episode limit (default TaskSpec.max_steps).
    obs_wrapper : None, a :class:`PoseNoiseConfig` (a :class:`PoseNoise` seeded per episode
        with the episode seed), or a picklable ``factory(seed) -> callable(obs) -> obs``.
    progress : show a tqdm bar.
    env_kw : extra keyword arguments for :func:`make_env`.

    Returns
    -------
    dict with ``task``, ``n_rollouts``, ``success_rate``, ``outcomes`` (list of dicts with
    ``seed``, ``success``, ``length`` and per-episode timings, ordered by seed), ``mean_length``,
    ``wall_s``, ``env_steps``, ``steps_per_s`` (env steps over wall time, all workers),
    ``policy_s`` and ``sim_s`` (summed over episodes), ``workers``.
    """
    from tqdm import tqdm

    spec = get_task(task)
    if int(n_rollouts) <= 0:
        raise ValueError(f"n_rollouts must be positive, got {n_rollouts!r}")
    if int(workers) <= 0:
        raise ValueError(f"workers must be positive, got {workers!r}")
    max_steps = spec.max_steps if max_steps is None else int(max_steps)
    base = EVAL_SEED_OFFSET + int(seed0)
    seeds = [base + i for i in range(int(n_rollouts))]
    workers = min(int(workers), len(seeds))
    env_kw = dict(env_kw or {})
    jobs = [(s, max_steps, obs_wrapper) for s in seeds]
    t0 = time.perf_counter()
    bar = tqdm(total=len(seeds), desc=f"eval {spec.name}", disable=not progress, leave=False)
    outcomes = []
    if workers == 1:
        _init_worker(spec.name, policy_factory, base, env_kw, None)
        try:
            for j in jobs:
                outcomes.append(_run_one(j))
                bar.update(1)
                bar.set_postfix(success=np.mean([o["success"] for o in outcomes]))
        finally:
            _W.clear()
    else:
        ctx = mp.get_context("spawn")
        n_threads = max(1, (os.cpu_count() or 1) // workers)
        with ctx.Pool(workers, initializer=_init_worker,
                      initargs=(spec.name, policy_factory, base, env_kw, n_threads)) as pool:
            for o in pool.imap_unordered(_run_one, jobs):
                outcomes.append(o)
                bar.update(1)
                bar.set_postfix(success=np.mean([x["success"] for x in outcomes]))
    bar.close()
    wall = time.perf_counter() - t0
    outcomes.sort(key=lambda o: o["seed"])
    steps = int(sum(o["length"] for o in outcomes))
    res = {
        "task": spec.name,
        "n_rollouts": len(outcomes),
        "success_rate": float(np.mean([o["success"] for o in outcomes])),
        "outcomes": outcomes,
        "mean_length": float(np.mean([o["length"] for o in outcomes])),
        "wall_s": wall,
        "env_steps": steps,
        "steps_per_s": steps / max(wall, 1e-9),
        "policy_s": float(sum(o["policy_s"] for o in outcomes)),
        "sim_s": float(sum(o["sim_s"] for o in outcomes)),
        "workers": workers,
        "max_steps": max_steps,
    }
    log.info("eval %s: success %.3f over %d rollouts, %.1f s, %.0f env steps/s",
             spec.name, res["success_rate"], res["n_rollouts"], wall, res["steps_per_s"])
    return res
