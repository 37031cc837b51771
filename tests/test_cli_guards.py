"""The trainer CLI guards its run directory (issue 30): one test per way a run was lost or
silent. Each refused command is checked for its exit code, its one-line message and that no
file changed; ``test_kill9_three_times_then_resume_matches_unbroken_run`` is the fault test.

Tiny runs on synthetic demos (seconds each); tests/test_cli_guards_io.py covers data, eval,
export and generate."""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _cli_testing import REPO, child_env, one_error, snapshot, tiny_argv

from hpga_fast import train as tr
from hpga_fast.cli import UserError
from hpga_fast.config import from_dict
from hpga_fast.train.rundir import LOCK_NAME, resume_config


def _metrics(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x.strip()]


# -------------------------------------------------- a rerun overwrote a run; two trainers at once
def test_rerun_into_a_run_dir_is_refused_unless_overwrite(tmp_path: Path, caplog):
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run)) == 0
    before = snapshot(run)
    assert "checkpoint.pt" in before and "metrics.jsonl" in before
    caplog.clear()
    assert tr.main(tiny_argv(run, "--train.lr=1e-3")) == 2
    one_error(caplog, f"--out_dir '{run}' is not empty", "--resume", "--overwrite")
    assert snapshot(run) == before  # checkpoint, metrics.jsonl and export untouched
    caplog.clear()
    assert tr.main(tiny_argv(run, "--resume", "--overwrite")) == 2
    one_error(caplog, "overwrite", "resume=true")
    (run / "notes.txt").write_text("mine")
    (run / ".export_epoch1.tmp-0123456789ab").mkdir()  # an export killed while being written
    caplog.clear()
    assert tr.main(tiny_argv(run, "--overwrite", "--train.lr=1e-3")) == 0
    assert "removed the previous run's checkpoint.pt" in caplog.text
    assert (run / "notes.txt").read_text() == "mine"  # not the trainer's: kept
    assert not (run / ".export_epoch1.tmp-0123456789ab").exists()
    saved = torch.load(run / "checkpoint.pt", weights_only=False)["config"]
    assert saved["train"]["lr"] == 1e-3
    assert saved["overwrite"] is False  # a reused config.yaml does not overwrite unasked
    assert not (run / LOCK_NAME).exists()


def test_second_trainer_is_refused_and_a_dead_ones_lock_taken_over(tmp_path: Path, caplog):
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from pathlib import Path; from hpga_fast.train.rundir import RunLock; "
         "RunLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); time.sleep(120)",
         str(run)],
        stdout=subprocess.PIPE, text=True, env=child_env(), cwd=REPO,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert tr.main(tiny_argv(run)) == 2
        one_error(caplog, "in use by another trainer", f"pid {holder.pid}@", LOCK_NAME)
        assert sorted(p.name for p in run.iterdir()) == [LOCK_NAME]  # nothing written
    finally:
        holder.kill()
        holder.wait()
    # kill -9 runs no cleanup: the lock file stays, but its flock died with the process
    assert f"pid {holder.pid}@" in (run / LOCK_NAME).read_text()
    caplog.clear()
    assert tr.main(tiny_argv(run)) == 0
    assert f"taking over the stale lock {run / LOCK_NAME}" in caplog.text
    assert f"pid {holder.pid}@" in caplog.text
    assert (run / "checkpoint.pt").exists() and not (run / LOCK_NAME).exists()


# ---------------------------------------- --resume dropped --train.epochs but took eval defaults
def test_resume_applies_safe_flags_and_refuses_model_changes(tmp_path: Path, caplog):
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--eval.seed0=7", "--train.lr=5e-4")) == 0
    caplog.clear()
    assert tr.main(tiny_argv(run, "--resume", "--train.epochs=2", "--eval.rollouts=5")) == 0
    warned = [r.getMessage() for r in caplog.records if "--resume: applying" in r.getMessage()]
    assert len(warned) == 1
    assert "train.epochs 1 -> 2" in warned[0] and "eval.rollouts 2 -> 5" in warned[0]
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert (ck["epoch"], ck["step"]) == (2, 6)
    saved = from_dict(ck["config"])
    # flags given now are applied; what was not given comes from the checkpoint, not defaults
    assert (saved.eval.rollouts, saved.eval.seed0, saved.train.lr) == (5, 7, 5e-4)
    assert [r["epoch"] for r in _metrics(run)] == [1, 2]
    before = snapshot(run)
    caplog.clear()
    argv = tiny_argv(run, "--resume", "--network=unet", "--train.lr=1e-3", "--train.epochs=3")
    assert tr.main(argv) == 2
    one_error(
        caplog, "network='unet' (checkpoint: 'hpga_u')", "train.lr=0.001 (checkpoint: 0.0005)"
    )
    caplog.clear()
    assert tr.main(tiny_argv(run, "--resume")) == 2  # train.epochs=1 < the 2 epochs done
    one_error(caplog, "train.epochs=1 is below the 2 epochs")
    assert snapshot(run) == before


