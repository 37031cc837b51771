"""The "6d" condition (data.condition): estimated object poses in training demos and rollouts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _fakes import fake_episode

from hpga_fast.config import load_config
from hpga_fast.data.hdf5 import write_demos
from hpga_fast.envs import geometry as G
from hpga_fast.envs.noise import (
    DEMO_NOISE_SEED_OFFSET,
    PoseNoise,
    PoseNoiseConfig,
    error_statistics,
    estimate_demo_poses,
)
from hpga_fast.train import load_training_tensors


def _episode(T, seed, task="stack"):
    return fake_episode(T, seed, task, obj_range=0.2)


def test_estimate_demo_poses_steps_one_seeded_stream():
    rng = np.random.default_rng(0)
    T, n = 12, 2
    obs = {
        "obj_pos": rng.uniform(-0.2, 0.2, (T, n, 3)),
        "obj_quat": G.quat_normalize(rng.standard_normal((T, n, 4))),
        "eef_pos": rng.standard_normal((T, 3)),
    }
    out = estimate_demo_poses(obs, seed=5)
    pn = PoseNoise(seed=5)
    for t in range(T):  # the same as stepping the wrapper through the demo
        ref = pn({"obj_pos": obs["obj_pos"][t], "obj_quat": obs["obj_quat"][t]})
        np.testing.assert_array_equal(out["obj_pos"][t], ref["obj_pos"])
        np.testing.assert_array_equal(out["obj_quat"][t], ref["obj_quat"])
    assert out["eef_pos"] is obs["eef_pos"]
    assert not np.allclose(out["obj_pos"], estimate_demo_poses(obs, seed=6)["obj_pos"])
    still = estimate_demo_poses(obs, 5, PoseNoiseConfig(0, 0, 0, 0, 0.9, 0, 0, 0))
    np.testing.assert_allclose(still["obj_pos"], obs["obj_pos"])


def test_training_demos_get_estimated_poses(tmp_path):
    path = tmp_path / "stack.hdf5"
    eps = [_episode(T, i) for i, T in enumerate((30, 24))]
    write_demos(path, "stack", eps, {"env_name": "Stack", "type": 1, "env_kwargs": {}})
    flags = ["--preset=tiny", "--task=stack", f"--data.path={path}"]
    state, _ = load_training_tensors(load_config(flags))
    six, layout = load_training_tensors(load_config(flags + ["--data.condition=6d"]))
    again, _ = load_training_tensors(load_config(flags + ["--data.condition=6d"]))
    assert layout.n_obj == 2
    for k in state:
        if k.startswith("obj_"):
            assert not np.allclose(state[k].numpy(), six[k].numpy()), k
        else:
            np.testing.assert_array_equal(state[k].numpy(), six[k].numpy())
        np.testing.assert_array_equal(six[k].numpy(), again[k].numpy())  # fixed per demo
    err_mm = 1000 * np.linalg.norm((six["obj_pos"] - state["obj_pos"]).numpy(), axis=-1)
    assert 5.0 < float(np.median(err_mm)) < 40.0  # the model's ~1 cm drift + 5 mm white noise
    # demo 0's first step is estimated by PoseNoise seeded DEMO_NOISE_SEED_OFFSET + 0
    o = eps[0].obs
    true0 = np.stack([o["cubeA_pos"][0], o["cubeB_pos"][0]])
    ref = PoseNoise(seed=DEMO_NOISE_SEED_OFFSET)(
        {"obj_pos": true0, "obj_quat": np.stack([o["cubeA_quat"][0], o["cubeB_quat"][0]])}
    )
    last = state["obj_pos"][:, -1].numpy()
    hit = np.flatnonzero(np.all(np.abs(last - true0) < 1e-6, axis=(1, 2)))
    assert len(hit) >= 1
    np.testing.assert_allclose(six["obj_pos"][hit[0], -1].numpy(), ref["obj_pos"], atol=1e-6)


@pytest.mark.parametrize("condition, wrapped", [("state", False), ("6d", True)])
def test_rollouts_see_estimated_poses_under_6d(tmp_path, monkeypatch, condition, wrapped):
    import hpga_fast.envs.rollout as rollout
    from hpga_fast.eval import run_rollouts

    seen = {}

    def fake_evaluate(task, factory, **kw):
        seen.update(kw, device=factory.device)
        return {"success_rate": 0.0, "outcomes": [], "wall_s": 0.0}

    monkeypatch.setattr(rollout, "evaluate", fake_evaluate)
    (tmp_path / "config.json").write_text(json.dumps({"epoch": 1}))
    cfg = load_config(["--preset=tiny", f"--data.condition={condition}"])
    res = run_rollouts(tmp_path, cfg, rollouts=1, device="cpu")
    assert isinstance(seen["obs_wrapper"], PoseNoiseConfig) is wrapped
    assert wrapped or seen["obs_wrapper"] is None
    assert res["policy"]["condition"] == condition and seen["device"] == "cpu"


def test_condition_is_validated():
    with pytest.raises(ValueError, match="'rgb' for 'data.condition'"):
        load_config(["--data.condition=rgb"])


def test_error_statistics():
    zero = error_statistics(PoseNoiseConfig(0, 0, 0, 0, 0.9, 0, 0, 0), episodes=2, steps=10)
    assert zero["pos_mm_p99"] < 1e-9 and zero["rot_deg_p99"] < 1e-3
    white = error_statistics(
        PoseNoiseConfig(0.01, 0, 0, 0, 0.9, 0, 0, 0), episodes=20, steps=50, seed=1
    )
    # |N(0, σ² I₃)| has mean σ·2√(2/π) ≈ 1.596 σ; white noise has no lag-1 correlation
    assert white["pos_mm_mean"] == pytest.approx(15.96, rel=0.06)
    assert abs(white["pos_axis_lag1_autocorr"]) < 0.1
    assert white["pos_mm_median"] < white["pos_mm_p95"] < white["pos_mm_p99"]
