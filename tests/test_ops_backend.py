"""The backend switch: defaults, context manager, env var, clear errors, no silent fallback."""

import pytest
import torch

import hpga_fast
from hpga_fast import ops


def test_default_on_cpu_is_reference(monkeypatch):
    monkeypatch.delenv("HPGA_BACKEND", raising=False)
    assert ops.get_backend(torch.zeros(16)) == "reference"


def test_context_manager_and_restore(monkeypatch):
    monkeypatch.delenv("HPGA_BACKEND", raising=False)
    with hpga_fast.backend("compile"):
        assert ops.get_backend(torch.zeros(16)) == "compile"
        with hpga_fast.backend("reference"):
            assert ops.get_backend() == "reference"
        assert ops.get_backend() == "compile"
    assert ops.get_backend(torch.zeros(16)) == "reference"


def test_env_var(monkeypatch):
    monkeypatch.setenv("HPGA_BACKEND", "compile")
    assert ops.get_backend(torch.zeros(16)) == "compile"
    monkeypatch.setenv("HPGA_BACKEND", "fast")
    with pytest.raises(ValueError, match="'fast'"):
        ops.get_backend()


def test_unknown_backend_names_value():
    with pytest.raises(ValueError, match="'cuda'"):
        with hpga_fast.backend("cuda"):
            pass


def test_triton_without_cuda_or_interpreter_is_an_error(monkeypatch):
    if torch.cuda.is_available():
        pytest.fail("this test checks CPU behaviour; run it on a CPU machine")
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(ops.BackendUnavailable, match="triton"):
        with hpga_fast.backend("triton"):
            pass


def test_compile_backend_matches_reference():
    x, y = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
    ref = ops.geometric_product(x, y)
    with hpga_fast.backend("compile"):
        out = ops.geometric_product(x, y)
    assert torch.allclose(out, ref, atol=1e-5)

