"""Delta -> absolute conversion (hpga_fast.data.convert) on a file in robomimic's published
layout that our own envs wrote with robosuite's delta controller: states, model XML per demo,
delta actions, only robomimic's flat obs/object for the cube."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from hpga_fast.data.convert import STEP_POS_TOL, STEP_ROT_TOL, main

pytest.importorskip("robosuite")
pytestmark = pytest.mark.sim

# what robosuite <= 1.4 wrote into env_args: a flat OSC_POSE dict with control_delta
OLD_CONTROLLER = {"type": "OSC_POSE", "input_max": 1, "input_min": -1,
                  "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
                  "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5], "kp": 150,
                  "damping_ratio": 1, "impedance_mode": "fixed", "control_delta": True,
                  "uncouple_pos_ori": True, "interpolation": None, "ramp_ratio": 0.2}
# replayed absolute actions follow the recorded eef path within this (open loop, from state 0)
REPLAY_POS_TOL = 0.01  # m
REPLAY_ROT_TOL = 0.05  # rad


def _delta_demo(env, seed: int, max_steps: int = 120):
    """One Lift episode of our scripted expert, executed through the delta controller: each
    absolute target becomes the clipped delta command robosuite's teleop would send."""
    from scipy.spatial.transform import Rotation

    from hpga_fast.envs.experts import get_expert
    from hpga_fast.envs.registry import reset_env, robomimic_object_vector, task_success

    raw = reset_env(env, seed)
    expert = get_expert("lift")(env, np.random.default_rng(seed))
    expert.reset(raw)
    ctrl = env.robots[0].part_controllers["right"]
    keys = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    rec = {k: [] for k in (*keys, "object", "states", "actions", "rewards")}
    ok = False
    for _ in range(max_steps):
        a = np.asarray(expert.act(raw), dtype=np.float64)
        ctrl.update(force=True)
        d = np.empty(7)
        d[:3] = np.clip((a[:3] - ctrl.ref_pos) / 0.05, -1, 1)
        rot = Rotation.from_rotvec(a[3:6]) * Rotation.from_matrix(ctrl.ref_ori_mat).inv()
        d[3:6] = np.clip(rot.as_rotvec() / 0.5, -1, 1)
        d[6] = a[6]
        for k in keys:
            rec[k].append(raw[k])
        rec["object"].append(robomimic_object_vector("lift", raw))
        rec["states"].append(env.sim.get_state().flatten())
        rec["actions"].append(d)
        raw, r, _, _ = env.step(d)
        rec["rewards"].append(r)
        if task_success(env):
            ok = True
            break
    return ok, {k: np.asarray(v) for k, v in rec.items()}, raw


@pytest.fixture(scope="module")
def delta_file(tmp_path_factory):
    from hpga_fast.data.published import delta_controller_config
    from hpga_fast.envs.registry import make_env

    path = tmp_path_factory.mktemp("convert") / "lift_ph.hdf5"
    env = make_env("lift", 0, controller_configs=delta_controller_config(
        {**OLD_CONTROLLER, "delta": True}))
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        n = 0
        for seed in range(6):
            ok, rec, final = _delta_demo(env, seed)
            if not ok:
                continue
            g = data.create_group(f"demo_{n + 1}")  # robomimic's ph files count from 1
            g.attrs["num_samples"] = len(rec["actions"])
            g.attrs["model_file"] = env.sim.model.get_xml()
            for k in ("actions", "states", "rewards"):
                g.create_dataset(k, data=rec[k])
            dones = np.zeros(len(rec["actions"]))
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"):
                g.create_dataset(f"obs/{k}", data=rec[k])
            n += 1
            if n == 2:
                break
        assert n == 2, "the expert failed through the delta controller"
        data.attrs["total"] = sum(data[k].attrs["num_samples"] for k in data)
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_version":
                                             "1.4.1", "env_kwargs": {"controller_configs":
                                                                     OLD_CONTROLLER}})
        f.create_dataset("mask/train", data=np.array(["demo_1"], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(["demo_2"], dtype="S"))
    return path


@pytest.fixture(scope="module")
def converted(delta_file):
    out, report = delta_file.with_name("lift_abs.hdf5"), delta_file.with_name("report.json")
    assert main([str(delta_file), str(out), "--workers=1", "--no-progress",
                 f"--report={report}"]) == 0
    return out, json.loads(report.read_text())


def test_converted_actions_track_and_succeed(delta_file, converted):
    from hpga_fast.data.generate import replay_check
    from hpga_fast.data.hdf5 import read_demos

    out, rep = converted
    assert sorted(rep) == ["demo_1", "demo_2"]
    for r in rep.values():
        assert r["delta_success"] and r["abs_success"]
        assert r["step_pos_err_max"] < STEP_POS_TOL and r["step_rot_err_max"] < STEP_ROT_TOL
        assert r["replay_pos_err_max"] < REPLAY_POS_TOL
        assert r["replay_rot_err_max"] < REPLAY_ROT_TOL
    demos = read_demos(out)
    with h5py.File(delta_file) as f:
        for d in demos:
            g = f["data"][d.name]
            # absolute targets sit near the recorded grip-site path, unlike the deltas
            assert np.abs(d.actions[:, :3] - g["obs/robot0_eef_pos"][()]).max() < 0.06
            np.testing.assert_array_equal(d.actions[:, 6], g["actions"][:, 6])
            np.testing.assert_array_equal(d.states, g["states"][()])
    assert {d.name: sorted(d.splits) for d in demos} == {"demo_1": ["train"],
                                                         "demo_2": ["valid"]}
    with h5py.File(out) as f:
        assert f["data"].attrs["action_convention"] == "absolute"
        assert json.loads(f["data"].attrs["env_args"])["source_env_name"] == "Lift"
    # our own replay (absolute controller, our model) agrees
    assert all(replay_check(out).values())
    # robomimic 0.3.0 reads the compact converted file (its defaults load next_obs too)
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    keys = ["robot0_eef_pos", "robot0_eef_quat", "object"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys}})
    ds = SequenceDataset(str(out), obs_keys=keys, dataset_keys=("actions", "rewards", "dones"),
                         seq_length=4, filter_by_attribute="train")
    assert len(ds) == len(demos[0].actions)
    np.testing.assert_allclose(ds[0]["actions"], demos[0].actions[:4], rtol=1e-6)
    np.testing.assert_allclose(ds[0]["next_obs"]["robot0_eef_pos"][0],
                               demos[0].obs["eef_pos"][1], rtol=1e-6)