# ------------------------------------------------- --train.lr=1e6: NaN losses, exit 0, NaN export
def test_nan_from_a_huge_lr_stops_training_and_exports_nothing(tmp_path: Path, caplog):
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--train.lr=1e6", "--train.epochs=2")) == 1
    msg = one_error(caplog, "non-finite loss or gradient norm at step", "train.lr (now 1e+06)")
    assert re.search(r"at step \d+ \(epoch 1\); nothing was saved", msg), msg
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml"]  # no weights, no lock


def test_nan_keeps_the_last_good_checkpoint_and_export(tmp_path: Path, caplog, monkeypatch):
    real = tr.Trainer.train_step

    def nan_at_step_5(self, *a, **kw):  # a non-finite loss in epoch 2 (3 steps per epoch)
        terms, gnorm = real(self, *a, **kw)
        if self.step == 4:
            terms = dict(terms, loss=torch.tensor(float("nan")))
        return terms, gnorm

    monkeypatch.setattr(tr.Trainer, "train_step", nan_at_step_5)
    run = tmp_path / "run"
    assert tr.main(tiny_argv(run, "--train.epochs=3", "--train.export_every=1")) == 1
    one_error(caplog, "at step 5 (epoch 2)", f"'{run / 'checkpoint.pt'}' (epoch 1, step 3)")
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert (ck["epoch"], ck["step"]) == (1, 3)
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    assert json.loads((run / "export_epoch1" / "config.json").read_text())["epoch"] == 1
    assert not (run / "export").exists() and not (run / "export_epoch2").exists()
    assert [r["epoch"] for r in _metrics(run)] == [1]
    assert not list(run.glob("*.tmp")) and not (run / LOCK_NAME).exists()


# ------------------------------------------------------------------------------ fault test
def _train_until_killed(argv: list[str], step: int) -> None:
    """Start the trainer CLI and SIGKILL it once its log reports ``step``."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hpga_fast.train", *argv],
        stderr=subprocess.PIPE, text=True, env=child_env(), cwd=REPO,
    )  # fmt: skip
    seen = []
    for line in proc.stderr:
        m = re.search(r" step (\d+) loss", line)
        if m:
            seen.append(int(m.group(1)))
            if seen[-1] >= step:
                proc.send_signal(signal.SIGKILL)
                break
    proc.stderr.read()
    assert proc.wait(60) == -signal.SIGKILL, f"not killed at step {step} (steps seen {seen})"


def test_kill9_three_times_then_resume_matches_unbroken_run(tmp_path: Path):
    flags = ("--train.epochs=4", "--train.log_every=1", "--model.transformer.p_drop_attn=0.1")
    kills = sorted(random.Random(30).sample(range(2, 12), 3))  # of 12 steps; fixed for replays
    broken = tmp_path / "broken"
    _train_until_killed(tiny_argv(broken, *flags), kills[0])
    for step in kills[1:]:  # each resume starts from the last epoch checkpoint (or anew)
        _train_until_killed(tiny_argv(broken, *flags, "--resume"), step)
    assert tr.main(tiny_argv(broken, *flags, "--resume")) == 0
    whole = tmp_path / "whole"
    assert tr.main(tiny_argv(whole, *flags)) == 0
    a = torch.load(whole / "checkpoint.pt", weights_only=False)
    b = torch.load(broken / "checkpoint.pt", weights_only=False)
    assert (a["epoch"], a["step"]) == (b["epoch"], b["step"]) == (4, 12)
    for key in ("model",):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (kills, k)
    for k, v in a["ema"]["model"].items():
        assert torch.equal(v, b["ema"]["model"][k]), (kills, k)
    la, lb = _metrics(whole), _metrics(broken)
    assert [r["epoch"] for r in lb] == [1, 2, 3, 4]
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


@pytest.mark.parametrize("legacy, new", [(True, None), (False, False)])
def test_old_configs_with_generate_if_missing_still_load(legacy, new):
    cfg = from_dict({"data": {"generate_if_missing": legacy}})
    assert cfg.data.generate is new


def test_resume_of_a_cuda_graph_run_on_the_cpu_needs_the_flag_off():
    saved = from_dict({"device": "cuda", "train": {"cuda_graph": True}}).to_dict()
    ckpt = Path("runs/x/checkpoint.pt")
    cli = from_dict({"device": "cpu", "resume": True})
    with pytest.raises(UserError, match="train.cuda_graph.*expected false with device 'cpu'"):
        resume_config(saved, cli, {"device", "resume"}, ckpt, 0)
    cli = from_dict({"device": "cpu", "resume": True, "train": {"cuda_graph": False}})
    cfg = resume_config(saved, cli, {"device", "resume", "train.cuda_graph"}, ckpt, 0)
    assert (cfg.device, cfg.train.cuda_graph, cfg.resume) == ("cpu", False, True)
