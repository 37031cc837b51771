"""Cells files and cells in child processes (``--parallel``, ``--deadline-s``, ``--pack``):
validation before any work, what a call cut short leaves, and the one tar a GPU host returns.
The children here are stand-ins (small Python commands), not training runs."""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import signal
import sys
import tarfile
import time
from operator import attrgetter
from pathlib import Path

import pytest
import yaml

from hpga_fast.experiment import load_grid
from hpga_fast.experiment.cli import RunArgs, _parse, main
from hpga_fast.experiment.grid import CELLS_DIR
from hpga_fast.experiment.parallel import child_command, run_parallel
from hpga_fast.experiment.records import record_path
from hpga_fast.experiment.runner import RunOptions

TINY = ["--train.epochs=1", "--data.synthetic=true", "--train.progress=false"]


def _cells_file(tmp_path: Path, body: dict, name: str = "cells") -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(body, sort_keys=False))
    return p


def _three(tmp_path: Path) -> Path:
    return _cells_file(tmp_path, {
        "data": "data/lift-min.hdf5",
        "flags": TINY,
        "cells": [
            {"name": "a-s0", "preset": "tiny", "seed": 0},
            {"name": "b-s1", "preset": "tiny", "seed": 1, "flags": ["--train.epochs=2"]},
            {"name": "c", "preset": "tiny", "seed": 2},
        ],
    })  # fmt: skip


