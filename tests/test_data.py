"""Tests of hpga_fast.data: hdf5 layout reader/writer and errors, SequenceDataset windows,
and (marked sim) demo generation and the replay check."""

from __future__ import annotations

import importlib.util
import json

import h5py
import numpy as np
import pytest
import torch
from _fakes import fake_episode

from hpga_fast.data.dataset import SequenceDataset
from hpga_fast.data.hdf5 import Demo, check_layout, read_demos, split_names, write_demos
from hpga_fast.envs import TASKS
from hpga_fast.envs import geometry as G

HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None
needs_sim = pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite not installed")


_fake_episode = fake_episode


ENV_ARGS = {"env_name": "Stack", "type": 1, "env_kwargs": {"seed": 0}, "task": "stack"}


@pytest.fixture
def fake_file(tmp_path):
    path = tmp_path / "fake.hdf5"
    eps = [_fake_episode(T, i) for i, T in enumerate((20, 9, 31))]
    write_demos(path, "stack", eps, ENV_ARGS)
    return path, eps


def test_write_read_roundtrip(fake_file):
    path, eps = fake_file
    summary = check_layout(path)
    assert summary == {"task": "stack", "n_demos": 3, "total": 60, "env_name": "Stack"}
    demos = read_demos(path)
    assert [d.name for d in demos] == ["demo_0", "demo_1", "demo_2"]
    for d, ep in zip(demos, eps):
        assert len(d) == len(ep.actions)
        np.testing.assert_array_equal(d.actions, ep.actions)
        # observations are stored float32, what the trainer reads
        np.testing.assert_array_equal(d.obs["eef_pos"], np.float32(ep.obs["robot0_eef_pos"]))
        np.testing.assert_allclose(np.abs(d.obs["obj_quat"][:, 1]), np.abs(ep.obs["cubeB_quat"]))
        assert d.obs["obj_pos"].shape == (len(ep.actions), 2, 3)
        assert d.obs["scalars"].shape == (len(ep.actions), 0)
        assert d.dones[-1] == 1 and d.dones[:-1].sum() == 0
        assert d.attrs["num_samples"] == len(ep.actions)
    splits = [d.splits for d in demos]
    assert sum("valid" in s for s in splits) == 1 and sum("train" in s for s in splits) == 2
    with h5py.File(path) as f:
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Stack"
        assert f["data/demo_0/obs/obj_cubeA_pos"].shape == (20, 3)
    # no temp file left behind
    assert sorted(p.name for p in path.parent.iterdir()) == ["fake.hdf5"]


def test_split_names_deterministic():
    names = [f"demo_{i}" for i in range(200)]
    a, b = split_names(names, 0), split_names(names, 0)
    assert a == b and len(a["valid"]) == 20 and len(a["train"]) == 180
    assert not set(a["train"]) & set(a["valid"])
    assert split_names(names, 1) != a


def _mutate(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize("mutation, match", [
    (lambda f: f["data/demo_1"].__delitem__("actions"), r"demo 'demo_1', key 'actions'"),
    (lambda f: f["data/demo_2/obs"].__delitem__("robot0_eef_quat"),
     r"demo 'demo_2', key 'robot0_eef_quat'"),
    (lambda f: f["data/demo_0/obs"].__delitem__("obj_cubeB_pos"),
     r"demo 'demo_0', key 'obs/obj_cubeB_pos'"),
    (lambda f: (f["data/demo_1/obs"].__delitem__("robot0_gripper_qpos"),
                f["data/demo_1/obs"].create_dataset("robot0_gripper_qpos", data=np.zeros((4, 2)))),
     r"demo 'demo_1', key 'obs/robot0_gripper_qpos': has 4 steps, actions have 9"),
    (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 3),
     r"demo 'demo_0', key 'num_samples'"),
    (lambda f: f["data"].attrs.__delitem__("env_args"), r"env_args"),
])
def test_bad_files_raise_clear_errors(fake_file, mutation, match):
    path, _ = fake_file
    _mutate(path, mutation)
    with pytest.raises(ValueError, match=match) as e:
        read_demos(path)
    assert str(path) in str(e.value)


