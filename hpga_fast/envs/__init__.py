"""Tasks (robosuite Lift, Can, Stack, Square and the Mug-in-drawer task), observation
extraction, scripted experts, the pose-noise wrapper and the rollout runner.

robosuite is imported only when an environment is built, so ``import hpga_fast.envs`` works
without it. Submodules: ``registry`` (tasks), ``geometry`` (quaternions, action <-> pose),
``experts`` (scripted), ``teleop`` (teleoperator-style), ``rollout``, ``noise``; ``mug``
registers the Mug task.
"""

from hpga_fast.envs.registry import (
    TASKS,
    TaskSpec,
    env_kwargs,
    extract_obs,
    get_task,
    make_env,
    register_task,
    reset_env,
    task_success,
)

__all__ = [
    "TASKS",
    "TaskSpec",
    "env_kwargs",
    "extract_obs",
    "get_task",
    "make_env",
    "register_task",
    "reset_env",
    "task_success",
]
