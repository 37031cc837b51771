"""Data, eval, export and generate guards (issue 30): a wrong or missing data file, a
generator outliving its trainer, arguments checked only after the simulator started,
unnamed truncated files, and an eval with no export. Each refused command is checked for its
exit code, its one-line message and that nothing was written or changed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _cli_testing import (
    REPO,
    alive,
    child_env,
    descendants,
    one_error,
    snapshot,
    stderr_lines,
    tiny_argv,
    write_fake_demos,
)

from hpga_fast import eval as ev
from hpga_fast import export as ex
from hpga_fast import train as tr
from hpga_fast.cli import UserError
from hpga_fast.data import generate as gen
from hpga_fast.data.checks import check_demo_file
from hpga_fast.envs import rollout
from hpga_fast.policy.export import load_weights
from hpga_fast.train import data as train_data


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One finished tiny run (checkpoint.pt and export/)."""
    run = tmp_path_factory.mktemp("trained") / "run"
    assert tr.main(tiny_argv(run)) == 0
    return run


@pytest.fixture
def no_rollouts(monkeypatch):
    def evaluate(*a, **kw):
        raise AssertionError("the simulator was started")

    monkeypatch.setattr(rollout, "evaluate", evaluate)


# ------------------------------------ --task=stack on a Lift file; delta actions read as absolute
def test_data_file_that_does_not_fit_the_task_is_refused(tmp_path: Path, caplog):
    f = write_fake_demos(tmp_path / "lift.hdf5", "lift")
    assert check_demo_file(f, "lift")["action_convention"] == "absolute"  # the writer records it
    run = tmp_path / "run"

    def refused(*needles, task="lift"):
        caplog.clear()
        argv = tiny_argv(run, "--data.synthetic=false", f"--data.path={f}", f"--task={task}")
        assert tr.main(argv) == 2
        one_error(caplog, f"data file '{f}'", *needles)
        assert not run.exists()  # no run directory, no lock, no export

    refused("holds 'lift' demos", "the run's task is 'stack'", task="stack")
    with h5py.File(f, "a") as h:
        h["data"].attrs["action_convention"] = "delta"
    refused("holds 'delta' actions", "train on 'absolute' OSC_POSE targets")
    with h5py.File(f, "a") as h:
        h["data"].attrs["action_convention"] = "absolute"
        obs = h["data/demo_0/obs"]
        obj = obs["object"][()]
        del obs["object"]
        obs["object"] = obj[:, :7]
    refused("demo 'demo_0': obs/object has 7 columns", "task 'lift' has a 10-column")
    with h5py.File(f, "a") as h:
        del h["data/demo_0/obs/object"]
        h["data/demo_0/obs/object"] = obj
        del h["data/demo_0/obs/robot0_eef_quat"]
    refused("lacks observation key(s) obs/robot0_eef_quat that task 'lift' needs")


def test_old_data_file_without_a_convention_trains_with_a_warning(tmp_path: Path, caplog):
    f = write_fake_demos(tmp_path / "lift.hdf5", "lift")
    with h5py.File(f, "a") as h:
        del h["data"].attrs["action_convention"]
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--data.synthetic=false", f"--data.path={f}")) == 0
    assert "does not record its action convention" in caplog.text
    assert "reading its actions as absolute" in caplog.text
    assert (run / "export" / "config.json").exists()


