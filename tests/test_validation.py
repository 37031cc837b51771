"""The held-out validation ε-loss (``data.val_path``): logged every epoch on one fixed draw,
recorded in the summary and the experiment records; bad files refused before training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _cli_testing import write_fake_demos

from hpga_fast.cli import UserError
from hpga_fast.config import load_config
from hpga_fast.experiment.records import met_stats
from hpga_fast.train import train
from hpga_fast.train.data import load_training_tensors, load_validation_tensors
from hpga_fast.train.trainer import VAL_SEED, Trainer


def _cfg(tmp: Path, *extra: str):
    train_file = tmp / "lift.hdf5"
    if not train_file.exists():
        write_fake_demos(train_file, "lift", n=3, T=40)
    return load_config(
        [
            "--preset=tiny",
            "--network=hpga_u",
            "--task=lift",
            f"--data.path={train_file}",
            f"--out_dir={tmp / 'run'}",
            "--device=cpu",
            "--train.epochs=2",
            "--train.batch_size=16",
            "--train.max_steps_per_epoch=2",
            "--train.progress=false",
            "--train.tensorboard=false",
            "--eval.after_training=false",
            *extra,
        ]
    )


def _val_file(tmp: Path) -> Path:
    return write_fake_demos(tmp / "lift-val.hdf5", "lift", n=2, T=40, first=100)


def test_validation_loss_is_one_fixed_draw_of_the_eval_weights(tmp_path: Path):
    cfg = _cfg(tmp_path, f"--data.val_path={_val_file(tmp_path)}", "--train.val_samples=16")
    data, layout = load_training_tensors(cfg)
    val = load_validation_tensors(cfg, layout)
    tr = Trainer(cfg, data, layout, val)
    assert tr.val_data["eef_pos"].shape[0] == 16  # evenly spaced: one batch here
    a, b = tr.validate(), tr.validate()
    for k in ("val_loss_eps", "val_loss_dec", "val_loss"):
        assert torch.isfinite(torch.tensor(a[k])) and a[k] == b[k], k
    # the same numbers as compute_loss on those windows with the documented draw
    model = tr.eval_model().eval()
    gen = torch.Generator().manual_seed(VAL_SEED)
    with torch.no_grad():
        _, terms = model.compute_loss(tr.val_data, generator=gen, return_terms=True)
    assert a["val_loss_eps"] == pytest.approx(float(terms["loss_eps"]), rel=1e-5)
    # it scores the evaluated weights: other weights, another value
    with torch.no_grad():
        for p in tr.eval_model().denoiser.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert tr.validate()["val_loss_eps"] != a["val_loss_eps"]


def test_validation_loss_in_metrics_summary_and_records(tmp_path: Path):
    cfg = _cfg(tmp_path, f"--data.val_path={_val_file(tmp_path)}")
    s = train(cfg)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2]
    assert all(r["val_loss_eps"] > 0 and r["val_s"] >= 0 for r in lines)
    assert lines[0]["val_loss_eps"] != lines[1]["val_loss_eps"]
    assert s["val_loss_eps"] == lines[-1]["val_loss_eps"]
    st = met_stats(tmp_path / "run" / "metrics.jsonl")
    assert st["val_loss_eps"] == lines[-1]["val_loss_eps"]
    assert st["loss_eps"] == lines[-1]["loss_eps"]


def test_without_val_path_no_validation(tmp_path: Path):
    s = train(_cfg(tmp_path, "--train.epochs=1"))
    rec = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[0])
    assert "val_loss_eps" not in rec and s["val_loss_eps"] is None


@pytest.mark.parametrize("which", ["missing", "training file", "other task"])
def test_bad_val_path_is_refused_before_training(tmp_path: Path, which: str):
    if which == "missing":
        path, needle = tmp_path / "nope.hdf5", "not found"
    elif which == "training file":
        path, needle = tmp_path / "lift.hdf5", "training file itself"
    else:
        path, needle = write_fake_demos(tmp_path / "stack.hdf5", "stack", n=2, T=40), "stack"
    cfg = _cfg(tmp_path, f"--data.val_path={path}")
    with pytest.raises(UserError, match=needle):
        train(cfg)
    assert not (tmp_path / "run" / "metrics.jsonl").exists()
