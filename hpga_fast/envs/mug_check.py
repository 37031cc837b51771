"""Run the Mug-in-drawer expert in its environment: success rate and environment steps/s.

CLI::

    python -m hpga_fast.envs.mug_check --episodes=100 [--seed=0]

Apart from :mod:`hpga_fast.envs.mug` (the environment, which registers the expert) and
:mod:`hpga_fast.envs.mug_expert` (the expert), so neither of the two imports the other back.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from hpga_fast.envs.mug import make_env
from hpga_fast.envs.mug_expert import MugExpert

logger = logging.getLogger(__name__)


def run_episodes(n: int, seed: int = 0, max_steps: int = 500) -> dict[str, float]:
    """Run the expert on ``n`` seeded episodes.

    Parameters
    ----------
    n : int
        Number of episodes; episode ``i`` uses env seed ``seed + i`` and expert generator
        ``default_rng([seed, i])``.
    seed : int
        Base seed.
    max_steps : int
        Episode cap (the task's horizon).

    Returns
    -------
    dict
        ``success_rate``, ``steps_per_s`` (env steps per wall-clock second, expert included),
        ``mean_steps`` (steps to first success, successful episodes), ``episodes``.
    """
    env = make_env(seed=seed)
    expert = MugExpert()
    successes, steps_total, t_total, succ_steps = 0, 0, 0.0, []
    for i in range(n):
        # Re-seed the env's generator per episode so that episode i is reproducible alone.
        env.rng = np.random.default_rng(seed + i)
        obs = env.reset()
        expert.reset(env, np.random.default_rng([seed, i]))
        t0 = time.perf_counter()
        ok, steps = False, 0
        while steps < max_steps and not ok:
            obs, _, _, _ = env.step(expert.act(obs, env))
            steps += 1
            ok = env._check_success()
        t_total += time.perf_counter() - t0
        steps_total += steps
        successes += ok
        if ok:
            succ_steps.append(steps)
        else:
            logger.info(
                "episode %d failed in phase %s (drawer %.3f, mug %s)",
                i,
                expert.phase,
                env.drawer_qpos(),
                np.round(obs["mug_pos"], 3),
            )
    rate = successes / max(n, 1)
    sps = steps_total / max(t_total, 1e-9)
    return {
        "success_rate": rate,
        "steps_per_s": sps,
        "mean_steps": float(np.mean(succ_steps)) if succ_steps else float("nan"),
        "episodes": float(n),
    }


def main(argv: list[str] | None = None) -> None:
    """CLI: run the expert and log its success rate and env steps/s."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    res = run_episodes(args.episodes, seed=args.seed)
    logger.info(
        "mug expert: success %.3f over %d episodes, %.1f env steps/s, %.0f steps per success",
        res["success_rate"],
        args.episodes,
        res["steps_per_s"],
        res["mean_steps"],
    )


if __name__ == "__main__":
    main()
