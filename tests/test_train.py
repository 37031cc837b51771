"""Trainer: resume reproduces an unbroken run, metrics, export, CLI errors (CPU, synthetic data)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from hpga_fast.cli import UserError
from hpga_fast.config import load_config
from hpga_fast.policy.export import load_weights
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
    # the per-interval curve of the resumed run has no duplicated or missing steps
    ia = [json.loads(x) for x in (tmp_path / "a" / "intervals.jsonl").read_text().splitlines()]
    ib = [json.loads(x) for x in (tmp_path / "b" / "intervals.jsonl").read_text().splitlines()]
    # log_every=2 with 3 steps/epoch: step 2, the epoch's last step 3, then 4, 6, 8, 9
    assert [r["step"] for r in ia] == [r["step"] for r in ib] == [2, 3, 4, 6, 8, 9]
    for ra, rb in zip(ia, ib):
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
    ivals = [json.loads(x) for x in (tmp_path / "r" / "intervals.jsonl").read_text().splitlines()]
    assert [r["step"] for r in ivals] == [2, 3, 4, 6]
    for rec in ivals:
        assert rec["samples_per_s"] > 0 and rec["ms_per_step"] > 0 and rec["lr"] >= 0
        assert torch.isfinite(torch.tensor(rec["loss"]))
    exp = tmp_path / "r" / "export"
    assert sorted(p.name for p in exp.iterdir()) == ["config.json", "model.safetensors"]
    assert (exp / "model.safetensors").stat().st_size <= 16 * 2**20
    sd = load_weights(exp)
    ck = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)
    for k, v in ck["ema"]["model"].items():
        assert torch.equal(sd[k].to(v.dtype), v), k


def test_capped_decode_overflow_is_logged_and_warned(tmp_path: Path, caplog):
    # σ = 0 decodes ⌈16·0.25⌉ = 4 rows (tiny preset η = 0.25): some batches hold more masked rows
    cfg = _cfg(
        tmp_path / "r",
        "--train.epochs=2",
        "--diffusion.decode_masked_only=false",
        "--diffusion.decode_cap_sigma=0",
    )
    assert cfg.diffusion.eta == 0.25
    with caplog.at_level("WARNING", logger="hpga_fast.train"):
        train(cfg, _data(), LAYOUT)
    lines = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    over = [rec["dec_overflow"] for rec in lines]
    warned = [
        r.getMessage() for r in caplog.records if "left out of the decoder loss" in r.getMessage()
    ]
    assert len(warned) == sum(o > 0 for o in over) and warned  # one warning per such epoch
    assert "decode_cap_sigma=0.0" in warned[0] and "the 4 decoded" in warned[0]


def test_export_every(tmp_path: Path):
    train(_cfg(tmp_path / "r", "--train.epochs=3", "--train.export_every=2"), _data(), LAYOUT)
    meta = json.loads((tmp_path / "r" / "export_epoch2" / "config.json").read_text())
    assert (meta["epoch"], meta["step"]) == (2, 6)
    assert json.loads((tmp_path / "r" / "export" / "config.json").read_text())["epoch"] == 3
    assert sorted(p.name for p in (tmp_path / "r").glob("export*")) == ["export", "export_epoch2"]


def test_export_checkpoint_matches_trainer_export(tmp_path: Path):
    part = train(_cfg(tmp_path / "r"), _data(), LAYOUT, stop_after_epochs=2)
    assert part["stopped_at_epoch"] == 2
    d = export_checkpoint(tmp_path / "r" / "checkpoint.pt", tmp_path / "x")
    meta = json.loads((d / "config.json").read_text())
    assert (meta["epoch"], meta["step"], meta["ema"]) == (2, 6, True)
    ref_dir = part["trainer"].export("export_ref")
    ref, got = load_weights(ref_dir), load_weights(d)
    assert ref.keys() == got.keys()
    for k, v in ref.items():
        assert torch.equal(v, got[k]), k
    with pytest.raises(UserError, match="no checkpoint at .*nope"):  # a one-line CLI error
        export_checkpoint(tmp_path / "nope" / "checkpoint.pt")


def test_cli_rejects_bad_flags(caplog):
    assert main(["--train.nope=1"]) == 2
    assert "train.nope" in caplog.text
    assert main(["--train.epochs=zero"]) == 2
    assert "'zero'" in caplog.text


def test_cuda_graph_option_errors(tmp_path: Path):
    # a CUDA graph needs a CUDA device and excludes torch.compile; each error names the value
    with pytest.raises(ValueError, match="train.cuda_graph"):
        _cfg(tmp_path / "a", "--train.cuda_graph=true", "--device=cpu")
    with pytest.raises(ValueError, match="train.cuda_graph"):
        _cfg(tmp_path / "b", "--train.cuda_graph=true", "--train.compile=true")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs a CUDA device, got device 'cpu'"):
            train(_cfg(tmp_path / "c", "--train.cuda_graph=true"), _data(), LAYOUT)
        assert not (tmp_path / "c" / "checkpoint.pt").exists()


@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step")
def test_captured_step_and_capturable_adamw_on_cpu():
    from hpga_fast.train.captured import CapturedStep, capturable_adamw

    with pytest.raises(ValueError, match="needs CUDA tensors, got device cpu"):
        CapturedStep(lambda b: None, {"x": torch.zeros(4, 2)}, 2, lambda: None)
    # one lr tensor per group, updated in place by LambdaLR (a replayed graph reads it there)
    a, b = torch.nn.Parameter(torch.randn(3)), torch.nn.Parameter(torch.randn(2))
    groups = [{"params": [a], "weight_decay": 0.1}, {"params": [b], "weight_decay": 0.0}]
    opt = capturable_adamw(groups, 1e-3, (0.9, 0.99), torch.device("cpu"))
    lrs = [g["lr"] for g in opt.param_groups]
    assert all(isinstance(x, torch.Tensor) for x in lrs) and lrs[0] is not lrs[1]
    assert [g["weight_decay"] for g in opt.param_groups] == [0.1, 0.0]
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: (s + 1) / 10)
    for _ in range(3):
        sched.step()
    assert all(g["lr"] is x for g, x in zip(opt.param_groups, lrs))
    assert [float(x) for x in lrs] == pytest.approx([4e-4, 4e-4])


def test_cuda_graph_default_resolves_per_setup():
    """train.cuda_graph's default (None) turns the captured step on exactly where it can run:
    one process on a CUDA device without torch.compile; explicit values are kept."""
    from hpga_fast.train.captured import resolve_cuda_graph

    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert resolve_cuda_graph(None, cuda, False, False) is True
    assert resolve_cuda_graph(None, cpu, False, False) is False
    assert resolve_cuda_graph(None, cuda, True, False) is False  # torchrun
    assert resolve_cuda_graph(None, cuda, False, True) is False  # torch.compile
    assert resolve_cuda_graph(False, cuda, False, False) is False
    assert resolve_cuda_graph(True, cpu, False, False) is True  # the trainer then refuses it
    assert load_config(["--train.cuda_graph=false"]).train.cuda_graph is False
    assert load_config([]).train.cuda_graph is None


def test_default_cuda_graph_falls_back_to_eager_steps(tmp_path: Path, caplog):
    """With train.cuda_graph left at its default, a step that cannot be captured is logged and
    redone eagerly, and training goes on; an explicit true keeps the error."""
    from hpga_fast.train.captured import CaptureError
    from hpga_fast.train.trainer import _TB, Trainer

    class Uncapturable:  # what CapturedStep does when its probe step syncs with the host
        calls = 0

        def load(self, idx):
            pass

        def run(self):
            Uncapturable.calls += 1
            raise CaptureError("the training step cannot be captured as a CUDA graph: sync")

    for setting in (None, True):
        cfg = _cfg(tmp_path / str(setting), "--train.epochs=1")
        tr = Trainer(cfg, _data(), LAYOUT)
        tr.cuda_graph, tr.cuda_graph_auto = True, setting is None
        tr._captured = Uncapturable()
        tb = _TB(tmp_path / str(setting), enabled=False)
        if setting is None:
            with caplog.at_level("WARNING"):
                rec = tr.train_epoch(tb)
            assert math.isfinite(rec["loss"]) and tr.step == tr.steps_per_epoch == 3
            assert tr._captured is None and tr.cuda_graph is False
            assert "running eager steps" in caplog.text
        else:
            with pytest.raises(CaptureError):
                tr.train_epoch(tb)
    assert Uncapturable.calls == 2


@pytest.mark.parametrize(
    "flags,fused",
    [
        ([], False),  # one CUDA device: the step is captured, so the per-op kernels
        (["--train.cuda_graph=false"], True),  # eager steps: fused
        (["--train.fused_blocks=true"], True),  # as given
        (["--train.cuda_graph=false", "--train.fused_blocks=false"], False),
    ],
)
def test_fused_blocks_default_follows_the_step(monkeypatch, flags, fused):
    from hpga_fast.train import run

    cfg = load_config(["--device=cpu", *flags])
    # as on one CUDA device, where a captured step is the default (no GPU needed to decide)
    monkeypatch.setattr(run, "resolve_device", lambda name: torch.device("cuda"))
    monkeypatch.setattr(run.ddp, "device_for_rank", lambda d: d)
    assert run._fuses_blocks(cfg) is fused


def test_cpu_threads_default_shares_the_cores_among_local_ranks(monkeypatch):
    from hpga_fast.train import trainer

    monkeypatch.setattr(trainer, "_DEFAULT_THREADS", 8)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert trainer.cpu_threads(3) == 3  # as given
    assert trainer.cpu_threads(0) == 8  # one process: every core
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "3")
    assert trainer.cpu_threads(0) == 2  # torchrun, 3 ranks on this host
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "16")
    assert trainer.cpu_threads(0) == 1  # never none