# ------------------------------------------------------------------------------ cells files
@pytest.mark.parametrize(
    "body,needle",
    [
        ({"data": "d.hdf5", "cells": 3}, "'cells' must be a non-empty list"),
        ({"data": "d.hdf5", "cells": [{"name": "a", "seed": 0}]}, "needs name, preset and seed"),
        (
            {"cells": [{"name": "a", "preset": "tiny", "seed": 0},
                       {"name": "a", "preset": "tiny", "seed": 1}]},
            "'a' appears twice",
        ),  # fmt: skip
        ({"cells": [{"name": "a b", "preset": "tiny", "seed": 0}]}, "invalid cell name 'a b'"),
        ({"cells": [{"name": "a", "preset": "tiny", "seed": -1}]}, "invalid seed -1"),
        ({"cells": [{"name": "a", "preset": "nope", "seed": 0}]}, "'nope'"),
        ({"flags": ["--seed=3"], "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "may not set --seed"),  # fmt: skip
        ({"flags": ["--out-dir=x"], "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "may not set --out_dir"),  # fmt: skip
        ({"flags": ["train.epochs=3"], "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "invalid flag 'train.epochs=3'"),  # fmt: skip
        ({"cells": [{"name": "a", "preset": "tiny", "seed": 0, "flags": ["--train.epochz=1"]}]},
         "train.epochz"),  # fmt: skip
        ({"landed": [], "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "unknown key 'landed'"),  # fmt: skip
        ({"data": "d", "cells": [{"name": "a", "preset": "tiny", "seed": 0, "task": "x"}]},
         "unknown key 'task' in cells[0]"),  # fmt: skip
        # a demo file that is neither there nor generated (only the task's default path is)
        ({"data": "nowhere.hdf5", "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "cell a: demo file 'nowhere.hdf5' not found"),  # fmt: skip
        # validation demos are never generated
        ({"flags": [*TINY, "--data.val_path=nowhere-val.hdf5"],
          "cells": [{"name": "a", "preset": "tiny", "seed": 0}]},
         "cell a: validation demos 'nowhere-val.hdf5' (data.val_path) not found"),  # fmt: skip
    ],
)
def test_bad_cells_file_is_one_line_and_exit_2(tmp_path, caplog, body, needle):
    path = _cells_file(tmp_path, body)
    out = tmp_path / "out.tar"
    with caplog.at_level(logging.ERROR):
        assert main([str(path), f"--pack={out}", f"--runs-dir={tmp_path}/runs"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0] and needle in errors[0], errors
    assert not out.exists() and not (tmp_path / "runs").exists()  # nothing before the checks


def test_rollouts_without_robosuite_refused_before_any_cell(tmp_path, caplog, monkeypatch):
    import hpga_fast.train.data as tdata

    monkeypatch.setattr(tdata, "robosuite_available", lambda: False)
    cells = [{"name": "a", "preset": "tiny", "seed": 0}]
    path = _cells_file(tmp_path, {"flags": TINY, "cells": cells})
    with caplog.at_level(logging.ERROR):
        assert main([str(path), f"--runs-dir={tmp_path}/runs"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "cell a: its 50 rollouts need robosuite" in errors[0], errors
    assert not (tmp_path / "runs").exists()


def test_cells_file_is_a_grid_of_named_runs(tmp_path):
    g = load_grid(_three(tmp_path))
    assert g.name == "cells" and [c.id for c in g.cells] == ["a-s0", "b-s1", "c"]
    a, b, c = g.cells
    assert (b.task, b.network, b.condition, b.seed) == ("lift", "hpga_u", "state", 1)
    # the report's rows: the name without its seed, so that the seeds of a run average
    assert [x.variant.name for x in g.cells] == ["a", "b", "c"]
    argv = g.train_argv(b, "runs/x", device="cpu")
    assert argv == ["--preset=tiny", "--seed=1", "--data.path=data/lift-min.hdf5", *TINY,
                    "--train.epochs=2", "--out_dir=runs/x", "--eval.after_training=false",
                    "--device=cpu"]  # fmt: skip
    cfg = g.config(b, "runs/x")
    assert cfg.train.epochs == 2 and cfg.data.path == "data/lift-min.hdf5"  # later flags win
    assert g.config(a, "runs/x").train.epochs == 1
    assert g.eval.rollouts == 50 and g.eval.open_loop_frames == 96 and g.eval.open_loop_steps == 20


def test_shipped_cells_files_load_by_name():
    sizes = {"fidelity-stack": 12, "fidelity-stack-seeds": 6, "fidelity-lift": 4,
             "fused-block-stack": 2, "fidelity-recipe-stack": 6, "fidelity-final-lift": 6,
             "fidelity-final-can": 6, "fidelity-final-stack": 6,
             "fidelity-final-stack-cpu": 3}  # fmt: skip
    # the generator's default recipe at the default path, validated on demos of another seed
    recipe = {"fidelity-recipe-stack": "val", "fidelity-final-lift": "val-200000",
              "fidelity-final-can": "val-200000", "fidelity-final-stack": "val-200000",
              "fidelity-final-stack-cpu": "val-200000"}  # fmt: skip
    assert {p.stem for p in CELLS_DIR.glob("*.yaml")} == set(sizes)
    for name, n in sizes.items():
        g = load_grid(name)
        assert len(g.cells) == n, name
        for c in g.cells:
            cfg = g.config(c, "r")
            if name.endswith("-cpu"):
                assert cfg.device == "cpu" and cfg.backend == "native", c.id
            else:
                assert cfg.device == "cuda" and cfg.train.cuda_graph is True, c.id
            if name in recipe:
                assert Path(cfg.data.path) == cfg.default_data_path(), c.id
                assert cfg.data.val_path == f"data/{cfg.task}-{recipe[name]}.hdf5", c.id
                continue
            # scripted demos at a path of their own: where the file is missing the cell is
            # refused, not trained on demos generated by the default (MimicGen-style) recipe
            assert cfg.data.path == f"data/{cfg.task}-scripted.hdf5", c.id
            assert Path(cfg.data.path) != cfg.default_data_path(), c.id
            assert cfg.eval.after_training is False, c.id
    # the acceptance cells: the defaults against the U-Net at the paper's epochs, seeds 0-2
    for t, epochs in (("lift", 80), ("can", 90), ("stack", 30)):
        g = load_grid(f"fidelity-final-{t}")
        assert sorted((c.network, c.seed) for c in g.cells) == [
            (n, s) for n in ("hpga_u", "unet") for s in (0, 1, 2)
        ]
        assert all(g.config(c, "r").train.epochs == epochs for c in g.cells), t
    # the CPU copy of the Stack hPGA-U cells: the same run but for the device
    gpu, cpu = load_grid("fidelity-final-stack"), load_grid("fidelity-final-stack-cpu")
    same = ("task", "network", "seed", "data", "diffusion", "model", "train.epochs",
            "train.batch_size", "train.lr", "eval.rollouts")  # fmt: skip
    for c in cpu.cells:
        (twin,) = [g for g in gpu.cells if g.id == c.id]
        a, b = cpu.config(c, "r"), gpu.config(twin, "r")
        for key in same:
            assert attrgetter(key)(a) == attrgetter(key)(b), (c.id, key)
    landed = load_grid("fidelity-stack").cells[0]
    assert landed.id == "stack-hpga_u-landed-s0"
    cfg = load_grid("fidelity-stack").config(landed, "r")
    assert cfg.train.epochs == 30 and cfg.diffusion.latent_norm is False
    assert cfg.model.decoder_identity_init is False


@pytest.mark.parametrize(
    "flags,needle",
    [
        (["--parallel=0"], "--parallel 0"),
        (["--deadline-s=0"], "--deadline-s 0"),
        (["--cell-s=30"], "--cell-s 30.0 needs --deadline-s"),
        (["--pack=out.zip"], "FILE.tar"),
        (["--cells=zz*"], "'zz*'"),
    ],
)
def test_runner_flags_are_checked_first(tmp_path, caplog, flags, needle):
    with caplog.at_level(logging.ERROR):
        assert main([str(_three(tmp_path)), f"--runs-dir={tmp_path}/runs", *flags]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and needle in errors[0], errors
    assert not (tmp_path / "runs").exists()


def test_an_existing_pack_is_not_overwritten(tmp_path, caplog):
    out = tmp_path / "out.tar"
    out.write_bytes(b"earlier results")
    with caplog.at_level(logging.ERROR):
        assert main([str(_three(tmp_path)), f"--pack={out}"]) == 2
    assert "exists" in caplog.text and out.read_bytes() == b"earlier results"


def test_child_command_runs_the_one_cell_with_the_same_options(tmp_path):
    g = load_grid(_three(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec", workers=4,
                      device="cuda", eval_device="cuda", commit="abc123")  # fmt: skip
    cmd = child_command(g, g.cells[1], opts)
    assert cmd[:3] == [sys.executable, "-m", "hpga_fast.experiment"]
    args, grid = _parse(cmd[3:], RunArgs)  # the child reads it back as these options
    assert grid == str(g.path) and args.cells == "b-s1"
    assert (args.runs_dir, args.out_dir) == (str(tmp_path / "runs"), str(tmp_path / "rec"))
    assert (args.workers, args.device, args.eval_device, args.commit) == (4, "cuda", "cuda",
                                                                          "abc123")  # fmt: skip
    # ... in this process, one cell after another: no --parallel, --deadline-s or --pack
    assert (args.parallel, args.deadline_s, args.pack) == (1, None, None)


# ------------------------------------------------------------------------------ children
_QUICK = """
import json, pathlib, sys
rec, run = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
run.mkdir(parents=True); (run / "metrics.jsonl").write_text('{"epoch": 1}\\n')
(run / "checkpoint.pt").write_bytes(b"big")
rec.parent.mkdir(parents=True, exist_ok=True); rec.write_text(json.dumps({"success": 0.5}))
print("quick cell done")
"""
_SLOW = """
import pathlib, subprocess, sys, time
p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
pathlib.Path(sys.argv[1]).write_text(str(p.pid))
print("slow cell started", flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")  # a zombie has ended


def _ends_soon(pid: int, within_s: float = 5.0) -> bool:
    """A signalled process dies when it next runs: on a loaded machine that is not at once."""
    t_end = time.monotonic() + within_s
    while _alive(pid):
        if time.monotonic() > t_end:
            return False
        time.sleep(0.02)
    return True


def test_deadline_ends_running_cells_and_the_tar_holds_what_finished(tmp_path):
    g = load_grid(_three(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    pidf = tmp_path / "grandchild.pid"

    def fake(grid, cell, o):
        if cell.id == "a-s0":
            rec = record_path(o.out_dir, grid.name, cell.id)
            return [sys.executable, "-c", _QUICK, str(rec), str(o.runs_for(grid) / cell.id)]
        return [sys.executable, "-c", _SLOW, str(pidf)]

    out = tmp_path / "OUT"
    out.mkdir()
    t0 = time.monotonic()
    done = run_parallel(g, g.cells[:2], opts, parallel=2, deadline_s=4, tar=out / "x.tar",
                        child_cmd=fake)  # fmt: skip
    assert time.monotonic() - t0 < 20  # the slow cell was ended at the deadline
    assert done["recorded"] == ["a-s0"] and done["cut"] == ["b-s1"]
    assert done["failed"] == ["b-s1"]  # a cut cell counts as failed for the exit code
    assert _ends_soon(int(pidf.read_text()))  # its process group went with it
    assert [p.name for p in out.iterdir()] == ["x.tar"]  # one file in the output folder
    with tarfile.open(out / "x.tar") as tf:
        names = set(tf.getnames())
        status = json.load(tf.extractfile("cells/runs/status.json"))
        log_b = tf.extractfile("cells/runs/b-s1.log").read().decode()
    assert {"cells/a-s0.json", "cells/runs/a-s0/metrics.jsonl", "cells/runs/a-s0.log"} <= names
    assert not any(n.endswith("checkpoint.pt") for n in names)  # small files only
    assert "slow cell started" in log_b
    assert status["cells"]["a-s0"]["state"] == "recorded"
    assert status["cells"]["b-s1"]["state"] == "cut" and status["deadline_s"] == 4

    # the next call: the recorded cell is skipped without a child; too little time: no start
    calls = []

    def never(grid, cell, o):
        calls.append(cell.id)
        return [sys.executable, "-c", "raise SystemExit(3)"]

    done = run_parallel(g, g.cells, opts, parallel=2, deadline_s=5, cell_s=10,
                        tar=out / "y.tar", child_cmd=never)  # fmt: skip
    assert done["skipped"] == ["a-s0"] and done["not_started"] == ["b-s1", "c"] and not calls
    # with time: a child that fails is "failed" with its exit code in the status
    done = run_parallel(g, g.cells[2:], opts, tar=out / "z.tar", child_cmd=never)
    assert done["failed"] == ["c"] and calls == ["c"]
    with tarfile.open(out / "z.tar") as tf:
        assert json.load(tf.extractfile("cells/runs/status.json"))["cells"]["c"]["rc"] == 3


def test_cells_run_several_at_a_time(tmp_path):
    g = load_grid(_three(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    stamps = tmp_path / "stamps"
    stamps.mkdir()
    code = ("import pathlib, sys, time; d = pathlib.Path(sys.argv[1]); "
            "(d / (sys.argv[2] + '.start')).write_text(repr(time.time())); time.sleep(1.5); "
            "(d / (sys.argv[2] + '.end')).write_text(repr(time.time()))")  # fmt: skip

    def fake(grid, cell, o):
        return [sys.executable, "-c", code, str(stamps), cell.id]

    run_parallel(g, g.cells, opts, parallel=3, child_cmd=fake)
    t = {p.name: float(p.read_text()) for p in stamps.iterdir()}
    # all three were running at once: each started before any ended
    assert max(t[f"{c.id}.start"] for c in g.cells) < min(t[f"{c.id}.end"] for c in g.cells)
    assert os.path.isfile(opts.runs_for(g) / "c.log")


@pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="needs robosuite")
def test_a_real_cell_through_a_child_process(tmp_path, monkeypatch):
    """The whole path once: parent -> ``python -m hpga_fast.experiment --cells=ID`` child ->
    train, open-loop fit, one rollout, record -> the tar (tiny U-Net, synthetic demos)."""
    monkeypatch.chdir(tmp_path)
    path = _cells_file(tmp_path, {
        "flags": ["--data.synthetic=true", "--data.synthetic_episodes=1", "--train.epochs=1",
                  "--train.batch_size=8", "--train.max_steps_per_epoch=2",
                  "--train.progress=false", "--train.tensorboard=false", "--task=lift",
                  "--network=unet"],
        "cells": [{"name": "lift-unet-s0", "preset": "tiny", "seed": 0}],
        "eval": {"rollouts": 1, "max_steps": 4, "open_loop_frames": 4, "open_loop_steps": 1},
    })  # fmt: skip
    tar = tmp_path / "OUT" / "cells.tar"
    argv = [str(path), "--workers=1", "--out-dir=rec", "--deadline-s=300", f"--pack={tar}"]
    assert main(argv) == 0
    with tarfile.open(tar) as tf:
        rec = json.load(tf.extractfile("cells/lift-unet-s0.json"))
        names = set(tf.getnames())
    assert rec["cell"] == "lift-unet-s0" and rec["network"] == "unet" and rec["n_rollouts"] == 1
    assert rec["open_loop"]["frames"] == 4 and rec["open_loop"]["action_pos"] > 0
    assert rec["epochs"] == 1 and rec["train_argv"][:2] == ["--preset=tiny", "--seed=0"]
    assert "cells/runs/lift-unet-s0/experiment-eval/open-loop.json" in names
    assert (tmp_path / "rec" / "cells" / "lift-unet-s0.json").is_file()


def test_an_interrupt_ends_the_running_cells_and_still_packs(tmp_path):
    g = load_grid(_three(tmp_path))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")
    pidf = tmp_path / "grandchild.pid"

    def fake(grid, cell, o):
        if cell.id == "a-s0":
            return [sys.executable, "-c", _SLOW, str(pidf)]
        while not pidf.exists():  # the slow cell is running: now Ctrl-C, in the main thread
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1)  # the main thread has ended the running cells: this one must not start
        return [sys.executable, "-c", "import time; time.sleep(120)"]

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_parallel(g, g.cells[:2], opts, parallel=2, tar=tmp_path / "x.tar", child_cmd=fake)
    assert time.monotonic() - t0 < 20 and _ends_soon(int(pidf.read_text()))
    with tarfile.open(tmp_path / "x.tar") as tf:
        status = json.load(tf.extractfile("cells/runs/status.json"))
    assert status["interrupted"] and status["cells"]["a-s0"]["state"] == "cut"
    time.sleep(1.5)  # b's thread has returned by now: its child never started
    assert not (opts.runs_for(g) / "b-s1.log").exists()
