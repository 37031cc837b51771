"""The ``native`` backend's build and its C kernels beyond ``tests/test_dense.py``: float64
kernels against the float64 reference at float64 precision, results independent of the thread
count, the build cache, and clear refusals where no compiler is found."""

from __future__ import annotations

import logging

import pytest
import torch

import hpga_fast
from hpga_fast import ops
from hpga_fast.pga import dense, native, native_lib
from hpga_fast.pga import functional as F_
from hpga_fast.pga import layers as L

TOL64 = 1e-12


def _rel(a, b) -> float:
    a, b = a.detach(), b.detach()
    if not torch.isfinite(a).all():
        return float("inf")
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


def _t(*shape, seed):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _grads(out, inputs, up):
    return torch.autograd.grad(out, inputs, up, allow_unused=True)


@pytest.mark.parametrize("op", ["geometric_product", "outer_product"])
def test_products_in_float64(op):
    x, y = _t(23, 3, 16, seed=1).requires_grad_(), _t(23, 3, 16, seed=2).requires_grad_()
    up = _t(23, 3, 16, seed=3)
    a, b = getattr(native, op)(x, y), getattr(F_, op)(x, y)
    assert _rel(a, b) < TOL64
    for ga, gb in zip(_grads(a, (x, y), up), _grads(b, (x, y), up)):
        assert _rel(ga, gb) < TOL64


def test_bilinear_and_linear_in_float64():
    """The fused pair products (gp and join) and the per-component equi-linear with scalars,
    a residual, and 37 → 4·5 channels (not a multiple of the kernels' blocks of 4)."""
    n, ci, h, si = 13, 37, 5, 3
    x, s = _t(2, n, ci, 16, seed=1), _t(2, n, si, seed=2)
    ref = _t(2, 1, 16, seed=3)
    w = [_t(4 * h, ci, 9, seed=4), _t(4 * h, seed=5), _t(4 * h, si, seed=6)]
    ins = [t.requires_grad_() for t in (x, s, ref, *w)]
    up = _t(2, n, 2 * h, 16, seed=7)
    a = native.geometric_bilinear(x, s, w[0], ref, w[1], w[2])
    b = L.geometric_bilinear(x, s, w[0], ref, w[1], w[2])
    assert _rel(a, b) < TOL64
    for i, (ga, gb) in enumerate(zip(_grads(a, ins, up), _grads(b, ins, up))):
        assert _rel(ga, gb) < TOL64, i
    wm = [_t(6, ci, 9, seed=8), _t(6, seed=9), None, _t(4, ci, seed=10), None, _t(4, seed=11)]
    res = (_t(2, n, 6, 16, seed=12), _t(2, n, 4, seed=13))
    a = native.equi_linear_mixed(x, s, *wm, residual=res)
    b = L.equi_linear_mixed(x, s, *wm, residual=res)
    for u, v in zip(a, b):
        assert _rel(u, v) < TOL64


@pytest.mark.parametrize("hk", [3, 1])
def test_packed_attention_in_float64(hk):
    """The features kernel with distance terms, scalars and multi-query, through SDPA."""
    h, c, sc, n = 3, 2, 5, 7
    qkv = _t(2, n, (h + 2 * hk) * c, 16, seed=1).requires_grad_()
    qs = _t(2, n, (h + 2 * hk) * sc, seed=2).requires_grad_()
    a = native.packed_geometric_attention(qkv, qs, h, hk, distance_aware=True, causal=True)
    b = L.packed_geometric_attention(qkv, qs, h, hk, distance_aware=True, causal=True)
    ups = [_t(*t.shape, seed=3 + i) for i, t in enumerate(b)]
    for u, v in zip(a, b):
        assert _rel(u, v) < TOL64
    for ga, gb in zip(_grads(a, (qkv, qs), ups), _grads(b, (qkv, qs), ups)):
        assert _rel(ga, gb) < TOL64