def test_layout_check_errors(fake_file):
    path, _ = fake_file
    _mutate(path, lambda f: f["data/demo_2"].__delitem__("states"))
    read_demos(path)  # states are optional for reading...
    with pytest.raises(ValueError, match=r"demo 'demo_2', key 'states'"):
        check_layout(path)  # ...but part of the layout
    _mutate(path, lambda f: f.__delitem__("mask"))
    assert all(d.splits == {"train"} for d in read_demos(path))


def test_not_hdf5_and_missing(tmp_path):
    bad = tmp_path / "x.hdf5"
    bad.write_text("not an hdf5 file")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        read_demos(bad)
    with pytest.raises(FileNotFoundError):
        read_demos(tmp_path / "missing.hdf5")


def test_robomimic_flat_object_key(tmp_path):
    """A file with only robomimic's flat `object` vector (no per-object keys)."""
    path = tmp_path / "rm.hdf5"
    T = 7
    rng = np.random.default_rng(0)
    pos, quat = rng.standard_normal((T, 3)), G.quat_normalize(rng.standard_normal((T, 4)))
    with h5py.File(path, "w") as f:
        d = f.create_group("data")
        d.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        g = d.create_group("demo_0")
        g.attrs["num_samples"] = T
        g["actions"] = rng.uniform(-1, 1, (T, 7))
        o = g.create_group("obs")
        o["robot0_eef_pos"] = np.zeros((T, 3))
        o["robot0_eef_quat"] = np.tile([1.0, 0, 0, 0], (T, 1))
        o["robot0_gripper_qpos"] = np.zeros((T, 2))
        o["object"] = np.concatenate([pos, quat, np.zeros((T, 3))], axis=1)
    (demo,) = read_demos(path)
    assert demo.task == "lift"
    np.testing.assert_allclose(demo.obs["obj_pos"][:, 0], pos)
    np.testing.assert_allclose(demo.obs["obj_quat"][:, 0], G.canonical_quat(quat, G.OBJ_QUAT_REF))


# ----------------------------------------------------------------------------- dataset
def _demo(T, n_obj=2, m=1, name="demo_0", splits=("train",)):
    t = np.arange(T, dtype=np.float64)
    q = np.tile(G.canonical_quat(np.array([0.9, 0.1, 0.0, 0.1])), (T, 1))
    actions = G.pose_to_action(np.stack([t, t, t], 1), q, np.ones((T, 1)))
    obs = {"eef_pos": np.stack([t, -t, 2 * t], 1), "eef_quat": q, "gripper": np.zeros((T, 2)),
           "obj_pos": np.repeat(t[:, None, None], n_obj, 1).repeat(3, 2),
           "obj_quat": np.tile([0, 0, 0, 1.0], (T, n_obj, 1)), "scalars": t[:, None].repeat(m, 1)}
    return Demo(name=name, obs=obs, actions=actions, rewards=None, dones=None, states=None,
                env_args={}, task="stack", splits=frozenset(splits))


