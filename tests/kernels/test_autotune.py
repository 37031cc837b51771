"""Autotuner settings shared by every kernel: short per-config benchmarks, bucketed row keys."""

from __future__ import annotations

import importlib

import pytest

rows = importlib.import_module("hpga_kernels._common")
PKG = importlib.import_module("hpga_kernels")


TUNERS = rows.autotuners()


def test_all_kernels_found():
    names = {n.split(".")[0] for n, _ in TUNERS}
    assert {"attention", "equi_linear", "geometric_bilinear", "geometric_product", "join"} <= names
    assert len(TUNERS) >= 15


@pytest.mark.parametrize("name, tuner", TUNERS, ids=[n for n, _ in TUNERS])
def test_short_benchmark_and_bucketed_rows(name, tuner):
    # Triton's default benchmark (25 + 100 ms per config) made the first hPGA-U epoch ~300 s.
    assert tuner._do_bench is rows.tune_bench, name
    # Row counts vary with the batch (and with the hPGA-DP decoder mask every step): an exact
    # row count in the key re-runs the autotuner for every new value.
    # (In attention R and M are one sequence's query and key lengths; the batch is in the grid.)
    forbidden = {"N", "n_rows", "CHUNK"} | (set() if name.startswith("attention.") else {"M"})
    assert not forbidden & set(tuner.keys), (name, tuner.keys)


def test_host_grid_helpers_match_triton():
    """The launchers' plain-Python ``cdiv`` / ``next_pow2`` give triton's results (they replace
    ``triton.cdiv`` / ``triton.next_power_of_2``, which cost microseconds per host call)."""
    import triton
    from hpga_kernels._common import bucket, cdiv, next_pow2

    for a in [0, 1, 2, 3, 15, 16, 17, 127, 128, 129, 4095, 4096, 4097, 65537]:
        assert next_pow2(a) == triton.next_power_of_2(a), a
        assert bucket(a) == triton.next_power_of_2(max(a, 1)), a
        for b in [1, 2, 3, 16, 31, 64, 128, 257]:
            assert cdiv(a, b) == triton.cdiv(a, b) == -(-a // b), (a, b)


def test_autotune_switch_is_checked():
    """``HPGA_AUTOTUNE`` takes 0 or 1; anything else stops the import with the value named."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "HPGA_AUTOTUNE": "yes"}
    res = subprocess.run([sys.executable, "-c", "import hpga_kernels"], capture_output=True,
                         text=True, env=env, timeout=300)  # fmt: skip
    assert res.returncode != 0 and "HPGA_AUTOTUNE must be 0 or 1, got 'yes'" in res.stderr
    config = importlib.import_module("hpga_kernels._config")
    assert config.SINGLE_CONFIG is (config.INTERPRET or os.environ.get("HPGA_AUTOTUNE") == "0")
