"""Kernel-suite setup: run Triton in its interpreter when there is no CUDA device.

``TRITON_INTERPRET`` must be set before triton is first imported, hence here. When the repo is not
installed, ``kernels/`` is registered as the ``hpga_kernels`` package (pyproject maps it so).
"""

import importlib.util
import os
import pathlib
import sys

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

if importlib.util.find_spec("hpga_kernels") is None:
    _root = pathlib.Path(__file__).resolve().parents[2]
    _spec = importlib.util.spec_from_file_location(
        "hpga_kernels",
        _root / "kernels" / "__init__.py",
        submodule_search_locations=[str(_root / "kernels")],
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["hpga_kernels"] = _mod
    _spec.loader.exec_module(_mod)
