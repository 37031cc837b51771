"""Demonstration styles: the MimicGen SE(3) re-targeting math and segmentation, the teleop
operator, the stats CLI, the robomimic layout of stored files, and (marked sim) teleop-style and
MimicGen-style episodes succeeding on every task."""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from hpga_fast.data import mimicgen as M
from hpga_fast.data import stats as S
from hpga_fast.data.hdf5 import write_demos
from hpga_fast.envs import TASKS
from hpga_fast.envs import geometry as G

HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None
needs_sim = pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite not installed")


def _random_pose(rng):
    return M.pose_matrix(rng.uniform(-1, 1, 3), G.quat_normalize(rng.standard_normal(4)))


# ----------------------------------------------------------------------------- SE(3)
def test_transform_maps_segment_exactly_onto_new_object_pose():
    rng = np.random.default_rng(0)
    obj_src, obj_new = _random_pose(rng), _random_pose(rng)
    # A segment recorded at obj_src: fixed poses relative to the object, composed with it.
    rel = np.stack([_random_pose(rng) for _ in range(25)])
    seg_src = obj_src @ rel
    out = M.transform_segment(seg_src, obj_src, obj_new)
    assert out.dtype == np.float64 and out.shape == (25, 4, 4)
    np.testing.assert_allclose(out, obj_new @ rel, rtol=0, atol=1e-12)
    # every pose keeps its pose relative to the object, and stays a rigid transform
    np.testing.assert_allclose(M.se3_inverse(obj_new) @ out, rel, rtol=0, atol=1e-12)
    R = out[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(out[:, 3], np.broadcast_to([0, 0, 0, 1.0], (25, 4)), atol=0)
    # identity when the object did not move
    np.testing.assert_allclose(M.transform_segment(seg_src, obj_src, obj_src), seg_src,
                               atol=1e-12)
    # pose <-> matrix round trip (quaternion up to sign)
    p, q = M.matrix_pose(out)
    np.testing.assert_allclose(M.pose_matrix(p, q), out, atol=1e-12)


def test_nearest_symmetric_pose():
    def upright(x, y, yaw):
        return M.pose_matrix([x, y, 0.8], G.quat_from_yaw(yaw))

    src = upright(0.0, 0.0, 0.2)
    new = upright(0.1, -0.1, 0.2 + np.deg2rad(100.0))
    four = M.nearest_symmetric(new, src, 4)
    # the same cube pose (a 90 deg multiple about z), 10 deg from the source's yaw
    turn = M.se3_inverse(new) @ four
    k = np.arctan2(turn[1, 0], turn[0, 0]) / (np.pi / 2)
    assert abs(k - round(k)) < 1e-9 and round(k) == -1
    ang = G.quat_angle(M.matrix_pose(four)[1], M.matrix_pose(src)[1])
    np.testing.assert_allclose(ang, np.deg2rad(10.0), atol=1e-9)
    np.testing.assert_allclose(four[:3, 3], new[:3, 3], atol=0)
    # continuous symmetry: the source's rotation at the new position
    cont = M.nearest_symmetric(new, src, 0)
    np.testing.assert_allclose(cont[:3, :3], src[:3, :3], atol=1e-12)
    np.testing.assert_allclose(cont[:3, 3], new[:3, 3], atol=0)
    assert M.nearest_symmetric(new, src, 1) is new


def test_split_demo_at_gripper_events():
    T = 60
    a = np.zeros((T, 7))
    a[:, 6] = -1.0
    a[20:45, 6] = 1.0  # close at 20, open at 45
    a[:, 2] = 1.0
    a[25:, 2] = 1.0 + 0.02 * np.arange(T - 25)  # rises 2 cm per step from step 25 on
    segs = M.split_demo(a, ("cubeA", "cubeB", "cubeB"))
    # the close segment goes on until the target has moved _EVENT_MOVE (the lift)
    first_far = 25 + int(np.ceil(M._EVENT_MOVE / 0.02))
    assert [s.ref for s in segs] == ["cubeA", "cubeB", "cubeB"]
    assert segs[0].start == 0 and segs[0].end in (first_far, first_far + 1)
    assert segs[1].start == segs[0].end and segs[2].start == segs[1].end and segs[2].end == T
    assert M.segment_boundaries(a[:, 6]) == [20, 45]
    with pytest.raises(ValueError, match="2 gripper events, the task's segments need 1"):
        M.split_demo(a, ("cube", "cube"))


# ----------------------------------------------------------------------------- operator
def test_operator_reaches_goal_with_delay_overshoot():
    from hpga_fast.envs.teleop import Operator, OperatorStyle

    base = dict(speed=0.3, turn_speed=1.5, tremor=0.0, pause_prob=0.0, overshoot_prob=0.0,
                fail_prob=0.0, grip_lag=0, approach="top", order="together")
    q0 = G.quat_from_yaw(0.0)
    goal_q = G.quat_from_yaw(0.5)
    peaks = {}
    for delay, alpha in ((1, 0.3), (3, 0.5)):
        st = OperatorStyle(gain=4.0, alpha=alpha, delay=delay, **base)
        op = Operator(st, np.random.default_rng(0))
        pos, quat = np.zeros(3), q0
        op.begin(pos, quat)
        xs = []
        for _ in range(200):
            pos, quat, e_p, e_r = op.step(pos, quat, [0.2, 0, 0], goal_q, 0.3, 1.5)
            xs.append(pos[0])
        peaks[delay] = max(xs) - 0.2
        assert e_p < 1e-3 and e_r < 1e-3  # it gets there
        assert np.all(np.abs(np.diff(xs)) <= 0.3 / 20 + 1e-12)  # never faster than the limit
    assert peaks[1] < 0.003 < peaks[3]  # reaction delay and filter give overshoot


# ----------------------------------------------------------------------------- files
def _episode(T, seed, task="lift", final=True):
    rng = np.random.default_rng(seed)
    obs = {"robot0_eef_pos": np.cumsum(rng.normal(0, 0.01, (T, 3)), 0),
           "robot0_eef_quat": G.quat_normalize(rng.standard_normal((T, 4))),
           "robot0_gripper_qpos": rng.uniform(0, 0.04, (T, 2))}
    for o in TASKS[task].objects:
        obs[f"{o}_pos"] = rng.standard_normal((T, 3))
        obs[f"{o}_quat"] = G.quat_normalize(rng.standard_normal((T, 4)))
    fin = {k: rng.standard_normal(v.shape[1:]) for k, v in obs.items()} if final else {}
    q = G.quat_normalize(rng.standard_normal((T, 4)))
    actions = G.pose_to_action(rng.standard_normal((T, 3)), q, np.sign(rng.uniform(-1, 1, T)))
    return SimpleNamespace(seed=seed, actions=actions, rewards=np.zeros(T),
                           states=rng.standard_normal((T, 5)), obs=obs, final_obs=fin)


ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"seed": 0}, "task": "lift"}
ATTRS = {"action_convention": "absolute", "controller_type": "OSC_POSE", "demo_style": "teleop",
         "demo_source": "expert"}


