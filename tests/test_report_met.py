"""The report's MET column from a `profile model` result (`report --met=FILE`): each network
alone on its card instead of the cells' own, shared-card times."""

from __future__ import annotations

import json
import logging

import pytest
from test_experiment import _tiny_grid

from hpga_fast.experiment import load_grid
from hpga_fast.experiment.cli import main
from hpga_fast.experiment.report import load_clean_met, render


def _profile(tmp_path, entries: dict) -> str:
    p = tmp_path / "model.json"
    p.write_text(json.dumps({"card": "NVIDIA H200", "device_name": "NVIDIA H200",
                             "task": "stack", "networks": entries}))  # fmt: skip
    return str(p)


def _entry(net: str, met: float, backend: str = "triton") -> dict:
    return {"network": net, "backend": backend, "mode": "graph", "met_s": met}


def test_met_column_comes_from_the_profile_file(tmp_path):
    grid = load_grid(_tiny_grid(tmp_path))
    rec = {c.id: {"success": 0.5, "met_s": 9.99, "card": "NVIDIA H100", "epochs": 1}
           for c in grid.cells}  # fmt: skip
    shared = render(grid, rec)
    assert "9.99 (H100)" in shared and "--met=FILE" in shared
    path = _profile(tmp_path, {"unet@none+graph": _entry("unet", 1.05),
                               "hpga_u@triton+graph": _entry("hpga_u", 1.87)})  # fmt: skip
    clean = load_clean_met(path)
    assert clean.met_s == {"unet": 1.05, "hpga_u": 1.87} and clean.task == "stack"
    md = render(grid, rec, clean_met=clean)
    assert "9.99" not in md  # the cells' own times are not shown
    assert "1.05 (H200, alone)" in md and "1.87 (H200, alone)" in md
    assert "`unet@none+graph`" in md and "stack epochs" in md


@pytest.mark.parametrize(
    "entries,needle",
    [
        (None, "no such file"),
        ({"hpga_u@triton+graph": _entry("hpga_u", 1.9),
          "hpga_u@triton-per-op+graph": _entry("hpga_u", 1.4, "triton-per-op")},
         "network 'hpga_u' has several entries"),  # fmt: skip
        ({}, "no entry with a MET"),
    ],
)
def test_bad_met_file_is_one_line_and_exit_2(tmp_path, caplog, entries, needle):
    grid_path = _tiny_grid(tmp_path)
    met = str(tmp_path / "missing.json") if entries is None else _profile(tmp_path, entries)
    with caplog.at_level(logging.ERROR):
        assert main(["report", str(grid_path), f"--met={met}"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and needle in errors[0], errors
