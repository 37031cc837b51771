"""The package's settings read from the environment: the only module of ``hpga_kernels`` that
reads it (``tests/test_repo.py`` checks that), once, at import.

``HPGA_AUTOTUNE`` (``1`` default, ``0``): whether new shapes are autotuned. ``0`` is a quick
start-up: every kernel runs its first config, except the folded equi-linear GEMMs and
weight-gradient reductions (the bilinear's backward ones too), which pick theirs by a shape rule
(`hpga_kernels.equi_linear.rule_config`). With it on, every new shape bucket compiles and times
every config of a kernel, which makes the first steps of a run slow.

``TRITON_INTERPRET`` is Triton's own (``1``: its CPU interpreter); the kernels read it to keep
the interpreter on one small config per kernel (fast CPU tests).
"""

from __future__ import annotations

import os

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
_AUTOTUNE = os.environ.get("HPGA_AUTOTUNE", "1")
if _AUTOTUNE not in ("0", "1"):
    raise ValueError(f"HPGA_AUTOTUNE must be 0 or 1, got {_AUTOTUNE!r}")
AUTOTUNE = _AUTOTUNE == "1"
# one config per kernel: always under the interpreter, and on a GPU under HPGA_AUTOTUNE=0
SINGLE_CONFIG = INTERPRET or not AUTOTUNE
