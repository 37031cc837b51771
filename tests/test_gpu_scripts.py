"""scripts/gpu_call.sh, the one-call GPU driver, run here against a stub ``python3``.

The GPU host is rarely available, so its driver's control flow is checked on the CPU: a training
whose captured step fails is retried eager (and the later trainings skip the capture), and
``$OUT`` comes back as the safetensors shards plus one ``small.tar`` (a call returns at most 8
files).
"""

import os
import pathlib
import shutil
import subprocess
import tarfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Stands in for python3 on the GPU host: a training fails when asked for a CUDA graph if
# FAIL_GRAPH=1, else writes the files a real run leaves; check_export reports ok.
STUB = r"""#!/usr/bin/env bash
echo "$*" >> "$CALLS"
out=""
for a in "$@"; do case $a in --out_dir=*) out=${a#--out_dir=};; esac; done
if [[ "$*" == *hpga_fast.train* ]]; then
    if [[ "$*" == *cuda_graph=true* && "$FAIL_GRAPH" == 1 ]]; then
        echo "RuntimeError: capture failed"; exit 1
    fi
    mkdir -p "$out/export"
    echo '{}' > "$out/summary.json"; echo '{}' > "$out/metrics.jsonl"
    echo '{}' > "$out/intervals.jsonl"; echo 'task: x' > "$out/config.yaml"
    echo '{}' > "$out/export/config.json"; echo '{}' > "$out/export/model.safetensors.index.json"
    for i in 1 2 3; do echo w > "$out/export/model-0000$i-of-00003.safetensors"; done
    echo "epoch 1/1 loss 0.1"
fi
[[ "$*" == *check_export* ]] && echo "check_export: max rel diff 1e-6 (ok)"
if [[ "$*" == *"-m pytest"* && "$*" == *"not gpu"* ]]; then
    echo "[gw0] [ 33%] PASSED tests/kernels/test_a.py::test_x[1]"
    echo "[gw1] [ 66%] PASSED tests/kernels/test_a.py::test_x[2]"
    echo "[gw0] [100%] FAILED tests/kernels/test_b.py::test_y"
    echo "FAILED tests/kernels/test_b.py::test_y - AssertionError"
fi
[[ "$*" == *"--ops PGATr"* ]] && echo "env HPGA_WGRAD_IMPL=${HPGA_WGRAD_IMPL:-unset}" \
    "HPGA_AT_SPLIT=${HPGA_AT_SPLIT:-unset}" >> "$CALLS"
[[ "$*" == *"profile model"* ]] && echo "env HPGA_WGRAD_KMAJOR=${HPGA_WGRAD_KMAJOR:-unset}" \
    >> "$CALLS"
exit 0
"""