def test_tiny_training_run_reads_converted_file(converted, tmp_path):
    from _cli_testing import tiny_argv

    import hpga_fast.train as tr

    out, _ = converted
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--data.synthetic=false", f"--data.path={out}",
                             "--task=lift")) == 0
    assert (run / "checkpoint.pt").exists()


def _edit(src, dst, fn):
    import shutil

    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)
    return dst


def _env_name(name):
    def fn(f):
        a = json.loads(f["data"].attrs["env_args"])
        a["env_name"] = name
        f["data"].attrs["env_args"] = json.dumps(a)
    return fn


def _wide_actions(f):
    a = f["data/demo_1/actions"][()]
    del f["data/demo_1/actions"]
    f["data/demo_1/actions"] = np.concatenate([a, a], axis=1)


@pytest.mark.parametrize("case,edit,expect", [
    ("unknown env", _env_name("ToolHang"), "env_name 'ToolHang' is not supported"),
    ("mimicgen mug", _env_name("MugCleanup_D0"), "not our mug-in-drawer task"),
    ("action width", _wide_actions, "demo 'demo_1': actions of shape (48, 14)"),
    ("no states", lambda f: f["data/demo_2"].pop("states"), "demo 'demo_2': no 'states'"),
    ("no model xml", lambda f: f["data/demo_1"].attrs.__delitem__("model_file"),
     "demo 'demo_1': no model_file attribute; pass --model=env"),
])
def test_bad_inputs_one_line(delta_file, tmp_path, caplog, case, edit, expect):
    bad = _edit(delta_file, tmp_path / "bad.hdf5", edit)
    assert main([str(bad), str(tmp_path / "o.hdf5"), "--no-progress"]) == 2
    errs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errs) == 1 and "\n" not in errs[0]
    if case == "action width":  # the shape depends on the expert's episode length
        expect = "demo 'demo_1': actions of shape ("
    assert expect in errs[0], errs[0]
    assert not (tmp_path / "o.hdf5").exists()


def test_truncated_file_one_line(delta_file, tmp_path, caplog):
    bad = tmp_path / "cut.hdf5"
    bad.write_bytes(delta_file.read_bytes()[: delta_file.stat().st_size // 2])
    assert main([str(bad), str(tmp_path / "o.hdf5"), "--no-progress"]) == 2
    errs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errs) == 1 and "not a readable HDF5 file" in errs[0], errs


def test_trainer_refuses_the_unconverted_file(delta_file, tmp_path, caplog):
    """A published file records no action_convention; its delta controller config decides."""
    from _cli_testing import tiny_argv

    import hpga_fast.train as tr

    argv = tiny_argv(tmp_path / "run", "--data.synthetic=false", f"--data.path={delta_file}",
                     "--task=lift")
    assert tr.main(argv) == 2
    errs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errs) == 1 and "holds 'delta' actions" in errs[0]
    assert "python -m hpga_fast.data.convert" in errs[0]
