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
process. Each worker builds its envs and policy once and reuses them across its episodes.
``batch=k`` runs up to k episodes of a worker side by side (one env each) and, for a policy
with ``act_batch(histories: list[list[dict]]) -> list[np.ndarray]``, asks it once for every
episode whose chunk is used up (such a policy must not keep per-episode state: ``reset()`` is
called once per group).

OpenGL: none unless ``video`` is given (``MUJOCO_GL=disable`` in every worker, see
:mod:`hpga_fast.envs.gl`); filmed episodes render in the workers (:mod:`hpga_fast.envs.video`).
A worker that cannot start (its initializer raised) makes ``evaluate`` raise
:class:`hpga_fast.envs.pool.WorkerStartError` with the worker's error, instead of the pool
respawning it forever; one that dies mid-episode (a crash in native code, the OOM killer)
raises :class:`hpga_fast.envs.pool.WorkerDiedError` instead of waiting for it.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hpga_fast.cli import die_with_parent
from hpga_fast.envs.gl import NO_GL, render_backend, use_backend
from hpga_fast.envs.noise import PoseNoise, PoseNoiseConfig
from hpga_fast.envs.pool import WorkerPool, check_started, guarded_start
from hpga_fast.envs.registry import extract_obs, get_task, make_env, reset_env, task_success
from hpga_fast.envs.video import Recorder, VideoSpec, check_render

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
                 n_threads: int | None, gl_backend: str = NO_GL, video=None) -> None:
    _W.clear()
    use_backend(gl_backend)  # before this process first imports robosuite (envs.gl)
    if gl_backend != NO_GL and importlib.util.find_spec("triton") is not None:
        # triton's libtriton carries its own LLVM; loaded after OSMesa's llvmpipe (the first
        # policy call imports it) it segfaults (CPU, 2026-12-21), loaded before it is fine
        import triton  # noqa: F401
    _W["task"], _W["video"] = task, video
    _W["envs"] = [make_env(task, env_seed, **env_kw)]
    _W["env_seed"], _W["env_kw"] = env_seed, env_kw
    _W["policy"] = policy_factory()
    if n_threads is not None and "torch" in sys.modules:
        # Several workers on few cores: torch's default one-thread-per-core oversubscribes.
        sys.modules["torch"].set_num_threads(n_threads)


def _worker_envs(n: int) -> list:
    """The worker's first ``n`` envs, built on first use and kept (reset reseeds them)."""
    envs = _W["envs"]
    while len(envs) < n:
        envs.append(make_env(_W["task"], _W["env_seed"] + len(envs), **_W["env_kw"]))
    return envs[:n]


class _Episode:
    """One seeded episode in progress: its env, observation history and action queue."""

    def __init__(self, task: str, env, seed: int, obs_wrapper, recorder=None) -> None:
        self.task, self.env, self.seed = task, env, int(seed)
        self.wrapper = _make_wrapper(obs_wrapper, seed)
        self.t0 = time.perf_counter()
        self.t_pol = self.t_sim = 0.0
        self.success, self.length, self.calls = False, 0, 0
        self.queue: list[np.ndarray] = []
        self.history = [self._observe(reset_env(env, seed))]
        # envs.video.Recorder of a filmed episode; `boundaries`: steps where a chunk began
        self.recorder, self.boundaries, self.video = recorder, [], None
        if recorder is not None:
            recorder.add(env, 0, self.boundaries, False)

    def _observe(self, raw) -> dict:
        o = extract_obs(self.task, raw)
        return self.wrapper(o) if self.wrapper is not None else o

    def give(self, chunk, seconds: float) -> None:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[1] != 7 or len(chunk) == 0:
            raise ValueError(f"policy.act must return (n, 7) actions, got {chunk.shape}")
        self.queue = list(chunk)
        self.calls += 1
        self.t_pol += seconds
        self.boundaries.append(self.length)

    def step(self) -> None:
        ts = time.perf_counter()
        raw, _, _, _ = self.env.step(self.queue.pop(0))
        self.length += 1
        self.success = task_success(self.env)
        self.t_sim += time.perf_counter() - ts
        if self.recorder is not None:
            self.recorder.add(self.env, self.length, self.boundaries, self.success)
        if not self.success:
            self.history.append(self._observe(raw))

    def finish(self) -> None:
        if self.recorder is not None:
            self.video = self.recorder.close(self.success)
            self.recorder = None

    def result(self) -> dict:
        out = {
            "seed": self.seed,
            "success": bool(self.success),
            "length": int(self.length),
            "policy_calls": self.calls,
            "policy_s": self.t_pol,
            "sim_s": self.t_sim,
            "episode_s": time.perf_counter() - self.t0,
        }
        if self.video is not None:
            out["video"] = self.video
        return out


def _lockstep(seeds: list[int], max_steps: int, obs_wrapper) -> list[dict]:
    """Run the episodes of ``seeds`` side by side, one env each, until success or max_steps.

    Whenever episodes have used up their action chunks, the policy is asked once for all of
    them: ``act_batch(histories)`` when there are several, ``act(history)`` for one. A batched
    call's time is shared evenly among its episodes' ``policy_s``.
    """
    task, policy = _W["task"], _W["policy"]
    if hasattr(policy, "reset"):
        policy.reset()
    envs = _worker_envs(len(seeds))
    video = _W.get("video")
    active = []
    for env, s in zip(envs, seeds):
        filmed = video is not None and s - _W["env_seed"] < video.n
        rec = Recorder(video, s, max_steps) if filmed else None
        active.append(_Episode(task, env, s, obs_wrapper, rec))
    done = []
    try:
        _run_episodes(policy, active, done, max_steps)
    finally:
        for e in active + done:  # an error mid-episode leaves no partial video behind
            if e.recorder is not None:
                e.recorder.abort()
    return [e.result() for e in done]


