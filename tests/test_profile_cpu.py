"""``python -m hpga_fast.profile cpu``: rows per backend, the table, a missing GATr refused."""

from __future__ import annotations

import json
import sys

import pytest

from hpga_fast.cli import UserError
from hpga_fast.profile import cpu
from hpga_fast.profile.cli import main


def test_cpu_benchmark_rows_and_table(tmp_path):
    out = tmp_path / "cpu.json"
    rc = main(["cpu", "--gatr=false", "--batch=2", "--tokens=3", "--repeats=2", "--iters=1",
               f"--out={out}"])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    assert list(doc["rows"]) == ["reference", "dense", "native"]
    for row in doc["rows"].values():
        assert row["ms"] > 0 and len(row["ms_rounds"]) == 2
    assert doc["sizes"]["batch"] == 2 and len(doc["loadavg_before"]) == 3
    assert "| ours, `dense` |" in cpu.markdown(doc)


def test_cpu_benchmark_refuses_missing_gatr(monkeypatch):
    for name in ("gatr", "xformers", "xformers.ops"):  # each import -> ImportError; restored after
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(UserError, match="gatr is not importable"):
        cpu._import_gatr()


def test_cpu_benchmark_bad_value_names_it(tmp_path):
    assert main(["cpu", "--repeats=0", f"--out={tmp_path / 'x.json'}"]) == 2
