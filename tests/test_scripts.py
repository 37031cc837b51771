"""Helpers of the diagnostic scripts under scripts/ that run without a GPU."""

import importlib.util
import math
import os
import pathlib
import subprocess

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_open_loop_chunk_errors_count_only_the_executed_steps():
    fit = _load("open_loop_fit")
    b, hp = 3, 16
    demo = {
        "action_pos": torch.randn(b, hp, 3),
        "action_grip": torch.randn(b, hp, 1),
        "action_quat": torch.nn.functional.normalize(torch.randn(b, hp, 4), dim=-1),
    }
    out = {k: v.clone() for k, v in demo.items()}
    out["start"], out["end"] = 1, 9
    zero = fit.chunk_errors(out, demo)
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
    err = fit.chunk_errors(out, demo)
    assert abs(err["action_pos"] - 0.02) < 1e-5
    assert abs(err["action_grip"] - 0.5) < 1e-5
    assert abs(err["rot_deg"] - 90.0) < 1e-2


def test_ptxas_report_parses_register_and_spill_counts():
    """scripts/ptxas_report.py compiles for sm_90 with Triton's own ptxas (no GPU needed)."""
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["TRITON_DEFAULT_FP_FUSION"] = "1"
    res = subprocess.run(
        ["python", str(ROOT / "scripts" / "ptxas_report.py"), "attention", "--tile", "16", "16",
         "--prec", "tf32"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stdout.splitlines() if "regs=" in ln]
    names = [ln.split()[0] for ln in lines]
    assert names == ["fwd", "bwd-fused", "bwd-split-A", "bwd-split-dkdv", "bwd-split-dq"]
    for ln in lines:
        fields = dict(f.split("=", 1) for f in ln.split() if "=" in f and "{" not in f)
        assert 0 < int(fields["regs"]) <= 255, ln
        st, ld = fields["spill"].split("/")
        assert int(st) >= 0 and int(ld) >= 0 and int(fields["shared"]) > 0, ln


@pytest.mark.parametrize(
    "args",
    [
        ["attention", "--tile", "16", "16", "--prec", "tf32", "--multi-kv"],
        ["blade", "--prec", "tf32"],
    ],
    ids=["attention-multi-kv", "blade"],
)
def test_kernels_compile_for_sm90(args):
    """Compiled for the GPU, not only interpreted: on an H100 the several-key-block attention
    backward failed to compile (a loop-carried offset changed shape), which the interpreter
    cannot see; every kernel here must compile for sm_90 without that."""
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["TRITON_DEFAULT_FP_FUSION"] = "1"
    res = subprocess.run(
        ["python", str(ROOT / "scripts" / "ptxas_report.py"), *args],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stdout.splitlines() if "regs=" in ln]
    blade = importlib.import_module("hpga_kernels.equi_linear_blade")
    want = 5 if args[0] == "attention" else len(blade._MM_CONFIGS) + len(blade._WG_CONFIGS)
    assert len(lines) == want, res.stdout