# ---------------------------- a typo in --data.path generated demos; SIGTERM left the generator
def test_missing_explicit_data_path_is_an_error_not_a_generation(
    tmp_path: Path, caplog, monkeypatch
):
    calls = []

    def generate(cfg, path):
        calls.append(path)
        raise UserError("generation stubbed")

    monkeypatch.setattr(train_data, "_generate_demos", generate)
    monkeypatch.chdir(tmp_path)
    typo = tmp_path / "data" / "lfit.hdf5"
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--data.synthetic=false", f"--data.path={typo}")) == 2
    one_error(caplog, f"dataset '{typo}' (--data.path) not found", "--data.generate=true")
    assert calls == [] and not run.exists() and not typo.parent.exists()
    caplog.clear()
    assert tr.main(tiny_argv(run, "--data.synthetic=false", "--data.generate=false")) == 2
    one_error(caplog, "dataset 'data/lift.hdf5' not found and data.generate is false")
    assert calls == []
    caplog.clear()  # the task's default path, and an explicit path with --data.generate=true
    assert tr.main(tiny_argv(run, "--data.synthetic=false")) == 2
    assert tr.main(tiny_argv(run, "--data.synthetic=false", f"--data.path={typo}",
                             "--data.generate=true")) == 2  # fmt: skip
    assert calls == [Path("data/lift.hdf5"), typo] and not run.exists()


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def test_sigterm_to_the_trainer_ends_the_generator_and_its_workers(tmp_path: Path):
    out = tmp_path / "demos" / "lift.hdf5"
    run = tmp_path / "run"
    argv = tiny_argv(run, "--data.synthetic=false", f"--data.path={out}", "--data.generate=true",
                     "--data.episodes=50", "--data.generate_workers=2")  # fmt: skip
    with open(tmp_path / "train.log", "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hpga_fast.train", *argv],
            stderr=log, env=child_env(), cwd=REPO,
        )  # fmt: skip
        deadline = time.monotonic() + 90
        kids: list[int] = []
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            kids = descendants(proc.pid)
            workers = [p for p in kids if b"spawn_main" in _cmdline(p)]
        try:
            assert len(workers) == 2, (tmp_path / "train.log").read_text()[-2000:]
            gens = [p for p in kids if b"hpga_fast.data.generate" in _cmdline(p)]
            assert len(gens) == 1 and set(workers) <= set(descendants(gens[0]))
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(60) == 128 + signal.SIGTERM
            deadline = time.monotonic() + 30
            while alive(kids) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert not alive(kids), f"still running after the trainer's SIGTERM: {alive(kids)}"
        finally:  # a failed check must not leave them running either
            for p in alive(kids) + ([proc.pid] if proc.poll() is None else []):
                os.kill(p, signal.SIGKILL)
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))
    assert not run.exists()  # the run directory it had created (and locked) is gone again
    assert "Traceback" not in (tmp_path / "train.log").read_text()


# ----------------------------------- eval / generate checked their arguments only after starting
@pytest.mark.parametrize(
    "flag, needle",
    [
        ("--sampler=ddmp", "invalid value 'ddmp' for --sampler"),
        ("--steps=500", "500 for --steps: expected an int in [1, 100] (the policy's num_train"),
        ("--rollouts=-2", "invalid value -2 for --rollouts: expected an int >= 1"),
        ("--rollouts=two", "invalid value 'two' for --rollouts"),
        ("--batch=0", "invalid value 0 for --batch"),
        ("--spacing=middle", "invalid value 'middle' for --spacing"),
        ("--task=stack", "--task=stack observes 2 object(s) and 0 extra scalar(s), but the"),
        ("--seed=3", "unknown flag 'seed'"),
    ],
)
def test_eval_refuses_bad_arguments_before_simulating(trained, flag, needle, caplog, no_rollouts):
    assert ev.main([f"--checkpoint={trained}", flag]) == 2
    one_error(caplog, needle)


def test_eval_refuses_an_unwritable_out_and_hints_at_exporting(
    trained, tmp_path: Path, caplog, no_rollouts
):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert ev.main([f"--checkpoint={trained}", f"--out={blocker}/eval.json"]) == 2
    one_error(caplog, f"--out '{blocker}/eval.json'", "is not a directory")
    assert blocker.read_text() == "x"
    killed = tmp_path / "killed"  # a run killed before its export: only the checkpoint
    killed.mkdir()
    shutil.copy(trained / "checkpoint.pt", killed / "checkpoint.pt")
    caplog.clear()
    assert ev.main([f"--checkpoint={killed}"]) == 2
    one_error(caplog, "no exported policy", f"python -m hpga_fast.export --checkpoint={killed}")
    assert sorted(p.name for p in killed.iterdir()) == ["checkpoint.pt"]


