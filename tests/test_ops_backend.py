"""The backend switch: defaults, context manager, env var, clear errors, no silent fallback."""

import importlib

import pytest
import torch

import hpga_fast
from hpga_fast import ops


def test_default_on_cpu_is_native(monkeypatch):
    """The suite's machines have a C compiler (tests/test_native.py checks the refusal and the
    dense default without one)."""
    monkeypatch.delenv("HPGA_BACKEND", raising=False)
    assert ops.get_backend(torch.zeros(16)) == "native"
    monkeypatch.setenv("HPGA_BACKEND", "auto")
    assert ops.get_backend(torch.zeros(16)) == "native"


def test_context_manager_and_restore(monkeypatch):
    monkeypatch.delenv("HPGA_BACKEND", raising=False)
    with hpga_fast.backend("compile"):
        assert ops.get_backend(torch.zeros(16)) == "compile"
        with hpga_fast.backend("reference"):
            assert ops.get_backend() == "reference"
        assert ops.get_backend() == "compile"
    assert ops.get_backend(torch.zeros(16)) == "native"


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
    # triton and the kernels are imported first under the suite's own TRITON_INTERPRET: imported
    # for the first time with it switched off, they stay in compiled mode for the later tests
    importlib.import_module("hpga_kernels")
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(ops.BackendUnavailable, match="triton"):
        with hpga_fast.backend("triton"):
            pass


@pytest.fixture
def restore_tf32_flags():
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


@pytest.mark.parametrize("mode, want", [("tf32", True), ("ieee", False)])
def test_set_fp32_precision_sets_matmul_and_cudnn_alike(restore_tf32_flags, mode, want):
    # start from torch's mixed defaults (convs TF32, matmuls exact) and the opposite extreme
    for start in ((False, True), (not want, not want)):
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = start
        ops.set_fp32_precision(mode)
        assert torch.backends.cuda.matmul.allow_tf32 is want
        assert torch.backends.cudnn.allow_tf32 is want


def test_set_fp32_precision_torch_leaves_flags(restore_tf32_flags):
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = False, True
    ops.set_fp32_precision("torch")
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == (False, True)


def test_set_fp32_precision_rejects_unknown_mode():
    with pytest.raises(ValueError, match="'fp16'"):
        ops.set_fp32_precision("fp16")
