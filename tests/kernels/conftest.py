"""Kernel-suite setup: run Triton in its interpreter when there is no GPU, and make the ``kernels``
folder importable as ``hpga_kernels`` from a source checkout that was not pip-installed."""

import importlib.util
import os
import pathlib
import sys

import torch

if not torch.cuda.is_available():
    # Must be set before triton is first imported.
    os.environ.setdefault("TRITON_INTERPRET", "1")

try:
    import hpga_kernels  # noqa: F401
except ImportError:
    _root = pathlib.Path(__file__).resolve().parents[2] / "kernels"
    _spec = importlib.util.spec_from_file_location(
        "hpga_kernels", _root / "__init__.py", submodule_search_locations=[str(_root)]
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["hpga_kernels"] = _mod
    _spec.loader.exec_module(_mod)
