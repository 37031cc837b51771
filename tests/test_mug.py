"""Mug-in-drawer task: env construction, seeded resets, observation layout, expert success."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytestmark = pytest.mark.sim

os.environ.setdefault("NUMBA_CACHE_DIR", "/tmp/numba-cache")
import robosuite  # noqa: E402, F401  (the sim extra; CI installs it)

from hpga_fast.envs import mug  # noqa: E402
from hpga_fast.envs.mug_expert import MugExpert  # noqa: E402

# Two fixed seeds the expert must solve (each takes ~200 steps, ~2 s).
EXPERT_SEEDS = (3, 11)


@pytest.fixture(scope="module")
def env():
    e = mug.make_env(seed=0)
    yield e
    e.close()


def _reset(env, seed):
    env.rng = np.random.default_rng(seed)
    return env.reset()


def test_builds_and_observation_layout(env):
    obs = _reset(env, 0)
    for key, shape in mug.OBS_SHAPES.items():
        assert key in obs, key
        assert np.shape(obs[key]) == shape, (key, np.shape(obs[key]))
    for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"):
        assert key in obs
    assert np.isclose(np.linalg.norm(obs["mug_quat"]), 1.0)
    assert np.isclose(np.linalg.norm(obs["drawer_quat"]), 1.0)
    # Drawer starts fully open, mug upright on the table.
    assert obs["drawer_qpos"][0] == pytest.approx(mug.DRAWER_TRAVEL, abs=1e-6)
    assert obs["mug_pos"][2] == pytest.approx(0.8 + mug.MUG_HALF_HEIGHT, abs=2e-3)
    assert env.action_dim == 7


def test_success_false_at_reset(env):
    for seed in range(3):
        _reset(env, seed)
        assert not env._check_success()
        assert env.reward() == 0.0


def test_reset_is_deterministic_for_a_seed(env):
    a = _reset(env, 5)
    _reset(env, 6)
    b = _reset(env, 5)
    for key in ("mug_pos", "mug_quat", "drawer_qpos", "robot0_joint_pos"):
        np.testing.assert_array_equal(a[key], b[key])
    c = _reset(env, 6)
    assert not np.allclose(a["mug_pos"], c["mug_pos"])
    # A fresh env with the same construction seed gives the same first layout.
    e2 = mug.make_env(seed=0)
    try:
        e1 = mug.make_env(seed=0)
        try:
            np.testing.assert_array_equal(e1.reset()["mug_pos"], e2.reset()["mug_pos"])
        finally:
            e1.close()
    finally:
        e2.close()


def test_success_predicate_on_a_constructed_state(env):
    """Mug set on the drawer bottom and the drawer closed: success; drawer open: not."""
    _reset(env, 0)
    sim = env.sim
    sim.data.qpos[env.slide_qpos_addr] = 0.0
    sim.forward()
    site = np.array(sim.data.site_xpos[env.inner_site_id])
    pose = np.concatenate([site + [0.0, 0.0, mug.MUG_HALF_HEIGHT + 0.001], [1.0, 0, 0, 0]])
    sim.data.set_joint_qpos(env.mug.joints[0], pose)
    sim.data.qvel[:] = 0.0
    sim.forward()
    for _ in range(20):
        sim.step()
    assert env.mug_in_drawer()
    assert env._check_success()
    sim.data.qpos[env.slide_qpos_addr] = 0.05
    sim.forward()
    assert not env._check_success()


@pytest.mark.parametrize("seed", EXPERT_SEEDS)
def test_expert_succeeds(env, seed):
    obs = _reset(env, seed)
    expert = MugExpert()
    expert.reset(env, np.random.default_rng([0, seed]))
    prev = None
    for _ in range(500):
        action = expert.act(obs, env)
        assert action.shape == (7,)
        if prev is not None:
            # Smooth commands: the target moves under 4 cm per step (0.8 m/s peak, min-jerk).
            assert np.linalg.norm(action[:3] - prev[:3]) < 0.04
        prev = action
        obs, _, _, _ = env.step(action)
        if env._check_success():
            break
    assert env._check_success(), f"expert failed on seed {seed} in phase {expert.phase}"


def test_registry_hookup():
    from hpga_fast.envs import registry

    spec = registry.get_task("mug")
    assert spec.env_name == "MugDrawer" and spec.max_steps == 500
    assert spec.objects == ("mug", "drawer") and spec.extra_scalars == ("drawer_qpos",)
    assert registry.registered_expert("mug") is not None
