"""The experiment runner's failures: a cell whose evaluation loses a worker."""

from __future__ import annotations

import logging

from test_experiment import _fake_train, _tiny_grid

from hpga_fast.envs.pool import WorkerDiedError
from hpga_fast.experiment import load_grid
from hpga_fast.experiment.runner import RunOptions, run_grid


def test_a_dead_rollout_worker_fails_its_cell_in_one_line(tmp_path, caplog):
    grid = load_grid(_tiny_grid(tmp_path, eval={"open_loop_frames": 0}))
    opts = RunOptions(runs_dir=tmp_path / "runs", out_dir=tmp_path / "rec")

    def dies(export_dir, **kw):
        raise WorkerDiedError("a rollout worker died (pid 1 killed by SIGKILL)")

    with caplog.at_level(logging.ERROR):
        done = run_grid(grid, grid.cells, opts, _fake_train([]), dies)
    assert done["failed"] == [c.id for c in grid.cells]
    errs = [r for r in caplog.records if r.levelno >= logging.ERROR and "failed:" in r.message]
    assert len(errs) == 2 and all(r.exc_info is None for r in errs)  # no traceback
    assert "pid 1 killed by SIGKILL" in errs[0].getMessage()