def test_sequence_dataset_shapes_and_padding():
    demos = [_demo(20), _demo(10, name="demo_1"), _demo(9, name="demo_2", splits=("valid",))]
    ds = SequenceDataset(demos, obs_horizon=2, pred_horizon=16, action_horizon=8)
    # starts per episode: -(H_o-1) .. L - H_p + (H_a-1)
    assert len(ds) == (20 - 16 + 7 + 1 + 1) + (10 - 16 + 7 + 1 + 1)
    item = ds[0]
    shapes = {k: tuple(v.shape) for k, v in item.items()}
    assert shapes == {"eef_pos": (2, 3), "eef_quat": (2, 4), "gripper": (2, 2),
                      "obj_pos": (2, 2, 3), "obj_quat": (2, 2, 4), "scalars": (2, 1),
                      "action_pos": (16, 3), "action_quat": (16, 4), "action_grip": (16, 1)}
    assert all(v.dtype.is_floating_point and v.itemsize == 4 for v in item.values())
    # first window starts one step before the episode: the first sample repeats
    np.testing.assert_array_equal(item["eef_pos"][:, 0].numpy(), [0, 0])
    np.testing.assert_array_equal(item["action_pos"][:3, 0].numpy(), [0, 0, 1])
    # last window of episode 0 runs 7 steps past its end: the last action repeats
    last = ds[(20 - 16 + 7 + 1 + 1) - 1]
    np.testing.assert_array_equal(last["action_pos"][:, 0].numpy(), [11 + i if 11 + i < 20 else 19
                                                                     for i in range(16)])
    np.testing.assert_array_equal(last["eef_pos"][:, 0].numpy(), [11, 12])
    # a short episode (10 < 16) still yields windows, padded on both sides
    short = ds[(20 - 16 + 7 + 1 + 1)]
    np.testing.assert_array_equal(short["action_pos"][:, 0].numpy(),
                                  [0] + list(range(10)) + [9] * 5)
    # quaternions come back unit and canonical
    np.testing.assert_allclose(np.linalg.norm(item["action_quat"].numpy(), axis=-1), 1, atol=1e-6)
    assert (item["action_quat"].numpy() @ G.EEF_QUAT_REF >= 0).all()
    # split filter, determinism, errors
    assert SequenceDataset(demos, split="valid").demo_names == ["demo_2"]
    assert len(SequenceDataset(demos, split=None).demo_names) == 3
    again = SequenceDataset(demos)[7]
    for k, v in ds[7].items():
        np.testing.assert_array_equal(v.numpy(), again[k].numpy())
    with pytest.raises(ValueError, match="no demos in split 'test'"):
        SequenceDataset(demos, split="test")
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert ds.arrays["action_pos"].shape == (30, 3)
    # an episode shorter than H_p - H_a + 1 steps gives no window (as Chi et al.'s sampler)
    assert len(SequenceDataset([_demo(5)])) == 0


# ----------------------------------------------------------------------------- simulation
@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    from hpga_fast.data.generate import generate

    root = tmp_path_factory.mktemp("demos")
    out = {}
    for task in ("lift", "can", "stack", "square"):
        out[task] = root / f"{task}.hdf5"
        generate(task, episodes=3, seed=0, out=out[task], workers=1, progress=False,
                 style="scripted", source="expert")
    return out


@pytest.mark.sim
@needs_sim
@pytest.mark.parametrize("task", ["lift", "can", "stack", "square"])
def test_generated_file_layout_and_replay(demo_files, task):
    from hpga_fast.data.generate import replay_check

    path = demo_files[task]
    summary = check_layout(path)
    assert summary["task"] == task and summary["n_demos"] == 3
    demos = read_demos(path)
    spec = TASKS[task]
    for d in demos:
        assert d.obs["obj_pos"].shape[1:] == (len(spec.objects), 3)
        assert d.states.shape[0] == len(d.actions) <= spec.max_steps
    with h5py.File(path) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == spec.env_name
        cfg = env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]
        assert cfg["input_type"] == "absolute" and cfg["input_ref_frame"] == "world"
        assert "object" in f["data/demo_0/obs"]
    # object poses are stored once, in robomimic's object vector, and decoded from it
    with h5py.File(path) as f:
        o = f["data/demo_0/obs"]
        assert not any(k.startswith("obj_") or k.endswith("_cos") for k in o), sorted(o)
        np.testing.assert_array_equal(o["object"][:, :3], demos[0].obs["obj_pos"][:, 0])
    # replaying actions from the stored initial state reproduces success
    assert replay_check(path) == {"demo_0": True, "demo_1": True, "demo_2": True}


@pytest.mark.sim
@needs_sim
def test_generation_deterministic_across_workers(tmp_path):
    from hpga_fast.data.generate import generate

    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    generate("lift", episodes=2, seed=3, out=a, workers=1, progress=False)
    generate("lift", episodes=2, seed=3, out=b, workers=2, progress=False)
    da, db = read_demos(a), read_demos(b)
    assert [d.attrs["seed"] for d in da] == [3, 4]
    for x, y in zip(da, db):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.states, y.states)


