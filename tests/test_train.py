"""Trainer: resume reproduces an unbroken run, metrics, export, CLI errors (CPU, synthetic data)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from hpga_fast.config import load_config
from hpga_fast.policy.export import load_ema_safetensors
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import export_checkpoint, main, synthetic_tensors, train

LAYOUT = TokenLayout(n_obj=1)


def _cfg(out: Path, *extra: str):
    return load_config(
        [
            "--preset=tiny",
            "--network=hpga_u",
            f"--out_dir={out}",
            "--train.epochs=3",
            "--train.batch_size=16",
            "--train.max_steps_per_epoch=3",
            "--train.progress=false",
            "--train.tensorboard=false",
            "--train.log_every=2",
            "--eval.after_training=false",
            "--model.transformer.p_drop_attn=0.1",
            *extra,
        ]
    )


def _data():
    return synthetic_tensors(LAYOUT, 64, 2, 16, seed=3)


def test_resume_matches_unbroken_run(tmp_path: Path):
    a = train(_cfg(tmp_path / "a"), _data(), LAYOUT)
    part = train(_cfg(tmp_path / "b"), _data(), LAYOUT, stop_after_epochs=1)
    assert part["stopped_at_epoch"] == 1
    b = train(_cfg(tmp_path / "b", "--resume"), _data(), LAYOUT)
    assert a["steps"] == b["steps"] == 9
    ca = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    cb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    for key in ("model",):
        for k, v in ca[key].items():
            assert torch.allclose(v.float(), cb[key][k].float(), atol=1e-6, rtol=0), k
    for k, v in ca["ema"]["model"].items():
        assert torch.allclose(v.float(), cb["ema"]["model"][k].float(), atol=1e-6, rtol=0), k
    la = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in la] == [r["epoch"] for r in lb] == [1, 2, 3]
    for ra, rb in zip(la, lb):
        assert abs(ra["loss"] - rb["loss"]) < 1e-6


def test_metrics_and_export(tmp_path: Path):
    s = train(_cfg(tmp_path / "r", "--train.epochs=2"), _data(), LAYOUT)
    lines = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 2
    for rec in lines:
        for key in (
            "loss",
            "loss_eps",
            "loss_dec",
            "met_s",
            "epoch_wall_s",
            "lr",
            "grad_norm",
            "samples_per_s",
            "ms_per_step",
            "train_time_s",
        ):
            assert key in rec, key
        assert 0 < rec["met_s"] <= rec["epoch_wall_s"]
    assert s["met_s"] == pytest.approx(sum(r["met_s"] for r in lines) / 2)
    exp = tmp_path / "r" / "export"
    shards = sorted(exp.glob("*.safetensors"))
    assert shards and all(f.stat().st_size <= 16 * 2**20 for f in shards)
    sd = load_ema_safetensors(exp)
    ck = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)
    for k, v in ck["ema"]["model"].items():
        assert torch.equal(sd[k].to(v.dtype), v), k


def test_export_checkpoint_matches_trainer_export(tmp_path: Path):
    part = train(_cfg(tmp_path / "r"), _data(), LAYOUT, stop_after_epochs=2)
    assert part["stopped_at_epoch"] == 2
    d = export_checkpoint(tmp_path / "r" / "checkpoint.pt", tmp_path / "x")
    meta = json.loads((d / "policy.json").read_text())
    assert (meta["epoch"], meta["step"], meta["ema"]) == (2, 6, True)
    ref_dir = part["trainer"].export("export_ref")
    ref, got = load_ema_safetensors(ref_dir), load_ema_safetensors(d)
    assert ref.keys() == got.keys()
    for k, v in ref.items():
        assert torch.equal(v, got[k]), k
    with pytest.raises(FileNotFoundError, match="nope"):
        export_checkpoint(tmp_path / "nope" / "checkpoint.pt")


def test_cli_rejects_bad_flags(caplog):
    assert main(["--train.nope=1"]) == 2
    assert "train.nope" in caplog.text
    assert main(["--train.epochs=zero"]) == 2
    assert "'zero'" in caplog.text