@pytest.fixture
def lift_file(tmp_path):
    path = tmp_path / "lift.hdf5"
    eps = [_episode(T, i, final=(i != 1)) for i, T in enumerate((12, 9, 15))]
    write_demos(path, "lift", eps, ENV_ARGS, attrs=ATTRS)
    return path, eps


def test_robomimic_documented_layout(lift_file):
    """robomimic 0.3 SequenceDataset with default arguments reads: data.attrs env_args (JSON),
    each demo's attrs num_samples, actions/rewards/dones, obs/<k> and next_obs/<k> of the same
    length for every obs key; mask/<filter key> lists demo names as bytes. Ours adds the
    action convention and controller type."""
    path, eps = lift_file
    with h5py.File(path) as f:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        assert data.attrs["total"] == sum(len(e.actions) for e in eps)
        assert data.attrs["action_convention"] == "absolute"
        assert data.attrs["controller_type"] == "OSC_POSE"
        assert sorted(data.keys()) == ["demo_0", "demo_1", "demo_2"]  # only demo groups
        for i, ep in enumerate(eps):
            g = data[f"demo_{i}"]
            T = int(g.attrs["num_samples"])
            assert T == len(ep.actions)
            for k in ("actions", "rewards", "dones"):
                assert g[k].shape[0] == T
            assert sorted(g["obs"].keys()) == sorted(g["next_obs"].keys())
            for k in g["obs"]:
                o, n = g["obs"][k][()], g["next_obs"][k][()]
                assert o.shape == n.shape and o.shape[0] == T
                np.testing.assert_array_equal(n[:-1], o[1:])
            raw_last = ep.final_obs.get("robot0_eef_pos")
            last = g["next_obs/robot0_eef_pos"][-1]
            expect = raw_last if raw_last is not None else ep.obs["robot0_eef_pos"][-1]
            # observations are stored float32 (what the trainer reads)
            np.testing.assert_array_equal(last, np.float32(expect))
            np.testing.assert_array_equal(
                g["next_obs/obj_cube_pos"][-1],
                np.float32(ep.final_obs.get("cube_pos", ep.obs["cube_pos"][-1])))
            assert g["obs/robot0_eef_pos"].dtype == np.float32
            assert g["obs/robot0_eef_pos"].compression == "gzip"
            assert g["states"].dtype == g["actions"].dtype == np.float64  # replay needs them
            assert g["next_obs/robot0_eef_pos"].is_virtual  # no second copy of obs
        for key in ("train", "valid"):
            names = [n.decode() for n in f[f"mask/{key}"][()]]
            assert set(names) <= {"demo_0", "demo_1", "demo_2"}


