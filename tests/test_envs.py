"""Tests of hpga_fast.envs: geometry, pose noise, registry, and (marked sim) the robosuite
tasks, experts and rollout runner."""

from __future__ import annotations

import functools
import importlib.util
import json

import numpy as np
import pytest

from hpga_fast.envs import TASKS, TaskSpec, extract_obs, get_task
from hpga_fast.envs import geometry as G
from hpga_fast.envs.noise import PoseNoise, PoseNoiseConfig

HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None
BUILTIN = ("lift", "can", "stack", "square")
needs_sim = pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite not installed")


# ----------------------------------------------------------------------------- geometry
def _random_quats(rng, n):
    return G.quat_normalize(rng.standard_normal((n, 4)))


def test_axisangle_quat_roundtrip():
    rng = np.random.default_rng(0)
    axis = rng.standard_normal((500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, np.pi, (500, 1))
    angle[:5] = 0.0
    angle[5:10] = 1e-10
    angle[10:15] = np.pi - 1e-9
    rv = axis * angle
    q = G.axisangle_to_quat(rv)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 3] >= -1e-12)
    np.testing.assert_allclose(G.quat_to_axisangle(q), rv, atol=1e-8)


def test_quat_to_axisangle_angle_range_and_sign_invariance():
    q = _random_quats(np.random.default_rng(1), 300)
    rv = G.quat_to_axisangle(q)
    ang = np.linalg.norm(rv, axis=1)
    assert np.all(ang >= 0) and np.all(ang <= np.pi + 1e-12)
    np.testing.assert_allclose(G.quat_to_axisangle(-q), rv, atol=1e-10)
    # back to the same rotation (up to sign)
    assert np.all(G.quat_angle(G.axisangle_to_quat(rv), q) < 1e-6)


def test_quat_mat_and_rotate_agree():
    rng = np.random.default_rng(2)
    q = _random_quats(rng, 50)
    v = rng.standard_normal((50, 3))
    np.testing.assert_allclose(G.quat_rotate(q, v), np.einsum("nij,nj->ni", G.quat_to_mat(q), v),
                               atol=1e-12)
    # composition: rotating by a*b equals rotating by b then a
    a, b = q[:25], q[25:]
    np.testing.assert_allclose(G.quat_rotate(G.quat_multiply(a, b), v[:25]),
                               G.quat_rotate(a, G.quat_rotate(b, v[:25])), atol=1e-12)


