"""Tests of ``python -m hpga_fast.profile ddp`` (hpga_fast.profile.ddp), CPU only.

The pure parts (steady rate, efficiency, curve gaps, the result document and its table) run on
synthetic interval records; option validation runs without launching anything; one end-to-end
run trains the tiny preset on synthetic data with 1 and 2 gloo processes (about 20 s on a
2-core machine), and one launch is made to fail on purpose.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch

from hpga_fast.profile import ddp_plan, ddp_report
from hpga_fast.profile.cli import main as profile_main
from hpga_fast.profile.common import PROFILING


def _records(epochs: dict[int, list[float]], per: int = 10, loss0: float = 1.0) -> list[dict]:
    """Interval records: ``epochs`` maps epoch -> samples/s of its intervals (``per`` steps)."""
    out, step = [], 0
    for ep, rates in epochs.items():
        for sps in rates:
            step += per
            out.append(
                {
                    "epoch": ep,
                    "step": step,
                    "loss": loss0 / step,
                    "samples_per_s": sps,
                    "ms_per_step": 1000.0 * 32 / sps,
                }
            )
    return out


# ------------------------------------------------------------------------------ steady rate
def test_steady_rate_drops_the_first_epoch():
    # First-epoch intervals are absurdly fast/slow: any of them in the median would show.
    recs = _records({1: [1e6, 1e6, 1.0], 2: [100.0, 120.0], 3: [110.0, 90.0, 130.0]})
    r = ddp_report.steady_rate(recs)
    assert r["samples_per_s"] == 110.0  # median of 100, 120, 110, 90, 130
    assert r["ms_per_step"] == pytest.approx(1000.0 * 32 / 110.0)
    assert r["intervals"] == 5 and r["discarded"] == 3


def test_steady_rate_first_epoch_is_the_lowest_epoch_present():
    # e.g. intervals of a resumed run starting at epoch 3: epoch 3 is its warm-up
    recs = [dict(r, epoch=r["epoch"] + 2) for r in _records({1: [1e6], 2: [50.0, 70.0]})]
    r = ddp_report.steady_rate(recs)
    assert r["samples_per_s"] == 60.0 and r["discarded"] == 1


def test_steady_rate_needs_a_second_epoch():
    with pytest.raises(ValueError, match="first epoch"):
        ddp_report.steady_rate(_records({1: [10.0, 20.0]}))
    with pytest.raises(ValueError, match="no interval"):
        ddp_report.steady_rate([])


def test_loss_curve_is_sorted_and_keeps_the_last_record_of_a_step():
    recs = [{"step": 20, "loss": 2.0}, {"step": 10, "loss": 1.0}, {"step": 20, "loss": 3.0}]
    assert ddp_report.loss_curve(recs) == [[10, 1.0], [20, 3.0]]


# ------------------------------------------------------------------------------ curves
def test_compare_curves_uses_shared_steps_only():
    run = [[10, 1.1], [20, 0.9], [30, 0.5]]
    ref = [[10, 1.0], [20, 1.0], [25, 7.0]]
    c = ddp_report.compare_curves(run, ref)
    assert c["matched"] == 2 and c["only_in_run"] == 1 and c["only_in_ref"] == 1
    assert c["mean_abs"] == pytest.approx(0.1) and c["max_abs"] == pytest.approx(0.1)
    assert c["max_rel"] == pytest.approx(0.1) and c["mean_rel"] == pytest.approx(0.1)

    c = ddp_report.compare_curves([[10, 2.0], [20, 1.0]], [[10, 1.0], [20, 1.0]])
    assert c["max_abs"] == pytest.approx(1.0) and c["max_abs_step"] == 10
    assert c["mean_abs"] == pytest.approx(0.5) and c["max_rel"] == pytest.approx(1.0)


def test_compare_curves_without_shared_steps_reports_none():
    c = ddp_report.compare_curves([[5, 1.0]], [[10, 1.0]])
    assert c["matched"] == 0 and c["max_abs"] is None and c["mean_rel"] is None


# ------------------------------------------------------------------------------ result
def _run(ws: int, sps: float, gb: int, curve) -> dict:
    return {
        "world_size": ws,
        "global_batch": gb,
        "samples_per_s": sps,
        "ms_per_step": 1000.0 * gb / sps,
        "curve": curve,
        "omp_threads": 2 // ws,
        "cpu_threads": 2 // ws,
        "wall_s": 1.0,
    }


META = {
    "card": "cpu",
    "device_name": "cpu (2 cores)",
    "torch": torch.__version__,
    "command": "python -m hpga_fast.profile ddp",
    "task": "lift",
    "network": "hpga_u",
    "preset": "tiny",
    "backend": "auto",
    "scaling": "weak",
    "steps": 20,
    "steps_per_epoch": 10,
    "epochs": 2,
    "batch_per_proc": 8,
    "note": "weak note",
}


def test_efficiency_is_against_torchrun_n1_not_the_plain_run():
    ref_curve = [[10, 1.0], [20, 0.8]]
    runs = {
        "plain": _run(1, 200.0, 8, ref_curve),
        "1": _run(1, 100.0, 8, ref_curve),
        "2": _run(2, 180.0, 16, [[10, 1.2], [20, 0.8]]),
    }
    res = ddp_report.build_result(META, runs)
    assert res["runs"]["2"]["efficiency"] == pytest.approx(0.9)  # 180 / (2 * 100), not / 200
    assert res["runs"]["1"]["efficiency"] == pytest.approx(1.0)
    assert res["runs"]["plain"]["efficiency"] is None
    assert res["ddp_overhead_1"] == pytest.approx(0.5)
    assert res["meets_target_2"] is True and res["target_efficiency_2"] == 0.9
    assert set(res["curve_vs_1"]) == {"plain", "2"}
    assert res["curve_vs_1"]["plain"]["max_abs"] == 0.0
    assert res["curve_vs_1"]["2"]["max_abs"] == pytest.approx(0.2)
    assert res["curve_vs_1"]["2"]["max_abs_step"] == 10
    assert res["scaling"] == "weak" and res["card"] == "cpu"
    json.dumps(res)  # serialisable as is

    md = ddp_report.markdown(res)
    rows = [ln for ln in md.splitlines() if ln.startswith("| torchrun") or ln.startswith("| plain")]
    assert len(rows) == 3
    assert "| 2 | 16 | 180 |" in rows[2] and "90.0%" in rows[2] and "0.1000 / 0.2000" in rows[2]
    assert "50.0% slower" in md and "met." in md and "weak note" in md


def test_build_result_needs_the_n1_run_and_reports_a_missed_target():
    with pytest.raises(ValueError, match="N=1"):
        ddp_report.build_result(META, {"2": _run(2, 1.0, 16, [])})
    res = ddp_report.build_result(
        META, {"1": _run(1, 100.0, 8, [[10, 1.0]]), "2": _run(2, 150.0, 16, [[10, 1.0]])}
    )
    assert res["meets_target_2"] is False and res["ddp_overhead_1"] is None
    assert "not met" in ddp_report.markdown(res)


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize("bad", ["0", "1,x", "", " , ", "1.5", "1,2,2", "-1"])
def test_bad_nprocs_is_a_value_error_quoting_the_value(bad):
    with pytest.raises(ValueError) as err:
        ddp_plan.parse_nprocs(bad)
    assert repr(bad) in str(err.value)


def test_nprocs_sorted_with_one_added():
    assert ddp_plan.parse_nprocs("2") == (1, 2)
    assert ddp_plan.parse_nprocs("4, 1,2") == (1, 2, 4)


def test_global_batches_weak_and_strong():
    assert ddp_plan.global_batches((1, 2, 4), 8) == {1: 8, 2: 16, 4: 32}
    assert ddp_plan.global_batches((1, 2, 4), 8, "strong") == {1: 32, 2: 32, 4: 32}
    with pytest.raises(ValueError, match=r"not divisible by N=\[3\]"):
        ddp_plan.global_batches((1, 3, 4), 5, "strong")  # 20 rows over 3 processes
    with pytest.raises(ValueError, match="batch-per-proc"):
        ddp_plan.global_batches((1, 2), 0)
    with pytest.raises(ValueError, match="scaling"):
        ddp_plan.global_batches((1, 2), 8, "medium")


def test_steps_per_epoch_divides_and_leaves_two_epochs():
    assert ddp_plan.steps_per_epoch(500) == 50
    assert ddp_plan.steps_per_epoch(20) == 10
    assert ddp_plan.steps_per_epoch(90) == 45
    assert ddp_plan.steps_per_epoch(37) == 1
    with pytest.raises(ValueError, match="steps"):
        ddp_plan.steps_per_epoch(1)


def test_more_processes_than_gpus_is_a_value_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    for device in ("auto", "cuda"):
        with pytest.raises(ValueError, match=r"asks for 2 processes but only 1 CUDA"):
            ddp_plan.check_devices((1, 2), device)
    assert ddp_plan.check_devices((1,), "auto") == "cuda"
    assert ddp_plan.check_devices((1, 2, 8), "cpu") == "cpu"  # CPU: no device limit


def test_cli_bad_input_exits_2_with_the_value(tmp_path, caplog):
    out = tmp_path / "ddp.json"
    with caplog.at_level(logging.ERROR, logger="hpga_fast.profile"):
        assert profile_main(["ddp", "--nprocs=0,2", f"--out={out}"]) == 2
    assert "'0,2'" in caplog.text
    assert not out.exists()


def test_cli_requires_out():
    assert profile_main(["ddp", "--nprocs=1,2"]) == 2


def test_threads_split_the_cores_on_cpu_only():
    assert ddp_plan.threads_for(1, "cpu", 8) == 8
    assert ddp_plan.threads_for(2, "cpu", 8) == 4
    assert ddp_plan.threads_for(16, "cpu", 8) == 1
    assert ddp_plan.threads_for(2, "cuda", 8) is None


# ------------------------------------------------------------------------------ end to end
def _cli(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "ddp",
        "--preset=tiny",
        "--task=lift",
        "--network=hpga_u",
        "--nprocs=1,2",
        "--steps=20",
        "--batch-per-proc=8",
        "--log-every=5",
        "--device=cpu",
        # CI prepares no data/: 200 synthetic samples hold the 10 global batches of 16 an
        # epoch needs. One torch thread keeps many-core CI hosts from oversubscribing.
        "--extra=--data.synthetic=true --data.synthetic_episodes=2 --cpu_threads=1",
        f"--work-dir={tmp_path / 'work'}",
        f"--out={tmp_path / 'ddp.json'}",
        f"--readme={tmp_path / 'README.md'}",
        *extra,
    ]


def test_end_to_end_one_and_two_processes_on_cpu(tmp_path: Path):
    real_readme = PROFILING / "README.md"
    before = real_readme.read_bytes() if real_readme.exists() else None
    assert profile_main(_cli(tmp_path)) == 0
    res = json.loads((tmp_path / "ddp.json").read_text())
    assert set(res["runs"]) == {"plain", "1", "2"}
    for label, ws, gb in (("plain", 1, 8), ("1", 1, 8), ("2", 2, 16)):
        r = res["runs"][label]
        assert r["world_size"] == ws and r["global_batch"] == gb
        assert r["samples_per_s"] > 0 and r["ms_per_step"] > 0 and r["wall_s"] > 0
        assert [s for s, _ in r["curve"]] == [5, 10, 15, 20]  # 20 steps, one point per 5
        assert r["steady_intervals"] == 2 and r["warmup_intervals"] == 2
        assert r["cpu_threads"] == 1
        assert (Path(r["out_dir"]) / "train.log").exists()
    assert res["runs"]["2"]["efficiency"] > 0 and res["runs"]["1"]["efficiency"] == 1.0
    assert res["curve_vs_1"]["2"]["matched"] == 4
    # Same global batch, seed and data: the plain run's curve is the N=1 curve (float rounding).
    assert res["curve_vs_1"]["plain"]["max_rel"] < 1e-5
    assert res["scaling"] == "weak" and res["steps"] == 20 and res["card"] == "cpu"
    text = (tmp_path / "README.md").read_text()
    assert "<!-- ddp-cpu-x2:start -->" in text and "| torchrun | 2 | 16 |" in text
    after = real_readme.read_bytes() if real_readme.exists() else None
    assert after == before


def test_failed_run_names_n_and_shows_its_log(tmp_path: Path, caplog):
    argv = _cli(tmp_path, "--no-plain", "--extra=--train.no_such_key=1")
    with caplog.at_level(logging.ERROR, logger="hpga_fast.profile"):
        assert profile_main(argv) == 2
    assert "torchrun N=1 failed with exit code" in caplog.text
    assert "no_such_key" in caplog.text  # the trainer's own message, from the log's tail
    assert not (tmp_path / "ddp.json").exists()
