"""Random demonstrations of the stored layout (no simulator), shared by the data tests."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from hpga_fast.envs import TASKS
from hpga_fast.envs import geometry as G


def fake_episode(T: int, seed: int, task: str = "stack", object_vector: bool = False,
                 obj_range: float | None = None) -> SimpleNamespace:
    """An episode of ``T`` steps as the experts return it: robot and object observations, unit
    quaternions, absolute OSC_POSE actions, random states.

    ``object_vector`` adds robomimic's flat ``object`` observation (as the experts store it);
    ``obj_range`` draws object positions uniformly in ``[-obj_range, obj_range]`` instead of
    from a unit normal.
    """
    from hpga_fast.envs.registry import ROBOMIMIC_OBJECT_LAYOUT

    rng = np.random.default_rng(seed)
    obs = {
        "robot0_eef_pos": rng.standard_normal((T, 3)),
        "robot0_eef_quat": G.quat_normalize(rng.standard_normal((T, 4))),
        "robot0_gripper_qpos": rng.standard_normal((T, 2)),
    }
    for o in TASKS[task].objects:
        pos = rng.standard_normal((T, 3)) if obj_range is None else rng.uniform(
            -obj_range, obj_range, (T, 3))
        obs[f"{o}_pos"] = pos
        obs[f"{o}_quat"] = G.quat_normalize(rng.standard_normal((T, 4)))
    layout = ROBOMIMIC_OBJECT_LAYOUT.get(task)
    if object_vector and layout is not None:
        cols = [obs[k] if k in obs else rng.standard_normal((T, n)) for k, n in layout]
        obs["object"] = np.concatenate(cols, axis=-1)
    q = G.quat_normalize(rng.standard_normal((T, 4)))
    actions = G.pose_to_action(rng.standard_normal((T, 3)), q, rng.uniform(-1, 1, (T, 1)))
    return SimpleNamespace(seed=seed, actions=actions, rewards=np.zeros(T),
                           states=rng.standard_normal((T, 5)), obs=obs)