def test_canonical_quat_hemisphere_and_ties():
    q = _random_quats(np.random.default_rng(3), 200)
    for ref in (G.EEF_QUAT_REF, G.OBJ_QUAT_REF):
        c = G.canonical_quat(q, ref)
        assert np.all(c @ ref >= 0)
        np.testing.assert_allclose(np.abs(c), np.abs(q))
        np.testing.assert_allclose(G.canonical_quat(-q, ref), c)  # sign-invariant
    # ties: q . ref == 0 -> first non-zero component positive, for q and -q alike
    tie = np.array([[0.0, -0.6, 0.8, 0.0], [0.0, 0.0, 0.0, -1.0]])
    c = G.canonical_quat(tie, G.EEF_QUAT_REF)
    np.testing.assert_allclose(c, [[0.0, 0.6, -0.8, 0.0], [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(G.canonical_quat(-tie, G.EEF_QUAT_REF), c)


def test_action_pose_roundtrip():
    rng = np.random.default_rng(4)
    q = G.canonical_quat(_random_quats(rng, 64))
    pos = rng.uniform(-1, 1, (64, 3))
    grip = rng.uniform(-1, 1, (64, 1))
    a = G.pose_to_action(pos, q, grip)
    assert a.shape == (64, 7)
    assert np.all(np.linalg.norm(a[:, 3:6], axis=1) <= np.pi + 1e-12)
    p2, q2, g2 = G.action_to_pose(a)
    np.testing.assert_allclose(p2, pos)
    np.testing.assert_allclose(g2, grip)
    np.testing.assert_allclose(q2, q, atol=1e-9)
    p1, q1, g1 = G.action_to_pose(a[0])
    assert p1.shape == (1, 3) and q1.shape == (1, 4) and g1.shape == (1, 1)
    with pytest.raises(ValueError, match="7 components"):
        G.action_to_pose(np.zeros((3, 6)))


def test_slerp_endpoints():
    q = _random_quats(np.random.default_rng(5), 2)
    assert G.quat_angle(G.quat_slerp(q[0], q[1], 0.0), q[0]) < 1e-6
    assert G.quat_angle(G.quat_slerp(q[0], q[1], 1.0), q[1]) < 1e-6
    mid = G.quat_slerp(q[0], q[1], 0.5)
    np.testing.assert_allclose(G.quat_angle(mid, q[0]), G.quat_angle(mid, q[1]), atol=1e-6)


# ----------------------------------------------------------------------------- pose noise
def _obs(n=2, T=None):
    rng = np.random.default_rng(6)
    return {
        "eef_pos": np.zeros(3), "eef_quat": np.array([1.0, 0, 0, 0]), "gripper": np.zeros(2),
        "obj_pos": rng.uniform(-0.2, 0.2, (n, 3)),
        "obj_quat": G.canonical_quat(_random_quats(rng, n), G.OBJ_QUAT_REF),
        "scalars": np.zeros(0),
    }


def test_pose_noise_config_validation():
    with pytest.raises(ValueError, match="pos_std.*-0.1"):
        PoseNoiseConfig(pos_std=-0.1)
    with pytest.raises(ValueError, match="drift_rho.*1.5"):
        PoseNoiseConfig(drift_rho=1.5)
    with pytest.raises(ValueError, match="outlier_prob.*2"):
        PoseNoiseConfig(outlier_prob=2)
    with pytest.raises(ValueError, match="rot_std_deg.*'a'"):
        PoseNoiseConfig(rot_std_deg="a")
    with pytest.raises(ValueError, match="unknown PoseNoiseConfig keys"):
        PoseNoiseConfig.from_dict({"pos_sd": 1.0})
    cfg = PoseNoiseConfig.from_dict({"pos_std": 0.01})
    assert PoseNoiseConfig.from_dict(cfg.to_dict()) == cfg


def test_pose_noise_seeded_and_touches_only_objects():
    obs = _obs()
    a, b, c = PoseNoise(seed=1), PoseNoise(seed=1), PoseNoise(seed=2)
    ra = [a(obs) for _ in range(5)]
    rb = [b(obs) for _ in range(5)]
    rc = c(obs)
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x["obj_pos"], y["obj_pos"])
        np.testing.assert_array_equal(x["obj_quat"], y["obj_quat"])
    assert not np.allclose(ra[0]["obj_pos"], rc["obj_pos"])
    np.testing.assert_array_equal(ra[0]["eef_pos"], obs["eef_pos"])
    np.testing.assert_allclose(np.linalg.norm(ra[0]["obj_quat"], axis=-1), 1.0)
    a.reset()
    np.testing.assert_array_equal(a(obs)["obj_pos"], ra[0]["obj_pos"])


def test_pose_noise_zero_is_identity_and_drift_is_correlated():
    zero = PoseNoiseConfig(0, 0, 0, 0, 0.9, 0, 0, 0)
    obs = _obs()
    out = PoseNoise(zero, 0)(obs)
    np.testing.assert_allclose(out["obj_pos"], obs["obj_pos"])
    assert np.all(G.quat_angle(out["obj_quat"], obs["obj_quat"]) < 1e-7)
    drift = PoseNoiseConfig(pos_std=0, rot_std_deg=0, drift_pos_std=0.01, drift_rho=0.95,
                            outlier_prob=0)
    pn = PoseNoise(drift, 3)
    err = np.array([pn(obs)["obj_pos"][0, 0] - obs["obj_pos"][0, 0] for _ in range(3000)])
    lag1 = np.corrcoef(err[:-1], err[1:])[0, 1]
    assert 0.9 < lag1 < 0.99
    assert 0.006 < err.std() < 0.014
    outl = PoseNoise(PoseNoiseConfig(0, 0, 0, 0, 0.5, 1.0, 0.05, 30.0), 0)(obs)
    assert np.all(np.linalg.norm(outl["obj_pos"] - obs["obj_pos"], axis=-1) > 1e-4)


# ----------------------------------------------------------------------------- registry
def test_registry_specs():
    expect = {"lift": ("Lift", 300, ("cube",)), "can": ("PickPlaceCan", 400, ("Can",)),
              "stack": ("Stack", 400, ("cubeA", "cubeB")),
              "square": ("NutAssemblySquare", 400, ("SquareNut",))}
    for name, (env_name, steps, objs) in expect.items():
        s = TASKS[name]
        assert (s.env_name, s.max_steps, s.objects, s.default_demos, s.extra_scalars) == (
            env_name, steps, objs, 200, ())
    if "mug" in TASKS:
        assert TASKS["mug"].max_steps == 500 and TASKS["mug"].default_demos == 300
    with pytest.raises(ValueError, match="unknown task 'nope'.*lift"):
        get_task("nope")
    with pytest.raises(ValueError, match="max_steps"):
        TaskSpec("x", "X", 0, ())


def test_extract_obs_synthetic_and_stacked():
    rng = np.random.default_rng(7)
    raw = {"robot0_eef_pos": rng.standard_normal(3),
           "robot0_eef_quat": np.array([-0.99, 0.1, 0.0, 0.0]),
           "robot0_gripper_qpos": np.array([0.02, -0.02]),
           "cubeA_pos": np.ones(3), "cubeA_quat": np.array([0, 0, 0.3, -0.95]),
           "cubeB_pos": 2 * np.ones(3), "cubeB_quat": np.array([0, 0, 0, 1.0])}
    o = extract_obs("stack", raw)
    assert o["obj_pos"].shape == (2, 3) and o["obj_quat"].shape == (2, 4)
    assert o["scalars"].shape == (0,)
    assert o["eef_quat"][0] > 0 and np.all(o["obj_quat"][:, 3] >= 0)
    stacked = {k: np.stack([v, v, v]) for k, v in raw.items()}
    os_ = extract_obs("stack", stacked)
    assert os_["obj_pos"].shape == (3, 2, 3) and os_["scalars"].shape == (3, 0)
    with pytest.raises(KeyError, match="cubeB_pos"):
        extract_obs("stack", {k: v for k, v in raw.items() if k != "cubeB_pos"})


# ----------------------------------------------------------------------------- simulation
SIM_TASKS = [t for t in BUILTIN] + (["mug"] if "mug" in TASKS else [])


@pytest.mark.sim
@needs_sim
@pytest.mark.parametrize("task", SIM_TASKS)
def test_task_builds_and_observes(envs, task):
    from hpga_fast.envs import reset_env, task_success

    spec = TASKS[task]
    env = envs(task)
    raw = reset_env(env, 123)
    o = extract_obs(task, raw)
    n, m = len(spec.objects), len(spec.extra_scalars)
    assert o["eef_pos"].shape == (3,) and o["eef_quat"].shape == (4,)
    assert o["gripper"].shape == (2,)
    assert o["obj_pos"].shape == (n, 3) and o["obj_quat"].shape == (n, 4)
    assert o["scalars"].shape[0] >= m
    assert not task_success(env)
    # The same seed gives the same episode start, whatever ran before.
    reset_env(env, 5)
    o2 = extract_obs(task, reset_env(env, 123))
    np.testing.assert_array_equal(o["obj_pos"], o2["obj_pos"])


@pytest.mark.sim
@needs_sim
def test_absolute_osc_holds_and_reaches_targets(envs):
    from hpga_fast.envs import reset_env

    env = envs("lift")
    raw = reset_env(env, 0)
    q_site = raw["robot0_eef_quat_site"]
    hold = G.pose_to_action(raw["robot0_eef_pos"], q_site, -1.0)[0]
    for _ in range(20):
        raw, *_ = env.step(hold)
    assert np.linalg.norm(raw["robot0_eef_pos"] - hold[:3]) < 2e-3
    assert G.quat_angle(raw["robot0_eef_quat_site"], q_site) < np.deg2rad(1)
    target = hold.copy()
    target[:3] += [0.08, -0.05, -0.1]
    for _ in range(50):
        raw, *_ = env.step(target)
    assert np.linalg.norm(raw["robot0_eef_pos"] - target[:3]) < 5e-3


@pytest.mark.sim
@needs_sim
@pytest.mark.parametrize("task", BUILTIN)
def test_expert_succeeds_on_fixed_seeds(envs, task):
    from hpga_fast.envs.experts import run_expert_episode

    env = envs(task)
    for seed in (0, 1):
        ep = run_expert_episode(env, task, seed, record=False)
        assert ep.success, f"{task} expert failed on seed {seed}"
        assert ep.length <= TASKS[task].max_steps


class HoldPolicy:
    """Holds the first observed pose (picklable: a module-level class)."""

    def __init__(self, chunk=4):
        self.chunk = chunk

    def reset(self):
        self.a = None

    def act(self, history):
        o = history[-1]
        if self.a is None:
            q = G.quat_multiply(o["eef_quat"], np.array([0, 0, -np.sqrt(0.5), np.sqrt(0.5)]))
            self.a = G.pose_to_action(o["eef_pos"], q, -1.0)[0]
        return np.repeat(self.a[None], self.chunk, axis=0)


class HoldFirstPolicy:
    """Stateless: holds the episode's first pose; answers batched calls (records their sizes)."""

    batch_sizes: list[int] = []

    def act(self, history):
        o = history[0]
        q = G.quat_multiply(o["eef_quat"], np.array([0, 0, -np.sqrt(0.5), np.sqrt(0.5)]))
        # a small per-episode drift, so that episodes that get each other's chunks would differ
        pos = o["eef_pos"] + 0.01 * len(history) / 10
        return np.repeat(G.pose_to_action(pos, q, -1.0)[0][None], 3, axis=0)

    def act_batch(self, histories):
        HoldFirstPolicy.batch_sizes.append(len(histories))
        return [self.act(h) for h in histories]


_LAST_EEF: dict[int, np.ndarray] = {}


def _record_eef(seed):
    def wrap(obs):
        _LAST_EEF[seed] = np.array(obs["eef_pos"])
        return obs

    return wrap


@pytest.mark.sim
@needs_sim
def test_rollout_batch_matches_one_at_a_time():
    from hpga_fast.envs.rollout import evaluate

    kw = dict(n_rollouts=5, seed0=2, workers=1, max_steps=8, progress=False,
              obs_wrapper=_record_eef)
    HoldFirstPolicy.batch_sizes = []
    one = evaluate("lift", HoldFirstPolicy, batch=1, **kw)
    eef_one = dict(_LAST_EEF)
    assert HoldFirstPolicy.batch_sizes == []  # batch 1: act() only
    many = evaluate("lift", HoldFirstPolicy, batch=3, **kw)
    # every episode ends in the same state as when run alone (its own env, its own chunks)
    assert sorted(eef_one) == sorted(_LAST_EEF) and len(eef_one) == 5
    for seed, p in eef_one.items():
        np.testing.assert_allclose(_LAST_EEF[seed], p, rtol=0, atol=1e-9)
    # and the episodes differ from each other, so a mix-up would show
    assert len({tuple(np.round(p, 6)) for p in eef_one.values()}) == 5
    # groups of 3 and 2 episodes, each queried at steps 0, 3, 6 (chunks of 3, 8 steps)
    assert HoldFirstPolicy.batch_sizes == [3, 3, 3, 2, 2, 2]
    assert many["batch"] == 3 and one["batch"] == 1
    for a, b in zip(one["outcomes"], many["outcomes"]):
        assert (a["seed"], a["length"], a["success"], a["policy_calls"]) == (
            b["seed"], b["length"], b["success"], b["policy_calls"]
        )
    with pytest.raises(ValueError, match="batch must be positive, got 0"):
        evaluate("lift", HoldFirstPolicy, batch=0, **kw)


@pytest.mark.sim
@needs_sim
def test_rollout_evaluate_in_process_and_workers():
    from hpga_fast.envs.rollout import EVAL_SEED_OFFSET, evaluate

    r1 = evaluate("lift", functools.partial(HoldPolicy, 3), n_rollouts=2, seed0=4, workers=1,
                  max_steps=10, obs_wrapper=PoseNoiseConfig(), progress=False)
    assert r1["success_rate"] == 0.0
    assert [o["seed"] for o in r1["outcomes"]] == [EVAL_SEED_OFFSET + 4, EVAL_SEED_OFFSET + 5]
    assert all(o["length"] == 10 and o["policy_calls"] == 4 for o in r1["outcomes"])
    assert r1["env_steps"] == 20 and r1["steps_per_s"] > 0
    r2 = evaluate("lift", HoldPolicy, n_rollouts=2, seed0=4, workers=2, max_steps=6,
                  progress=False)
    assert [o["seed"] for o in r2["outcomes"]] == [o["seed"] for o in r1["outcomes"]]
    assert r2["workers"] == 2 and r2["env_steps"] == 12


@pytest.mark.parametrize(
    "device, workers, batch, expect",
    [("cpu", 4, None, 8), ("cuda", 4, None, 13), ("cuda", 10, None, 8), ("cuda", 4, 3, 3)],
)
def test_gpu_rollouts_run_a_workers_whole_share_at_once(tmp_path, monkeypatch, device, workers,
                                                        batch, expect):  # fmt: skip
    """50 rollouts: on the GPU each worker's ceil(50 / workers) episodes form one batch (at least
    eval.batch = 8); the CPU keeps eval.batch, and an explicit batch is used as given."""
    import hpga_fast.envs.rollout as rollout
    from hpga_fast.config import load_config
    from hpga_fast.eval import run_rollouts

    seen = {}

    def fake_evaluate(task, factory, **kw):
        seen.update(kw)
        return {"success_rate": 0.0, "outcomes": [], "wall_s": 0.0}

    monkeypatch.setattr(rollout, "evaluate", fake_evaluate)
    (tmp_path / "config.json").write_text(json.dumps({"epoch": 1}))
    cfg = load_config(["--preset=tiny"])
    run_rollouts(tmp_path, cfg, rollouts=50, workers=workers, batch=batch, device=device)
    assert seen["batch"] == expect and seen["workers"] == workers