def _run_call(tmp_path, fail_graph: bool, **env_over):
    if shutil.which("bash") is None:
        pytest.fail("bash is needed to run scripts/gpu_call.sh")
    work = tmp_path / "repo"
    (work / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "gpu_call.sh", work / "scripts" / "gpu_call.sh")
    (work / "scripts" / "gpu_env.sh").write_text("")  # the real one prints the card
    bindir = tmp_path / "bin"
    bindir.mkdir()
    stub = bindir / "python3"
    stub.write_text(STUB)
    stub.chmod(0o755)
    out, calls = tmp_path / "out", tmp_path / "calls.log"
    out.mkdir()
    env = dict(
        os.environ,
        PATH=f"{bindir}:{os.environ['PATH']}",
        OUT=str(out),
        CALLS=str(calls),
        FAIL_GRAPH="1" if fail_graph else "0",
        CALL_S="300",
        ALSO="stack:unet",
        TRAIN_ARGS="--train.cuda_graph=true --train.fp32_precision=tf32",
    )
    env.update(env_over)
    res = subprocess.run(
        ["bash", "scripts/gpu_call.sh", "lift", "hpga_u"],
        cwd=work, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    lines = calls.read_text().splitlines() if calls.exists() else []
    trains = [c for c in lines if "hpga_fast.train" in c]
    if env_over:
        return out, trains, res.stdout, lines
    return out, trains, res.stdout


def test_failed_capture_is_retried_eager_and_later_trainings_skip_it(tmp_path):
    out, trains, log = _run_call(tmp_path, fail_graph=True)
    assert len(trains) == 3, trains  # lift captured (fails), lift eager, stack eager
    assert "--preset=lift_hpga_u" in trains[0] and "cuda_graph=true" in trains[0]
    assert "--preset=lift_hpga_u" in trains[1] and "cuda_graph" not in trains[1]
    assert "--preset=stack_unet" in trains[2] and "cuda_graph" not in trains[2]
    assert all("--train.fp32_precision=tf32" in t for t in trains)  # other flags are kept
    assert "again eager" in log


def test_working_capture_runs_once_per_model(tmp_path):
    _, trains, _ = _run_call(tmp_path, fail_graph=False)
    assert len(trains) == 2 and all("cuda_graph=true" in t for t in trains), trains


def test_out_holds_only_shards_and_one_tar(tmp_path):
    out, _, _ = _run_call(tmp_path, fail_graph=False)
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    shards = [f for f in files if f.endswith(".safetensors")]
    assert sorted(set(files) - set(shards)) == ["small.tar"], files
    # the main model's export comes back whole; the ALSO model's shards stay on the host
    assert shards == [f"lift_hpga_u/model-0000{i}-of-00003.safetensors" for i in (1, 2, 3)]
    assert len(files) <= 8
    with tarfile.open(out / "small.tar") as tar:
        names = set(tar.getnames())
    for f in ("summary.json", "metrics.jsonl", "intervals.jsonl", "config.json", "config.yaml",
              "model.safetensors.index.json", "check_export.txt"):
        assert f"lift_hpga_u/{f}" in names, (f, names)
    assert {"stack_unet/summary.json", "stack_unet/config.json"} <= names


def test_sweep_extra_alone_passes_its_flags(tmp_path):
    """PRE=sweep RESERVE_S=1000: only the kernel sweep runs, with SWEEP_ARGS, writing to $OUT."""
    _, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="sweep", RESERVE_S="1000", ALSO="",
        SWEEP_ARGS="--shapes pgatr-denoiser --variants ieee/fused,auto/default",
    )  # fmt: skip
    assert trains == [] and "skip training" in log, log
    sweeps = [c for c in calls if "kernel_sweep.py" in c]
    assert len(sweeps) == 1, calls
    assert "--shapes pgatr-denoiser --variants ieee/fused,auto/default" in sweeps[0]
    assert f"{tmp_path / 'out'}/sweep.json" in sweeps[0]


def test_pgatr_ab_times_the_working_tree_and_the_baseline(tmp_path):
    """PRE=pgatr_ab: the PGATr row of the working tree, then of the baseline in .old/."""
    for d in ("repo/kernels", "repo/.old/kernels"):
        (tmp_path / d).mkdir(parents=True)
    _, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="pgatr_ab", RESERVE_S="1000", ALSO=""
    )
    assert trains == [], log
    rows = [c for c in calls if "--ops PGATr" in c]
    assert len(rows) == 2, calls
    assert f"{tmp_path / 'out'}/pgatr-new.json" in rows[0]
    assert f"{tmp_path / 'out'}/pgatr-old.json" in rows[1]