def test_robomimic_sequence_dataset_loads(lift_file):
    # robomimic 0.3.0 is installed without its dependencies (the README's test command): its
    # dataset module needs only h5py, numpy and torch
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    path, eps = lift_file
    keys = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "obj_cube_pos"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys}})
    dkeys = ("actions", "rewards", "dones")
    plain = SequenceDataset(str(path), obs_keys=keys, dataset_keys=dkeys)  # every default
    assert len(plain) == sum(len(e.actions) for e in eps)
    np.testing.assert_allclose(plain[1]["next_obs"]["robot0_eef_pos"][0],
                               eps[0].obs["robot0_eef_pos"][2])
    ds = SequenceDataset(str(path), obs_keys=keys, dataset_keys=dkeys, seq_length=4)
    assert len(ds) == sum(len(e.actions) for e in eps)
    item = ds[0]
    assert item["actions"].shape == (4, 7)
    np.testing.assert_allclose(item["obs"]["robot0_eef_pos"][0], eps[0].obs["robot0_eef_pos"][0])
    np.testing.assert_allclose(item["next_obs"]["robot0_eef_pos"][0],
                               eps[0].obs["robot0_eef_pos"][1])


def test_stats_of_known_paths_and_cli(lift_file, tmp_path, capsys, caplog):
    # a straight constant-speed path: ratio 1, no jerk, never still
    line = np.linspace([0, 0, 0], [0.3, 0, 0], 31)
    m = S.demo_motion(line)
    assert m["still"] == 0 and m["steps"] == 30
    np.testing.assert_allclose(m["path_ratio"], 1.0, atol=1e-12)
    np.testing.assert_allclose(m["jerk_sum"], 0.0, atol=1e-9)
    # out and back: twice the distance; holding still: every step still
    back = np.concatenate([line, line[::-1][1:], np.tile(line[:1], (10, 1))])
    assert S.demo_motion(back)["still"] == 10
    path, eps = lift_file
    out = tmp_path / "stats" / "s.json"
    assert S.main([str(path), "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| file | task | made by |") and "teleop/expert" in table
    (row,) = json.loads(out.read_text())
    lengths = [len(e.actions) for e in eps]
    np.testing.assert_allclose(row["length_mean"], np.mean(lengths))
    np.testing.assert_allclose(row["length_std"], np.std(lengths))
    assert row["demos"] == 3 and 0 <= row["still_frac"] <= 1 and row["strategies"] >= 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5", "stats"]
    assert S.main([str(tmp_path / "missing.hdf5")]) == 2
    assert "demo file" in caplog.text and "missing.hdf5' does not exist" in caplog.text


def test_stats_plot(lift_file, tmp_path):
    pytest.importorskip("matplotlib")
    path, _ = lift_file
    png = S.plot_file(path, tmp_path / "plots")
    assert png.name == "lift.png" and png.read_bytes()[:4] == b"\x89PNG"


def test_default_recipe_follows_the_paper():
    from hpga_fast.data.generate import default_recipe

    got = {t: default_recipe(t) for t in ("lift", "can", "stack", "square")}
    assert {t: (r.episodes, r.style, r.source) for t, r in got.items()} == {
        "lift": (200, "teleop", "expert"), "can": (200, "teleop", "expert"),
        "stack": (200, "teleop", "mimicgen"), "square": (200, "teleop", "mimicgen")}
    assert all(r.source_count == 10 for r in got.values())
    if "mug" in TASKS:
        r = default_recipe("mug")
        assert (r.episodes, r.style, r.source) == (300, "teleop", "mimicgen")


def test_generate_cli_rejects_bad_source_flags(tmp_path, caplog):
    from hpga_fast.data.generate import main

    for argv, msg in (
        (["--source=expert", f"--source-demos={tmp_path / 'x.hdf5'}"], "needs --source=mimicgen"),
        ([f"--source-demos={tmp_path / 'x.hdf5'}"], "x.hdf5: no such file"),
        (["--source-count=0"], "invalid value 0 for --source-count: expected >= 1"),
    ):
        caplog.clear()
        assert main(["--task=lift", f"--out={tmp_path / 'o.hdf5'}", *argv]) == 2
        errs = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errs) == 1 and msg in errs[0] and "\n" not in errs[0]
    caplog.clear()  # the choice check, as one logged line too
    assert main(["--task=lift", f"--out={tmp_path / 'o.hdf5'}", "--style=human"]) == 2
    errs = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errs) == 1 and "invalid value 'human' for --style" in errs[0]
    assert not (tmp_path / "o.hdf5").exists()


