"""The open-loop fit (``python -m hpga_fast.eval --open-loop``, :mod:`hpga_fast.openloop`):
its error measures, its frames and seeds, its flags (no simulator, tiny CPU policies)."""

from __future__ import annotations

import json
import logging
import math

import pytest
import torch

from hpga_fast.config import from_dict, tiny_preset
from hpga_fast.eval import main as eval_main
from hpga_fast.openloop import chunk_errors, open_loop_fit
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import load_training_tensors


def test_open_loop_chunk_errors_count_only_the_executed_steps():
    b, hp = 3, 16
    demo = {
        "action_pos": torch.randn(b, hp, 3),
        "action_grip": torch.randn(b, hp, 1),
        "action_quat": torch.nn.functional.normalize(torch.randn(b, hp, 4), dim=-1),
    }
    out = {k: v.clone() for k, v in demo.items()}
    out["start"], out["end"] = 1, 9
    zero = chunk_errors(out, demo)
    assert all(abs(v) < 1e-5 for v in zero.values()), zero
    # shift positions by 2 cm and flip gripper by 0.5 inside the slice; rotate 90° about z
    out["action_pos"][:, 1:9] += torch.tensor([0.02, 0.0, 0.0])
    out["action_grip"][:, 1:9] += 0.5
    out["action_pos"][:, 9:] += 10.0  # outside the executed slice: must not count
    half = math.sqrt(0.5)
    rot = torch.tensor([0.0, 0.0, half, half])  # xyzw, 90° about z
    x, y, z, w = demo["action_quat"].unbind(-1)
    rx, ry, rz, rw = rot
    out["action_quat"] = -torch.stack([  # the sign flip is the same rotation
        rw * x + rx * w + ry * z - rz * y,
        rw * y - rx * z + ry * w + rz * x,
        rw * z + rx * y - ry * x + rz * w,
        rw * w - rx * x - ry * y - rz * z,
    ], dim=-1)  # fmt: skip
    err = chunk_errors(out, demo)
    assert abs(err["action_pos"] - 0.02) < 1e-5
    assert abs(err["action_grip"] - 0.5) < 1e-5
    assert abs(err["rot_deg"] - 90.0) < 1e-2


def _export(tmp_path, network: str):
    """A tiny untrained policy of Lift on synthetic data, exported (no training)."""
    cfg = from_dict(dict(tiny_preset(), network=network, task="lift",
                         data={"synthetic": True, "synthetic_episodes": 1}))  # fmt: skip
    layout = TokenLayout(n_obj=1, n_scalars=0)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg, layout)
    data, got = load_training_tensors(cfg)
    assert got == layout
    policy.fit_normalizer(data)
    with torch.no_grad():  # a trained-looking decoder (it starts as the identity)
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return policy.eval().save_pretrained(tmp_path / f"ex-{network}"), cfg


def test_eval_open_loop_scores_the_runs_own_frames_reproducibly(tmp_path):
    ex, cfg = _export(tmp_path, "hpga_u")
    out = tmp_path / "fit.json"
    argv = [f"--checkpoint={ex}", "--open-loop", "--frames=5", "--steps=2", f"--out={out}"]
    assert eval_main(argv) == 0
    res = json.loads(out.read_text())
    assert res["frames"] == 5 and res["steps"] == 2 and res["sampler"] == "ddpm"
    assert res["data"] == "synthetic" and res["device"] == "cpu"
    errs = ("action_pos", "action_grip", "rot_deg")
    assert all(math.isfinite(res[k]) and res[k] > 0 for k in errs), res
    # hPGA-U has an action decoder: also read without it, and that reads differently
    assert set(res["no_decoder"]) == set(errs) and res["no_decoder"] != {k: res[k] for k in errs}
    # the same frames and sampler seed give the same numbers; other frames (--seed0) others
    again = open_loop_fit(ex, frames=5, steps=2)
    assert {k: again[k] for k in errs} == {k: res[k] for k in errs}
    other = open_loop_fit(ex, frames=5, steps=2, seed=1)
    assert other["action_pos"] != res["action_pos"]
    # the numbers are chunk_errors of one seeded sample on the first 5 of a fixed permutation
    data, _ = load_training_tensors(cfg)
    idx = torch.randperm(data["eef_pos"].shape[0], generator=torch.Generator().manual_seed(0))
    batch = {k: v[idx[:5]] for k, v in data.items()}
    from hpga_fast.policy.policy import load_policy

    pol = load_policy(ex, "cpu")
    with torch.no_grad():
        ref = pol.predict_action(batch, generator=torch.Generator("cpu").manual_seed(1),
                                 sampler="ddpm", num_inference_steps=2)  # fmt: skip
    assert chunk_errors(ref, batch) == pytest.approx({k: res[k] for k in errs}, rel=1e-6)


def test_unet_has_no_decoder_variant(tmp_path):
    ex, _ = _export(tmp_path, "unet")
    res = open_loop_fit(ex, frames=3, steps=1)
    assert "no_decoder" not in res and res["frames"] == 3


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--open-loop", "--frames=0"], "invalid value 0 for --frames"),
        (["--open-loop", "--steps=0"], "invalid value 0 for --steps"),
        (["--open-loop", "--rollouts=3"], "--rollouts does not apply to --open-loop"),
        (["--open-loop", "--data=nowhere.hdf5"], "'nowhere.hdf5'"),
        (["--open-loop", "--device=tpu"], "'tpu'"),
        (["--frames=4"], "--frames applies to --open-loop only"),
        (["--open-loop", "--checkpoint=nowhere"], "'nowhere'"),
    ],
)
def test_open_loop_flags_are_one_line_and_exit_2(tmp_path, caplog, extra, needle):
    ex, _ = _export(tmp_path, "unet")
    with caplog.at_level(logging.ERROR):
        assert eval_main([f"--checkpoint={ex}", *extra]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and needle in errors[0], errors


def test_missing_demo_file_is_refused_not_generated(tmp_path, caplog):
    cfg = from_dict(dict(tiny_preset(), network="unet", task="lift",
                         data={"path": str(tmp_path / "gone.hdf5")}))  # fmt: skip
    policy = DiffusionPolicy(cfg, TokenLayout(n_obj=1, n_scalars=0))
    ex = policy.eval().save_pretrained(tmp_path / "ex")
    with caplog.at_level(logging.ERROR):
        assert eval_main([f"--checkpoint={ex}", "--open-loop"]) == 2
    assert "gone.hdf5" in caplog.text and not (tmp_path / "gone.hdf5").exists()