def test_export_cli_then_eval_and_errors_name_truncated_files(
    trained, tmp_path: Path, caplog, monkeypatch
):
    killed = tmp_path / "killed"
    killed.mkdir()
    shutil.copy(trained / "checkpoint.pt", killed / "checkpoint.pt")
    assert ex.main([f"--checkpoint={killed}"]) == 0
    ref, got = load_weights(trained / "export"), load_weights(killed / "export")
    assert ref.keys() == got.keys() and all(np.array_equal(ref[k], got[k]) for k in ref)
    before = snapshot(killed)
    caplog.clear()
    assert ex.main([f"--checkpoint={killed / 'checkpoint.pt'}"]) == 2
    one_error(caplog, f"--out '{killed / 'export'}' is not empty", "--overwrite")
    assert snapshot(killed) == before
    assert ex.main([f"--checkpoint={killed}", "--overwrite"]) == 0

    def evaluate(task, factory, n_rollouts, **kw):
        return {"success_rate": 0.5, "outcomes": [True, False], "lengths": [3, 4]}

    monkeypatch.setattr(rollout, "evaluate", evaluate)
    out = tmp_path / "res" / "eval.json"
    assert ev.main([f"--checkpoint={killed}", "--rollouts=2", f"--out={out}"]) == 0
    assert json.loads(out.read_text())["success_rate"] == 0.5
    assert sorted(p.name for p in out.parent.iterdir()) == ["eval.json"]  # no temp file left

    shard = next((killed / "export").glob("*.safetensors"))
    shard.write_bytes(shard.read_bytes()[:100])
    caplog.clear()
    assert ev.main([f"--checkpoint={killed}"]) == 2
    one_error(caplog, f"export shard '{shard}' is unreadable or truncated")
    ck = killed / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:2000])
    caplog.clear()
    assert ex.main([f"--checkpoint={ck}", f"--out={tmp_path / 'x'}"]) == 2
    one_error(caplog, f"checkpoint '{ck}' cannot be read", "truncated")
    assert not (tmp_path / "x").exists()
    before = snapshot(killed)
    caplog.clear()
    assert tr.main(tiny_argv(killed, "--resume")) == 2
    one_error(caplog, f"checkpoint '{ck}' cannot be read")
    assert snapshot(killed) == before


def test_unexpected_errors_keep_their_traceback(trained, monkeypatch):
    def evaluate(*a, **kw):
        raise RuntimeError("simulator crashed")

    monkeypatch.setattr(rollout, "evaluate", evaluate)
    with pytest.raises(RuntimeError, match="simulator crashed"):
        ev.main([f"--checkpoint={trained}"])


def test_eval_user_error_is_one_stderr_line(tmp_path: Path):
    res = subprocess.run(
        [sys.executable, "-m", "hpga_fast.eval", f"--checkpoint={tmp_path / 'none'}"],
        capture_output=True, text=True, env=child_env(), cwd=REPO, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2
    lines = stderr_lines(res.stderr)
    assert len(lines) == 1 and "no exported policy (config.json) in" in lines[0], res.stderr


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--task=lfit"], "--task: unknown task 'lfit'"),
        (["--episodes=0"], "invalid value 0 for --episodes: expected >= 1"),
        (["--episodes=x"], "invalid value 'x' for --episodes"),
        (["--workers=0"], "invalid value 0 for --workers"),
        (["--episodes=10", "--max-attempts=5"], "5 for --max-attempts: expected >= --episodes"),
        (["--tail=-1"], "invalid value -1 for --tail"),
    ],
)
def test_generate_refuses_bad_arguments_before_any_worker(
    tmp_path: Path, flags, needle, caplog, capsys, monkeypatch
):
    monkeypatch.setattr(gen, "generate", lambda *a, **kw: pytest.fail("generation started"))
    out = tmp_path / "d" / "lift.hdf5"
    assert gen.main(["--task=lift", f"--out={out}", *flags]) == 2
    one_error(caplog, needle)
    assert capsys.readouterr().err == ""  # no usage block, no traceback
    assert not out.parent.exists()


def test_generate_refuses_an_existing_or_unwritable_out(tmp_path: Path, caplog, monkeypatch):
    monkeypatch.setattr(gen, "generate", lambda *a, **kw: pytest.fail("generation started"))
    old = write_fake_demos(tmp_path / "lift.hdf5", "lift")
    before = snapshot(tmp_path)
    assert gen.main(["--task=lift", f"--out={old}"]) == 2
    one_error(caplog, f"--out '{old}' exists; pass --overwrite")
    caplog.clear()
    assert gen.main(["--task=lift", f"--out={old}/x.hdf5"]) == 2
    one_error(caplog, f"--out '{old}/x.hdf5'", "is not a directory")
    assert snapshot(tmp_path) == before
