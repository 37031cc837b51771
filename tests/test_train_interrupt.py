"""Ctrl-C in ``python -m hpga_fast.train``: one line naming the last checkpoint and the command
that resumes it, exit code 130, no traceback (and nothing from the other ranks of a torchrun job);
the printed command then continues the run."""

from __future__ import annotations

import logging
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _cli_testing import REPO, child_env, errors, one_error, stderr_lines, tiny_argv

import hpga_fast.train.cli as train_cli
from hpga_fast.train.run import TrainingInterrupted
from hpga_fast.train.trainer import Trainer


def _resume_argv(msg: str) -> list[str]:
    """The arguments of the command after "continue with:" in the interrupt line."""
    cmd = shlex.split(msg.split("continue with: ", 1)[1])
    assert cmd[:3] == ["python", "-m", "hpga_fast.train"], cmd
    return cmd[3:]


def test_sigint_prints_one_line_exits_130_and_the_printed_resume_works(tmp_path: Path, caplog):
    run = tmp_path / "run"
    # many epochs of 3 steps: the run is still training when the first checkpoint appears
    argv = tiny_argv(run, "--train.epochs=500", "--train.checkpoint_every=1")
    ckpt = run / "checkpoint.pt"
    with open(tmp_path / "train.log", "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hpga_fast.train", *argv],
            stderr=log, env=child_env(), cwd=REPO,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert ckpt.exists() and proc.poll() is None, (tmp_path / "train.log").read_text()
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(60)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
    text = (tmp_path / "train.log").read_text()
    assert rc == 130, text[-3000:]
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
    errs = [x for x in stderr_lines(text) if " ERROR " in x]
    assert len(errs) == 1, errs
    msg = errs[0]
    saved = torch.load(ckpt, weights_only=False)
    assert f"last checkpoint {str(ckpt)!r} (epoch {saved['epoch']}, step {saved['step']})" in msg
    assert "of 500" in msg and "--resume" in msg, msg
    assert not (run / "train.lock").exists()
    # the printed command continues the run (one more epoch, so the test stays short)
    resume = [*_resume_argv(msg), f"--train.epochs={saved['epoch'] + 1}"]
    assert resume[:2] == [f"--out_dir={run}", "--resume"], resume
    caplog.set_level(logging.INFO)
    assert train_cli.main(resume) == 0, errors(caplog)
    after = torch.load(ckpt, weights_only=False)
    assert (after["epoch"], after["step"]) == (saved["epoch"] + 1, saved["step"] + 3)


def _interrupt_in_epoch(n: int):
    """A ``Trainer.train_epoch`` that raises KeyboardInterrupt in its ``n``-th call."""
    real = Trainer.train_epoch
    calls = []

    def train_epoch(self, tb):
        calls.append(1)
        if len(calls) == n:
            raise KeyboardInterrupt
        return real(self, tb)

    return train_epoch


def test_interrupt_before_the_first_checkpoint_says_how_to_start_again(
    tmp_path: Path, caplog, monkeypatch
):
    monkeypatch.setattr(Trainer, "train_epoch", _interrupt_in_epoch(1))
    run = tmp_path / "run"
    argv = tiny_argv(run, "--train.epochs=2")
    assert train_cli.main(argv) == 130
    msg = one_error(caplog, "during epoch 1 of 2", "before the first checkpoint", "--overwrite")
    again = shlex.split(msg.split("start again with: ", 1)[1])[3:]
    assert again == [*argv, "--overwrite"]
    monkeypatch.undo()
    caplog.clear()
    assert train_cli.main(again) == 0, errors(caplog)
    assert torch.load(run / "checkpoint.pt", weights_only=False)["epoch"] == 2


def test_interrupt_after_a_checkpoint_in_process(tmp_path: Path, caplog, monkeypatch):
    monkeypatch.setattr(Trainer, "train_epoch", _interrupt_in_epoch(2))
    run = tmp_path / "run"
    assert train_cli.main(tiny_argv(run, "--train.epochs=3")) == 130
    msg = one_error(caplog, "during epoch 2 of 3", "(epoch 1, step 3)", "--resume")
    assert _resume_argv(msg) == [f"--out_dir={run}", "--resume"]


@pytest.mark.parametrize("rank", [0, 1])
def test_torchrun_ranks(rank: int, tmp_path: Path, caplog, monkeypatch):
    """Under torchrun rank 0 prints the line (with a torchrun command), the others nothing."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", str(rank))
    monkeypatch.setenv("LOCAL_RANK", str(rank))
    ckpt = tmp_path / "run" / "checkpoint.pt"

    def interrupted(cfg, given=None):
        raise TrainingInterrupted(tmp_path / "run", ckpt, (4, 40), 5, 10)

    monkeypatch.setattr(train_cli, "train", interrupted)
    assert train_cli.main(tiny_argv(tmp_path / "run")) == 130
    if rank:
        assert errors(caplog) == []
    else:
        one_error(caplog, "during epoch 6 of 10", "(epoch 4, step 40)",
                  "torchrun [the same launch options] -m hpga_fast.train", "--resume")  # fmt: skip