def test_norm_and_gelu_in_float64():
    """The layer norm (rows below its clamp too) and the gated GELU: outputs and gradients."""
    x = _t(300, 7, 16, seed=1)
    x[:5] *= 0.01  # mean square below eps: the clamped branch's gradient is r g alone
    x.requires_grad_()
    up = _t(300, 7, 16, seed=2)
    for ours, ref in [(native.equi_layer_norm, L.equi_layer_norm),
                      (native.gated_gelu, L.gated_gelu)]:  # fmt: skip
        a, b = ours(x)[0], ref(x)[0]
        assert _rel(a, b) < TOL64
        assert _rel(_grads(a, x, up)[0], _grads(b, x, up)[0]) < TOL64


def test_results_do_not_depend_on_the_thread_count():
    """Each row and each weight-gradient block belongs to one thread: 1 and 2 threads give the
    same bits (rows above the kernels' threshold for a parallel loop)."""
    x = _t(600, 16, 16, seed=1).float().requires_grad_()
    c = _t(20, 16, 9, seed=2).float().requires_grad_()
    up = _t(600, 10, 16, seed=3).float()
    ref = _t(1, 16, seed=4).float()
    saved = torch.get_num_threads()
    outs = []
    try:
        for nt in (1, 2):
            torch.set_num_threads(nt)
            y = native.geometric_bilinear(x, None, c, ref)
            outs.append((y, *_grads(y, (x, c), up)))
    finally:
        torch.set_num_threads(saved)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


@pytest.fixture
def fresh_build(monkeypatch, tmp_path):
    """A build into an empty cache folder; the loaded library and the CPU default are restored
    afterwards."""
    monkeypatch.setenv("HPGA_NATIVE_CACHE", str(tmp_path))
    native_lib._load.cache_clear()
    ops._cpu_default.cache_clear()
    yield tmp_path
    native_lib._load.cache_clear()
    ops._cpu_default.cache_clear()


def test_the_build_is_cached_per_machine(fresh_build):
    assert native_lib.status() is None
    (so,) = fresh_build.glob("native-*.so")
    mtime = so.stat().st_mtime_ns
    native_lib._load.cache_clear()
    assert native_lib.status() is None  # loads the cached file, no rebuild
    assert so.stat().st_mtime_ns == mtime
    assert not list(fresh_build.glob(".native-*"))  # no staged file left behind


def test_no_compiler_refuses_native_and_auto_runs_dense(fresh_build, monkeypatch, caplog):
    monkeypatch.setenv("CC", "no-such-cc")
    monkeypatch.setenv("PATH", str(fresh_build))  # nothing to find there
    monkeypatch.delenv("HPGA_BACKEND", raising=False)
    assert "no C compiler" in native_lib.status()
    with pytest.raises(ops.BackendUnavailable, match="'native' cannot run here: no C compiler"):
        with hpga_fast.backend("native"):
            pass
    with caplog.at_level(logging.WARNING, logger="hpga_fast.ops"):
        assert ops.get_backend(torch.zeros(16)) == "dense"
        assert ops.get_backend(torch.zeros(16)) == "dense"
    assert [r.getMessage() for r in caplog.records].count(
        "the CPU runs the 'dense' backend, about 3x slower than 'native': no C compiler found "
        "(set CC, or install gcc or clang)"
    ) == 1


def test_a_failing_compiler_names_itself(fresh_build, monkeypatch, tmp_path):
    bad = tmp_path / "badcc"
    bad.write_text(
        "#!/bin/sh\necho 'badcc 1.0'\n[ \"$1\" = --version ] || { echo boom >&2; exit 1; }\n"
    )
    bad.chmod(0o755)
    monkeypatch.setenv("CC", str(bad))
    reason = native_lib.status()
    assert reason.startswith("the native kernels did not build or load:") and "boom" in reason
    assert not list(fresh_build.glob("native-*.so"))


def test_other_dtypes_run_the_dense_forms():
    x, y = _t(5, 16, seed=1).to(torch.bfloat16), _t(5, 16, seed=2).to(torch.bfloat16)
    assert torch.equal(native.geometric_product(x, y), dense.geometric_product(x, y))
