"""Experiment grids: validation, cell ids, run -> kill -> resume -> skip -> report (CPU, tiny).

The end-to-end test trains two tiny cells on synthetic data and evaluates them with one real
robosuite rollout of Lift each (8 steps); the other runner tests use the runner's documented
seams (``train_fn`` / ``eval_fn``) with stand-ins that write what the trainer writes.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from _cli_testing import child_env, one_error, stderr_lines

from hpga_fast.config import PAPER_EPOCHS, load_config
from hpga_fast.experiment import load_grid
from hpga_fast.experiment.cli import main
from hpga_fast.experiment.grid import GRID_DIR
from hpga_fast.experiment.records import load_records, record_path
from hpga_fast.experiment.report import render
from hpga_fast.experiment.runner import CellError, RunOptions, cell_status, run_cell, run_grid

HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None

TINY_SET = {
    "data.synthetic": True,
    "data.synthetic_episodes": 2,
    "train.epochs": 2,
    "train.batch_size": 16,
    "train.max_steps_per_epoch": 3,
    "train.progress": False,
    "train.tensorboard": False,
}


def _grid_file(tmp_path: Path, body: dict, name: str = "tiny2") -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(body, sort_keys=False))
    return p


def _tiny_grid(tmp_path: Path, **extra) -> Path:
    body = {
        "description": "two tiny cells",
        "preset": "tiny",
        "cells": [
            {"task": "lift", "network": "unet"},
            {"task": "lift", "network": "hpga_u", "condition": "6d"},
        ],
        "set": dict(TINY_SET),
        # the open-loop fit needs a real export: on in the end-to-end test only
        "eval": {"rollouts": 1, "max_steps": 8, "open_loop_frames": 0},
    }
    body.update(extra)
    return _grid_file(tmp_path, body)


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "body, needle",
    [
        ({"tasks": ["lift"], "networks": ["unett"]}, "unknown network 'unett'"),
        ({"tasks": ["lifft"], "networks": ["unet"]}, "unknown task 'lifft'"),
        ({"tasks": ["lift"], "networks": ["unet"], "conditions": ["rgb"]}, "condition 'rgb'"),
        (
            {"tasks": ["lift"], "networks": ["unet"], "variants": {"v": {"diffusion.etaa": 1}}},
            "diffusion.etaa",
        ),
        (
            {"tasks": ["lift"], "networks": ["unet"], "sweep": {"diffusion.eta": [0.5, 2.0]}},
            "2.0",
        ),
        ({"tasks": ["lift"], "networks": ["unet"], "set": {"seed": 3}}, "'seed'"),
        ({"tasks": ["lift"], "networks": ["unet"], "epochs": 3}, "unknown key 'epochs'"),
        ({"tasks": ["lift"], "networks": ["unet"], "eval": {"rollouts": 0}}, "eval.rollouts 0"),
        ({"tasks": ["lift"], "networks": ["unet"], "preset": "nope_{task}"}, "'nope_lift'"),
        ({"cells": [{"task": "lift", "network": "unet", "variant": "v9"}]}, "variant 'v9'"),
        ({"cells": [{"task": "lift", "network": "unet"}], "tasks": ["lift"]}, "not both"),
    ],
)
def test_bad_grids_exit_2_with_one_line(tmp_path, caplog, body, needle):
    path = _grid_file(tmp_path, body)
    with caplog.at_level(logging.ERROR):
        assert main([str(path), "--dry-run"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert needle in errors[0], errors[0]


def test_bad_files_and_flags_exit_2(tmp_path, caplog):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("tasks: [lift\n")
    listy = tmp_path / "listy.yaml"
    listy.write_text("- lift\n")
    good = _tiny_grid(tmp_path)
    cases = [
        ([str(tmp_path / "missing.yaml")], "missing.yaml"),
        (["no-such-grid"], "no-such-grid"),
        ([str(bad_yaml)], "not valid YAML"),
        ([str(listy)], "must hold a mapping, got list"),
        ([str(good), "--cells=stack-*"], "'stack-*'"),
        ([str(good), "--device=tpu"], "'tpu'"),
        ([str(good), "--workers=0"], "--workers 0"),
        ([str(good), "--frobnicate"], "--frobnicate"),
        (["report", str(tmp_path / "missing.yaml")], "missing.yaml"),
        ([], "a grid is required"),
    ]
    for argv, needle in cases:
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(argv) == 2, argv
        errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and needle in errors[0], (argv, errors)


# ------------------------------------------------------------------------------ cells
def test_cell_ids_variants_sweeps_and_trainer_flags(tmp_path):
    path = _grid_file(
        tmp_path,
        {
            "tasks": ["stack"],
            "networks": ["hpga_u", "unet"],
            "conditions": ["state", "6d"],
            "seeds": [0, 1],
            "sweep": {"diffusion.eta": [0, 0.05]},
            "set": {"train.epochs": 7, "model.unet.down_dims": [64, 128, 256]},
        },
        name="g",
    )
    g = load_grid(path)
    ids = [c.id for c in g.cells]
    assert len(ids) == 2 * 2 * 2 * 2 == len(set(ids))
    assert ids[:2] == ["stack-hpga_u-state-s0-eta0", "stack-hpga_u-state-s0-eta0.05"]
    assert "stack-unet-6d-s1-eta0.05" in ids
    cell = g.find("stack-unet-6d-s1-eta0.05")
    cfg = g.config(cell, tmp_path / "run", device="cpu")
    assert (cfg.task, cfg.network, cfg.seed, cfg.data.condition) == ("stack", "unet", 1, "6d")
    assert cfg.diffusion.eta == 0.05 and cfg.train.epochs == 7
    assert cfg.model.unet.down_dims == [64, 128, 256]
    assert cfg.out_dir == str(tmp_path / "run") and cfg.device == "cpu"
    assert cfg.eval.after_training is False
    # the recorded command is the trainer's own: its flags rebuild the same config
    assert load_config(g.train_argv(cell, tmp_path / "run", "cpu")).to_dict() == cfg.to_dict()

    explicit = _grid_file(
        tmp_path,
        {
            "variants": {"base": {}, "nomask": {"diffusion.eta_mask": "timestep"}},
            "cells": [
                {
                    "task": "stack",
                    "network": "hpga_u",
                    "seed": [0, 1],
                    "variant": ["base", "nomask"],
                },
                {"task": "stack", "network": ["unet", "mlp_u"], "seed": 2},
            ],
        },
        name="f",
    )
    g2 = load_grid(explicit)
    assert [c.id for c in g2.cells] == [
        "stack-hpga_u-state-s0",
        "stack-hpga_u-state-s0-nomask",
        "stack-hpga_u-state-s1",
        "stack-hpga_u-state-s1-nomask",
        "stack-unet-state-s2",
        "stack-mlp_u-state-s2",
    ]
    assert g2.config(g2.cells[1], "r").diffusion.eta_mask == "timestep"
    assert g2.config(g2.cells[0], "r").diffusion.eta_mask == "denoised"


SHIPPED = ("paper-table", "stack-curve", "eta-sweep", "layout-ablation")


@pytest.fixture(scope="module")
def shipped():
    return {name: load_grid(name) for name in SHIPPED}


def test_override_values_reach_the_trainer_unchanged():
    from hpga_fast.config import parse_cli
    from hpga_fast.experiment.grid import _flag

    for v in ["6d", "[x", "true", "a b", 0.05, 3, None, [64, 128], True]:
        tree, _, _ = parse_cli([_flag("k", v)])
        assert tree["k"] == v and type(tree["k"]) is type(v), (v, tree["k"])


def test_shipped_grids(shipped):
    grids = shipped
    sizes = {
        "paper-table": 5 * 5 * 2,
        "stack-curve": 4,
        "eta-sweep": 2 * 8 * 5,
        "layout-ablation": 6 * 5,
    }
    assert {p.stem for p in GRID_DIR.glob("*.yaml")} == set(sizes)
    for name, n in sizes.items():
        assert len(grids[name].cells) == n, name
        assert grids[name].eval.rollouts == 50
    g = grids["paper-table"]
    for c in g.cells:
        cfg = g.config(c, "r")
        assert cfg.train.epochs == PAPER_EPOCHS[c.task] and cfg.eval.after_training is False
        assert cfg.diffusion.num_inference_steps == 100 and cfg.data.condition == c.condition
    curve = grids["stack-curve"]
    cfg = curve.config(curve.cells[0], "r")
    assert cfg.train.epochs == 100 and cfg.train.export_every == 10
    eta = grids["eta-sweep"]
    assert sorted({g_.variant.as_dict()["diffusion.eta"] for g_ in eta.cells}) == [
        0,
        0.05,
        0.1,
        0.25,
        0.5,
        0.75,
        0.9,
        1.0,
    ]
    assert {c.network for c in grids["layout-ablation"].cells} == {
        "mlp_u",
        "mlp_t",
        "trans_u",
        "trans_t",
        "hpga_u",
        "hpga_t",
    }


def test_dry_run_lists_states_and_estimates(tmp_path, capsys):
    assert (
        main(
            [
                "paper-table",
                "--dry-run",
                "--cells=stack-hpga_u-state-s0,lift-unet-6d-s0",
                f"--runs-dir={tmp_path}/runs",
                f"--out-dir={tmp_path}/rec",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    rows = {ln.split("|")[1].strip(): ln for ln in out.splitlines() if ln.startswith("| ")}
    assert set(rows) == {"cell", "stack-hpga_u-state-s0", "lift-unet-6d-s0"}
    # Stack hPGA-U: 30 epochs × 2.273 s measured MET; 50 rollouts × (30.21 + 2.82) core-s
    cols = [x.strip() for x in rows["stack-hpga_u-state-s0"].split("|")[1:-1]]
    assert cols[1:6] == ["new", "30", "1", "68", f"{50 * (30.21 + 2.82):.0f}"]
    assert "estimates, not measurements" in out


# ------------------------------------------------------------------------------ end to end
class _Killed(BaseException):
    """Stands in for a kill: not an Exception, so the runner does not catch it."""


@pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite not installed")
def test_run_kill_resume_skip_report(tmp_path, monkeypatch):
    from hpga_fast.train import main as train_main
    from hpga_fast.train import train

    monkeypatch.chdir(tmp_path)
    ev = {"rollouts": 1, "max_steps": 8, "open_loop_frames": 8, "open_loop_steps": 2}
    grid = load_grid(_tiny_grid(tmp_path, eval=ev))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", workers=1)
    first, second = grid.cells
    calls = []

    def killed_in_second_cell(argv):
        calls.append(argv)
        if "--network=hpga_u" in argv:  # one epoch (checkpointed), then the "kill"
            train(load_config(argv), stop_after_epochs=1)
            raise _Killed
        return train_main(argv)

    with pytest.raises(_Killed):
        run_grid(grid, grid.cells, opts, train_fn=killed_in_second_cell)
    rec1 = record_path(opts.out_dir, grid.name, first.id)
    assert rec1.is_file() and not record_path(opts.out_dir, grid.name, second.id).exists()
    st = cell_status(grid, second, opts)
    assert st.state == "checkpoint" and st.epochs_done == 1
    md = render(grid, load_records(opts.out_dir, grid.name))
    assert "Still unrun (1): `lift-hpga_u-6d-s0`" in md
    assert "| hPGA-U (6D) | missing [0.96] | missing [4.42] |" in md
    mtime = rec1.stat().st_mtime_ns

    calls.clear()

    def recording_train(argv):
        calls.append(argv)
        return train_main(argv)

    done = run_grid(grid, grid.cells, opts, train_fn=recording_train)
    assert done == {
        "recorded": [second.id],
        "skipped": [first.id],
        "failed": [],
        "not_started": [],
    }
    assert rec1.stat().st_mtime_ns == mtime  # the finished cell was not touched
    assert len(calls) == 1 and calls[0][-1] == "--resume"
    metrics = [json.loads(x) for x in (st.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in metrics] == [1, 2]  # continued, not restarted

    recs = load_records(opts.out_dir, grid.name)
    r2 = recs[second.id]
    assert r2["condition"] == "6d" and r2["config"]["data"]["condition"] == "6d"
    assert r2["eval"]["policy"]["condition"] == "6d"
    assert r2["n_rollouts"] == 1 and len(r2["outcomes"]) == 1 and r2["lengths"][0] <= 8
    assert r2["rollout_seeds"] == [10_000_000]
    assert r2["epochs"] == 2 and r2["met_s"] > 0 and r2["card"] == "cpu"
    assert [i["argv"][-1] for i in r2["command"]["invocations"]] == [
        "--eval.after_training=false",
        "--resume",
    ]
    assert r2["command"]["train"].startswith("python -m hpga_fast.train --preset=tiny")
    assert r2["torch"] and "git_commit" in r2
    # the open-loop column: the real fit of the final export (8 synthetic frames, DDPM-2)
    ol = r2["open_loop"]
    assert ol["frames"] == 8 and ol["steps"] == 2 and ol["data"] == "synthetic"
    for k in ("action_pos", "action_grip", "rot_deg"):
        assert math.isfinite(ol[k]) and ol[k] > 0, (k, ol)
    assert set(ol["no_decoder"]) == {"action_pos", "action_grip", "rot_deg"}  # hPGA-U decodes
    assert "no_decoder" not in recs[first.id]["open_loop"]  # the U-Net has no action decoder

    md = render(grid, recs)
    r1 = recs[first.id]
    met1, met2 = f"{r1['met_s']:.2f} (cpu) [3.12]", f"{r2['met_s']:.2f} (cpu) [4.42]"
    # and the open-loop column: position and rotation error of the fit
    met1 += f" | {r1['open_loop']['action_pos']:.4f} m, {r1['open_loop']['rot_deg']:.1f}°"
    met2 += f" | {r2['open_loop']['action_pos']:.4f} m, {r2['open_loop']['rot_deg']:.1f}°"
    assert f"| U-Net (State) | {r1['success']:.2f} @2ep [0.54] | {met1} |" in md
    assert f"| hPGA-U (6D) | {r2['success']:.2f} @2ep [0.96] | {met2} |" in md
    assert "Every cell of the grid is recorded." in md

    # a third run finds everything recorded and trains nothing
    calls.clear()
    done = run_grid(grid, grid.cells, opts, train_fn=recording_train)
    assert done["skipped"] == [first.id, second.id] and not calls


def test_skipped_record_with_other_flags_is_warned(tmp_path, caplog):
    grid = load_grid(_tiny_grid(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    cell = grid.cells[0]
    assert run_cell(grid, cell, opts, _fake_train([]), _fake_eval([])) == "recorded"
    with caplog.at_level(logging.WARNING):
        assert run_cell(grid, cell, opts, _fake_train([]), _fake_eval([])) == "skipped"
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    changed = load_grid(_tiny_grid(tmp_path, set=dict(TINY_SET, **{"train.lr": 0.01})))
    moved = RunOptions(runs_dir=tmp_path / "elsewhere", out_dir=opts.out_dir, device="cpu")
    with caplog.at_level(logging.WARNING):
        assert run_cell(grid, cell, moved, _fake_train([]), _fake_eval([])) == "skipped"
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert run_cell(changed, cell, opts, _fake_train([]), _fake_eval([])) == "skipped"
    warns = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warns) == 1 and "other trainer flags" in warns[0]


# ------------------------------------------------------------------------------ seams
def _fake_train(calls: list):
    """Writes what the trainer writes (config, metrics, summary, exports) without training."""

    def fn(argv):
        calls.append(list(argv))
        cfg = load_config(argv)
        d = Path(cfg.out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / "config.yaml").write_text(cfg.to_yaml())
        n = cfg.train.epochs
        (d / "metrics.jsonl").write_text(
            "".join(
                json.dumps({"epoch": e, "met_s": 0.5 + e, "epoch_wall_s": 1.0}) + "\n"
                for e in range(1, n + 1)
            )
        )
        for e in range(1, n):
            if cfg.train.export_every and e % cfg.train.export_every == 0:
                (d / f"export_epoch{e}").mkdir(exist_ok=True)
                (d / f"export_epoch{e}" / "config.json").write_text(json.dumps({"epoch": e}))
        (d / "export").mkdir(exist_ok=True)
        (d / "export" / "config.json").write_text(json.dumps({"epoch": n}))
        (d / "summary.json").write_text(json.dumps({"epochs": n, "device": "cpu"}))
        return 0

    return fn


def _fake_eval(calls: list, fail_on: str | None = None):
    def fn(export_dir, **kw):
        calls.append((Path(export_dir).name, kw))
        if fail_on and Path(export_dir).name == fail_on:
            raise _Killed
        epoch = json.loads((Path(export_dir) / "config.json").read_text())["epoch"]
        n = kw["rollouts"]
        outs = [{"seed": 10_000_000 + i, "success": i < epoch, "length": 5} for i in range(n)]
        return {
            "success_rate": sum(o["success"] for o in outs) / n,
            "n_rollouts": n,
            "outcomes": outs,
            "policy": {"sampler": kw["sampler"], "inference_steps": kw["steps"]},
        }

    return fn


def test_partial_foreign_and_changed_run_dirs(tmp_path):
    grid = load_grid(_tiny_grid(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    cell = grid.cells[0]
    run_dir = opts.runs_for(grid) / cell.id
    tcalls, ecalls = [], []
    # killed before its first checkpoint: this runner's folder without checkpoint.pt
    run_dir.mkdir(parents=True)
    (run_dir / "stale.txt").write_text("half a run")
    argv = grid.train_argv(cell, run_dir)
    marker = run_dir.with_name(run_dir.name + ".cell.json")
    marker.write_text(json.dumps({"cell": cell.id, "train_argv": argv, "invocations": []}))
    assert cell_status(grid, cell, opts).state == "partial"
    assert run_cell(grid, cell, opts, _fake_train(tcalls), _fake_eval(ecalls)) == "recorded"
    assert not (run_dir / "stale.txt").exists() and tcalls == [argv]  # fresh, no --resume

    # a folder this runner did not make is never touched
    other = grid.cells[1]
    odir = opts.runs_for(grid) / other.id
    odir.mkdir()
    (odir / "checkpoint.pt").write_text("someone else's")
    with pytest.raises(CellError, match="not made by this runner"):
        run_cell(grid, other, opts, _fake_train(tcalls), _fake_eval(ecalls))
    assert (odir / "checkpoint.pt").read_text() == "someone else's"

    # a run folder started with other trainer flags is refused, not mixed
    (odir / "checkpoint.pt").unlink()
    odir.with_name(odir.name + ".cell.json").write_text(
        json.dumps(
            {"cell": other.id, "train_argv": ["--preset=tiny", "--seed=9"], "invocations": []}
        )
    )
    with pytest.raises(CellError, match="other trainer flags"):
        run_cell(grid, other, opts, _fake_train(tcalls), _fake_eval(ecalls))


def test_missing_demos_generated_with_seed_0_by_the_trainers_loader(tmp_path, monkeypatch):
    import hpga_fast.train

    data = tmp_path / "lift.hdf5"
    body = {
        "preset": "tiny",
        "cells": [{"task": "lift", "network": "unet", "condition": "6d", "seed": 2}],
        "set": {"data.path": str(data), "train.epochs": 1},
        "eval": {"rollouts": 1},
    }
    grid = load_grid(_grid_file(tmp_path, body))
    seen = []

    def fake_loader(cfg):
        seen.append((cfg.seed, cfg.data.condition, cfg.resolved_data_path()))
        data.write_bytes(b"demos")
        return None, None

    monkeypatch.setattr(hpga_fast.train, "load_training_tensors", fake_loader)
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    tcalls = []
    assert run_cell(grid, grid.cells[0], opts, _fake_train(tcalls), _fake_eval([])) == "recorded"
    assert seen == [(0, "state", data)] and "--seed=2" in tcalls[0]
    rec = json.loads(record_path(opts.out_dir, grid.name, grid.cells[0].id).read_text())
    assert rec["data"] == {
        "path": str(data),
        "sha256": hashlib.sha256(b"demos").hexdigest(),
        "generated_here": True,
    }


def test_open_loop_column_is_cached_and_a_failed_fit_does_not_cost_the_rollouts(tmp_path):
    grid = load_grid(_tiny_grid(tmp_path, eval={"rollouts": 2, "open_loop_frames": 5}))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", eval_device="cpu")
    first, second = grid.cells
    fits = []

    def fit(export_dir, **kw):
        fits.append((Path(export_dir).name, kw))
        if "hpga_u" in str(export_dir):
            raise RuntimeError("Expected a 'cuda' device type for generator\nmore")
        return {"action_pos": 0.01, "frames": kw["frames"]}

    ecalls = []
    assert run_cell(grid, first, opts, _fake_train([]), _fake_eval(ecalls), fit) == "recorded"
    assert fits == [("export", {"frames": 5, "steps": 20, "device": "cpu"})]
    rec = json.loads(record_path(opts.out_dir, grid.name, first.id).read_text())
    assert rec["open_loop"] == {"action_pos": 0.01, "frames": 5}
    cached = opts.runs_for(grid) / first.id / "experiment-eval" / "open-loop.json"
    assert json.loads(cached.read_text())["result"] == rec["open_loop"]
    # a failed fit is one line in the record, and the cell is still rolled out and recorded
    assert run_cell(grid, second, opts, _fake_train([]), _fake_eval(ecalls), fit) == "recorded"
    rec2 = json.loads(record_path(opts.out_dir, grid.name, second.id).read_text())
    msg = "RuntimeError: Expected a 'cuda' device type for generator"
    assert rec2["open_loop"] == {"error": msg}  # its first line
    assert len(ecalls) == 2 and rec2["n_rollouts"] == 2
    # the cached fit is reused: the record removed, the cell is re-recorded without a new fit
    record_path(opts.out_dir, grid.name, first.id).unlink()
    fits.clear()
    assert run_cell(grid, first, opts, _fake_train([]), _fake_eval(ecalls), fit) == "recorded"
    assert not fits
    assert "open_loop_val" not in rec  # no held-out demos, no held-out fit


def test_cells_with_validation_demos_are_fitted_on_them_too(tmp_path):
    body = {"rollouts": 2, "open_loop_frames": 5}
    grid = load_grid(_tiny_grid(tmp_path, set={**TINY_SET, "data.val_path": "v.hdf5"}, eval=body))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", eval_device="cpu")
    fits = []

    def fit(export_dir, **kw):
        fits.append(kw)
        return {"action_pos": 0.02 if "data_path" in kw else 0.01}

    cell = grid.cells[0]
    assert run_cell(grid, cell, opts, _fake_train([]), _fake_eval([]), fit) == "recorded"
    base = {"frames": 5, "steps": 20, "device": "cpu"}
    assert fits == [base, {**base, "data_path": "v.hdf5"}]
    rec = json.loads(record_path(opts.out_dir, grid.name, cell.id).read_text())
    assert rec["open_loop"] == {"action_pos": 0.01}
    assert rec["open_loop_val"] == {"action_pos": 0.02}
    held_out = opts.runs_for(grid) / cell.id / "experiment-eval" / "open-loop-val.json"
    assert json.loads(held_out.read_text())["settings"] == fits[1]


def test_curve_and_evaluation_resume(tmp_path):
    path = _tiny_grid(
        tmp_path,
        eval={"rollouts": 4, "curve_every": 1, "curve_sampler": "ddpm", "curve_steps": 3},
    )
    grid = load_grid(path)
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", workers=3)
    cell = grid.cells[0]
    tcalls, ecalls = [], []
    # killed during the second evaluation: training and the first evaluation are kept
    with pytest.raises(_Killed):
        run_cell(grid, cell, opts, _fake_train(tcalls), _fake_eval(ecalls, "export_epoch1"))
    assert cell_status(grid, cell, opts).state == "trained"
    assert [(e[0], e[1]["steps"]) for e in ecalls] == [("export", None), ("export_epoch1", 3)]
    ecalls.clear()
    assert run_cell(grid, cell, opts, _fake_train(tcalls), _fake_eval(ecalls)) == "recorded"
    assert len(tcalls) == 1  # not trained again
    assert [(e[0], e[1]["steps"]) for e in ecalls] == [("export_epoch1", 3), ("export", 3)]
    assert all(e[1]["workers"] == 3 and e[1]["rollouts"] == 4 for e in ecalls)
    assert "--train.export_every=1" in tcalls[0]
    rec = json.loads(record_path(opts.out_dir, grid.name, cell.id).read_text())
    assert rec["success"] == 0.5 and rec["outcomes"] == [True, True, False, False]
    assert [(p["epoch"], p["success"], p["steps"]) for p in rec["curve"]] == [
        (1, 0.25, 3),
        (2, 0.5, 3),
    ]
    assert rec["met_s"] == pytest.approx(2.0) and rec["met_median_s"] == pytest.approx(2.0)
    assert rec["met_first_epoch_s"] == pytest.approx(1.5)
    md = render(grid, load_records(opts.out_dir, grid.name), plots=tmp_path / "plots")
    assert "| U-Net (State) | 0.25 | 0.50 |" in md  # the curve
    assert "| U-Net (State) | 0.50 @2ep [0.54] | 2.00 (cpu) [3.12] |" in md
    assert (tmp_path / "plots" / "tiny2-lift-curve.png").stat().st_size > 1000


# ------------------------------------------------------------------------------ report
# the report's tables from records: tests/test_experiment_report.py


def test_report_cli_writes_readme_block_in_place(tmp_path, capsys):
    path = _tiny_grid(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text("# Results\n\nkept above\n")
    assert main(["report", str(path), f"--readme={readme}", f"--out-dir={tmp_path}/rec"]) == 0
    text = readme.read_text()
    assert text.startswith("# Results\n\nkept above\n")
    assert text.count("<!-- experiment:tiny2:start -->") == 1 and "missing [0.54]" in text
    readme.write_text(text + "\nkept below\n")
    g = load_grid(path)
    rec = {"cell": g.cells[0].id, "success": 0.5, "met_s": 2.0, "card": "cpu"}
    (tmp_path / "rec" / "tiny2").mkdir(parents=True)
    (tmp_path / "rec" / "tiny2" / f"{g.cells[0].id}.json").write_text(json.dumps(rec))
    assert main(["report", str(path), f"--readme={readme}", f"--out-dir={tmp_path}/rec"]) == 0
    text = readme.read_text()
    assert text.count("<!-- experiment:tiny2:start -->") == 1 and text.endswith("kept below\n")
    assert "| U-Net (State) | 0.50 [0.54] | 2.00 (cpu) [3.12] |" in text
    assert main(["report", str(path), f"--out-dir={tmp_path}/rec"]) == 0
    assert "| U-Net (State) | 0.50 [0.54] |" in capsys.readouterr().out


def _report_with_a_met_record(tmp_path: Path) -> Path:
    """A grid with one recorded cell (its MET is plotted on the page, so --html draws)."""
    path = _tiny_grid(tmp_path)
    g = load_grid(path)
    rec = {"cell": g.cells[0].id, "success": 0.5, "met_s": 2.0, "card": "cpu"}
    (tmp_path / "rec" / "tiny2").mkdir(parents=True)
    (tmp_path / "rec" / "tiny2" / f"{g.cells[0].id}.json").write_text(json.dumps(rec))
    return path


def test_report_plots_without_matplotlib_exit_2_with_one_line(tmp_path, caplog, monkeypatch):
    """The main job's install (.[sim,log]) has no matplotlib: --html and --plots name the
    extra that carries it in one line, exit 2, and write nothing."""
    path = _report_with_a_met_record(tmp_path)
    site, plots = tmp_path / "site", tmp_path / "plots"
    cmd = (
        "import sys; sys.modules['matplotlib'] = None; "  # what a missing package looks like
        "from hpga_fast.experiment.cli import main; "
        f"sys.exit(main(['report', {str(path)!r}, '--html={site}', '--out-dir={tmp_path}/rec']))"
    )
    res = subprocess.run([sys.executable, "-c", cmd], capture_output=True, text=True,
                         cwd=tmp_path, env=child_env(), timeout=120)  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = stderr_lines(res.stderr)
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].endswith(
        "ERROR hpga_fast.experiment: --html: the report's plots need matplotlib "
        "(pip install -e '.[plot]')"
    ), lines
    assert not site.exists()

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with caplog.at_level(logging.ERROR):
        assert main(["report", str(path), f"--plots={plots}", f"--out-dir={tmp_path}/rec"]) == 2
    one_error(caplog, "--plots: the report's plots need matplotlib", "'.[plot]'")
    assert not plots.exists()
    caplog.clear()  # the markdown alone needs no matplotlib
    assert main(["report", str(path), f"--out-dir={tmp_path}/rec"]) == 0
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_video_keeps_one_success_and_one_failure_per_cell(tmp_path):
    """--video=N: the final evaluation films its first N rollouts, and one success and one
    failure video of them land beside the records, where the results page finds them."""
    from hpga_fast.experiment.html import cell_videos

    ev = {"rollouts": 6, "max_steps": 8, "open_loop_frames": 0}
    grid = load_grid(_tiny_grid(tmp_path, eval=ev))
    n = grid.eval.rollouts  # the fake's first `epochs` rollouts succeed, the rest fail
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", video=n)
    cell = grid.cells[0]
    plain, calls = _fake_eval([]), []

    def filming(export_dir, **kw):
        calls.append(kw)
        res = plain(export_dir, **kw)
        vdir = Path(kw["video_dir"])
        vdir.mkdir(parents=True, exist_ok=True)
        for o in res["outcomes"][: kw["video"]]:
            o["video"] = f"seed{o['seed']}_{'success' if o['success'] else 'failure'}.mp4"
            (vdir / o["video"]).write_bytes(o["video"].encode())
        return dict(res, video_dir=str(vdir))

    assert run_cell(grid, cell, opts, _fake_train([]), filming) == "recorded"
    assert [c["video"] for c in calls] == [n]
    kept = cell_videos(opts.out_dir, grid.name, cell.id)
    assert set(kept) == {"success", "failure"}
    assert kept["success"].read_bytes().endswith(b"success.mp4")
    assert kept["failure"].read_bytes().endswith(b"failure.mp4")
    # the cached evaluation's settings do not include the filming (outcomes are the same)
    cached = json.loads((opts.runs_for(grid) / cell.id / "experiment-eval" / "final.json")
                        .read_text())
    assert "video" not in cached["settings"]