def test_pgatr_envs_times_the_row_under_each_setting_within_its_cap(tmp_path):
    """PRE=pgatr_envs: one PGATr row per PGATR_ENVS entry, each under its own settings (an
    entry may set several, comma-separated); the extra's time is capped by CAP_pgatr_envs."""
    _, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="pgatr_envs", RESERVE_S="1000", ALSO="",
        PGATR_ENVS="HPGA_WGRAD_IMPL=triton HPGA_WGRAD_IMPL=torch,HPGA_AT_SPLIT=1",
        CAP_pgatr_envs="45",
    )  # fmt: skip
    assert trains == [] and "== pgatr_envs (45s left)" in log, log
    rows = [c for c in calls if "--ops PGATr" in c]
    assert [r.split("--out ")[1].split()[0] for r in rows] == [
        f"{tmp_path / 'out'}/pgatr-env1.json", f"{tmp_path / 'out'}/pgatr-env2.json"]
    envs = [c for c in calls if c.startswith("env HPGA_WGRAD_IMPL")]
    assert envs == ["env HPGA_WGRAD_IMPL=triton HPGA_AT_SPLIT=unset",
                    "env HPGA_WGRAD_IMPL=torch HPGA_AT_SPLIT=1"], calls  # fmt: skip


def test_model_envs_profiles_hpga_u_captured_under_each_setting(tmp_path):
    """PRE=model_envs: one captured model profile per MODEL_ENVS entry, under its setting."""
    _, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="model_envs", RESERVE_S="1000", ALSO="",
        MODEL_ENVS="HPGA_WGRAD_KMAJOR=0 HPGA_WGRAD_KMAJOR=1", MODEL_ARGS="--max-steps=3",
    )  # fmt: skip
    assert trains == [] and "== model_envs" in log, log
    rows = [c for c in calls if "profile model" in c and c.startswith("-m")]
    assert len(rows) == 2, calls
    for i, r in enumerate(rows, 1):
        assert "--networks=hpga_u" in r and "--modes=graph" in r and "--max-steps=3" in r, r
        assert f"--out={tmp_path / 'out'}/model-env{i}.json" in r, r
    envs = [c for c in calls if c.startswith("env HPGA_WGRAD_KMAJOR")]
    assert envs == ["env HPGA_WGRAD_KMAJOR=0", "env HPGA_WGRAD_KMAJOR=1"], calls


def test_kernels_suite_log_names_each_passed_case(tmp_path):
    """PRE=kernels_suite: pytest runs verbose into $OUT/kernels-suite.log, so that a run the cap
    stops still says which cases passed; the console shows the failures and a count line."""
    out, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="kernels_suite", RESERVE_S="1000", ALSO="",
        KSUITE_ARGS="tests/kernels/test_a.py",
    )  # fmt: skip
    assert trains == [], log
    runs = [c for c in calls if "-m pytest" in c and "not gpu" in c]
    assert len(runs) == 1 and " -v " in runs[0] and "tests/kernels/test_a.py" in runs[0], calls
    assert "kernels_suite: 2 passed, 1 failed or errored (log)" in log, log
    assert "PASSED tests/kernels/test_a.py" not in log and "FAILED tests/kernels/test_b" in log
    with tarfile.open(out / "small.tar") as tar:
        text = tar.extractfile("kernels-suite.log").read().decode()
    assert text.count(" PASSED tests/kernels/test_a.py::test_x") == 2, text


@pytest.mark.parametrize("ops,want", [(None, "PGATr,geometric_product"), ("PGATr", "PGATr")])
def test_kernels_compile_takes_its_ops_and_backends(tmp_path, ops, want):
    """PRE=kernels_compile: the kernel benchmark on KERNEL_OPS (default the PGATr row and the
    geometric product) and KERNEL_BACKENDS, writing to $OUT."""
    over = {"KERNEL_OPS": ops} if ops else {}
    _, trains, log, calls = _run_call(
        tmp_path, fail_graph=False, PRE="kernels_compile", RESERVE_S="1000", ALSO="",
        KERNEL_BACKENDS="triton,reference,compile", **over,
    )  # fmt: skip
    assert trains == [], log
    rows = [c for c in calls if "profile kernels" in c]
    assert len(rows) == 1, calls
    assert f"--ops {want} " in rows[0] and "--backends triton,reference,compile" in rows[0]
    assert f"--out {tmp_path / 'out'}/kernels-gp-pgatr.json" in rows[0], rows