# ----------------------------------------------------------------------------- simulation
SIM_TASKS = ["lift", "can", "stack", "square"] + (["mug"] if "mug" in TASKS else [])
# First seed tried for the teleop-style source episode.
TELEOP_SEED = {"lift": 0, "can": 0, "stack": 0, "square": 1, "mug": 1}


@pytest.mark.sim
@needs_sim
@pytest.mark.parametrize("task", SIM_TASKS)
def test_teleop_and_mimicgen_episodes_succeed(envs, task):
    from hpga_fast.envs.experts import run_expert_episode
    from hpga_fast.envs.teleop import expert_class

    env = envs(task)
    # The first teleop success without a retried grasp (a retry adds gripper events) is the
    # source demo; failures are discarded, as the generator does.
    src = None
    for seed in range(TELEOP_SEED[task], TELEOP_SEED[task] + 4):
        ep = run_expert_episode(env, task, seed, expert_cls=expert_class(task, "teleop"))
        n_events = len(M.segment_boundaries(ep.actions[:, 6]))
        if ep.success and n_events == len(M.SUBTASK_REFS[task]) - 1:
            src = M.source_from_episode(task, ep)
            break
    assert src is not None, f"{task}: no clean teleop success in 4 seeds"
    assert [s.ref for s in src.segments] == list(M.SUBTASK_REFS[task])
    # re-target that one source demo to another scene
    cls = functools.partial(M.MimicGenExpert, sources=[src])
    new_seed = TELEOP_SEED[task] + 100
    gen = run_expert_episode(env, task, new_seed, expert_cls=cls)
    assert gen.success, f"{task}: MimicGen-style episode failed"
    obj = TASKS[task].objects[0]
    # a different scene: the first object starts elsewhere
    assert np.linalg.norm(gen.obs[f"{obj}_pos"][0] - ep.obs[f"{obj}_pos"][0]) > 1e-3 or \
        G.quat_angle(gen.obs[f"{obj}_quat"][0], ep.obs[f"{obj}_quat"][0]) > 1e-3


@pytest.mark.sim
@needs_sim
def test_generate_teleop_file_and_mimicgen_from_it(tmp_path):
    from hpga_fast.data.generate import generate, replay_check
    from hpga_fast.data.hdf5 import read_demos

    src = tmp_path / "src.hdf5"
    res = generate("lift", episodes=3, seed=0, out=src, workers=1, progress=False)
    assert res["style"] == "teleop" and res["source"] == "expert" and res["episodes"] == 3
    with h5py.File(src) as f:
        assert f["data"].attrs["demo_style"] == "teleop"
        assert f["data"].attrs["action_convention"] == "absolute"
        assert "next_obs" in f["data/demo_0"]
    out = tmp_path / "mg.hdf5"
    res = generate("lift", episodes=1, seed=7, out=out, workers=1, progress=False,
                   source="mimicgen", source_demos=src)
    assert res["source"] == "mimicgen"
    with h5py.File(out) as f:
        assert f["data"].attrs["source_demos"] == str(src)
    assert [d.attrs["seed"] for d in read_demos(out)][0] >= 7
    assert all(replay_check(out).values())