def _run_episodes(policy, active: list[_Episode], done: list[_Episode], max_steps: int) -> None:
    """Step ``active`` episodes in lockstep until each is done (moved to ``done``)."""
    while active:
        need = [e for e in active if not e.queue]
        if need:
            tp = time.perf_counter()
            if len(need) == 1:
                chunks = [policy.act(need[0].history)]
            else:
                chunks = list(policy.act_batch([e.history for e in need]))
            dt = (time.perf_counter() - tp) / len(need)
            if len(chunks) != len(need):
                raise ValueError(
                    f"act_batch returned {len(chunks)} chunks for {len(need)} histories"
                )
            for e, c in zip(need, chunks):
                e.give(c, dt)
        running = []
        for e in active:
            e.step()
            if e.success or e.length >= max_steps:
                e.finish()
                done.append(e)
            else:
                running.append(e)
        active[:] = running


def _pool_init(*args) -> None:
    # Ctrl-C reaches the whole process group: the parent ends the pool (one line from the CLI),
    # the workers must not each print a KeyboardInterrupt traceback; a parent killed outright
    # takes them with it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    guarded_start(_W, _init_worker, *args)


def _run_group(args) -> list[dict]:
    check_started(_W, "rollout")
    seeds, max_steps, obs_wrapper = args
    if hasattr(_W["policy"], "act_batch"):
        return _lockstep(list(seeds), max_steps, obs_wrapper)
    # a policy without act_batch may keep per-episode state: one episode at a time
    return [r for s in seeds for r in _lockstep([s], max_steps, obs_wrapper)]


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
    batch: int = 1,
    video: VideoSpec | None = None,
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
    batch : episodes a worker runs side by side (one env each), querying a policy that has
        ``act_batch`` once for all of them: on a CPU the policy's denoising loop, not the
        simulator, dominates, and a batch of 8 costs ~3x one episode's call, not 8x. Policies
        without ``act_batch`` run one episode at a time whatever ``batch`` says.
    video : film the first ``video.n`` episodes (:mod:`hpga_fast.envs.video`) inside the
        workers, which then render with OpenGL (``envs.gl.render_backend``; checked before any
        episode, a missing library is a :class:`hpga_fast.cli.UserError`) and always run in
        spawned processes, even for ``workers=1``: this process may have bound no OpenGL.
        Without it nothing needs OpenGL (``MUJOCO_GL=disable``).

    Returns
    -------
    dict with ``task``, ``n_rollouts``, ``success_rate``, ``outcomes`` (list of dicts with
    ``seed``, ``success``, ``length`` and per-episode timings, ordered by seed), ``mean_length``,
    ``wall_s``, ``env_steps``, ``steps_per_s`` (env steps over wall time, all workers),
    ``policy_s`` and ``sim_s`` (summed over episodes), ``workers``; a filmed episode's
    outcome has ``video`` (its file name in ``video.out_dir``).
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
    if int(batch) <= 0:
        raise ValueError(f"batch must be positive, got {batch!r}")
    # at most ceil(n / workers) per group, so that every worker gets work
    per = max(1, min(int(batch), -(-len(seeds) // workers)))
    jobs = [(seeds[i : i + per], max_steps, obs_wrapper) for i in range(0, len(seeds), per)]
    gl_backend = NO_GL  # nothing is rendered: no OpenGL library is needed
    if video is not None and video.n > 0:
        gl_backend = render_backend()
        check_render(gl_backend)
        env_kw["has_offscreen_renderer"] = True
    else:
        video = None
    t0 = time.perf_counter()
    bar = tqdm(total=len(seeds), desc=f"eval {spec.name}", disable=not progress, leave=False)
    outcomes = []
    if workers == 1 and video is None:
        _init_worker(spec.name, policy_factory, base, env_kw, None, gl_backend)
        try:
            for j in jobs:
                outcomes += _run_group(j)
                bar.update(len(j[0]))
                bar.set_postfix(success=np.mean([o["success"] for o in outcomes]))
        finally:
            _W.clear()
    else:
        n_threads = max(1, (os.cpu_count() or 1) // workers)
        # the workers inherit this process's environment, which an earlier `import robosuite`
        # may have rewritten (envs.gl); a worker that cannot start ends this call (envs.pool)
        use_backend(gl_backend)
        with WorkerPool(workers, _pool_init, (spec.name, policy_factory, base, env_kw, n_threads,
                                              gl_backend, video), "rollout") as pool:
            for group in pool.imap_unordered(_run_group, jobs):
                outcomes += group
                bar.update(len(group))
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
        "batch": per,
        "max_steps": max_steps,
    }
    log.info("eval %s: success %.3f over %d rollouts, %.1f s, %.0f env steps/s",
             spec.name, res["success_rate"], res["n_rollouts"], wall, res["steps_per_s"])
    return res