@pytest.mark.sim
@needs_sim
def test_generation_attempt_cap(tmp_path):
    from hpga_fast.data.generate import generate

    with pytest.raises(RuntimeError, match="within 1 attempts"):
        generate("lift", episodes=1, seed=0, out=tmp_path / "x.hdf5", workers=1,
                 max_steps=3, max_attempts=1, progress=False)
    assert not (tmp_path / "x.hdf5").exists()


# ----------------------------------------------------------------------------- trim
@pytest.mark.parametrize("task, object_vector", [("stack", False), ("can", True)])
def test_trimmed_copy_trains_on_the_same_tensors(tmp_path, task, object_vector):
    """The copy drops states, next_obs and unused obs keys, is smaller, and the trainer loads
    exactly the original's tensors from it (object poses decoded from robomimic's vector too)."""
    from hpga_fast.config import load_config
    from hpga_fast.data.trim import main as trim_main
    from hpga_fast.train import load_training_tensors

    src, dst = tmp_path / "full.hdf5", tmp_path / "sub" / "lean.hdf5"
    eps = [_fake_episode(T, i, task, object_vector=object_vector, obj_range=0.2)
           for i, T in enumerate((23, 17, 41))]  # fmt: skip
    for ep in eps:  # as the generator stores them: unused joint keys beside the read ones
        ep.obs["robot0_joint_pos"] = np.ones((len(ep.actions), 7))
    write_demos(src, task, eps, {"env_name": TASKS[task].env_name, "type": 1, "env_kwargs": {}})
    assert trim_main([str(src), str(dst)]) == 0
    with h5py.File(dst) as f:
        g = f["data/demo_1"]
        assert "states" not in g and "next_obs" not in g and "final_obs" not in g
        assert "robot0_joint_pos" not in g["obs"] and "robot0_eef_pos" in g["obs"]
        assert ("object" in g["obs"]) is object_vector
        assert set(f["mask"]) == {"train", "valid"}
        assert g["actions"].compression == "gzip"
    assert dst.stat().st_size < src.stat().st_size
    flags = ["--preset=tiny", f"--task={task}"]
    full, lay_a = load_training_tensors(load_config(flags + [f"--data.path={src}"]))
    lean, lay_b = load_training_tensors(load_config(flags + [f"--data.path={dst}"]))
    assert lay_a == lay_b and set(full) == set(lean) and len(full["action_pos"]) > 0
    for k in full:
        torch.testing.assert_close(lean[k], full[k], rtol=0, atol=0, msg=k)
    a, b = read_demos(src), read_demos(dst)
    assert [d.name for d in a] == [d.name for d in b] and b[0].states is None
    assert [d.splits for d in a] == [d.splits for d in b]


def test_trim_refuses_bad_input_in_one_line(fake_file, tmp_path, caplog):
    from hpga_fast.data.trim import main as trim_main

    src, _ = fake_file
    (tmp_path / "taken.hdf5").write_bytes(b"x")
    (tmp_path / "text.hdf5").write_text("not hdf5")
    cases = [
        ([str(tmp_path / "nope.hdf5"), str(tmp_path / "o.hdf5")], "is not a file"),
        ([str(src), str(tmp_path / "taken.hdf5")], "exists; pass --overwrite"),
        ([str(src), str(src)], "are the same file"),
        ([str(tmp_path / "text.hdf5"), str(tmp_path / "o.hdf5")], "not a readable hdf5 file"),
        ([str(src)], "give the input and the output file"),
    ]
    for argv, match in cases:
        caplog.clear()
        assert trim_main(argv) == 2, argv
        assert match in caplog.text and len(caplog.records) == 1, caplog.text
    assert not (tmp_path / "o.hdf5").exists() and (tmp_path / "taken.hdf5").read_bytes() == b"x"
