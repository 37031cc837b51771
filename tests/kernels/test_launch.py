"""The cached launch path (`hpga_kernels._launch`) against Triton's own launch.

On a GPU the cache launches the real compiled kernels: a P-GATr fwd+bwd (every kernel family of
the package but the blade GEMM) and the row-wise ops must give bit-identical outputs and grads with
the cache on and off. On the CPU there is no compiled kernel, so a stand-in for Triton's
``CompiledKernel`` runs each kernel in the interpreter from exactly the positional argument list
the cache hands the launcher: a slot mixed up there changes the numbers, and the comparison fails.
"""

from __future__ import annotations

import inspect

import hpga_kernels
import pytest
import torch
import triton
import triton.language as tl
from hpga_kernels import _launch
from triton.runtime.autotuner import Autotuner

import hpga_fast
from hpga_fast.nn import PGATr

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"


class _InterpretedCompiled:
    """A ``CompiledKernel`` stand-in whose launcher runs the kernel in Triton's interpreter."""

    function = "function"
    packed_metadata = "packed"

    def __init__(self, jit, log):
        self.jit, self.log = jit, log
        self.names = list(inspect.signature(jit.fn).parameters)

    def run(self, g0, g1, g2, stream, function, packed, meta, enter, exit_, *vals):
        assert (stream, function, packed, meta, enter, exit_) == (0, "function", "packed",
                                                                  None, None, None)  # fmt: skip
        assert len(vals) == len(self.names), (self.jit.fn.__name__, len(vals), self.names)
        self.log.append(self.jit.fn.__name__)
        self.jit[(g0, g1, g2)](*vals)


@pytest.fixture
def cached_launch(monkeypatch):
    """The cache switched on (on the CPU with interpreted stand-ins); yields the fast-launch log."""
    log: list[str] = []
    _launch.clear_launch_cache()
    monkeypatch.setattr(_launch, "FAST", True)
    if not CUDA:
        def triton_launch(fn, grid, args, kwargs):
            fn[grid](*args, **kwargs)
            return _InterpretedCompiled(fn.fn if isinstance(fn, Autotuner) else fn, log)

        monkeypatch.setattr(_launch, "_device", lambda: 0)
        monkeypatch.setattr(_launch, "_stream", lambda dev: 0)
        monkeypatch.setattr(_launch, "_triton_launch", triton_launch)
    yield log
    _launch.clear_launch_cache()


def _pgatr_step(net, mv, s):
    net.zero_grad(set_to_none=True)
    out_mv, out_s = net(mv, s)
    (out_mv.square().mean() + out_s.square().mean()).backward()
    return [out_mv.detach(), out_s.detach()] + [p.grad.clone() for p in net.parameters()]


def _assert_same(a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(a, b)):
        assert not torch.isnan(x).any(), i
        assert torch.equal(x, y), (i, float((x - y).abs().max()))


# CPU: odd channel counts and one block, small enough for the interpreter (every kernel of the
# PGATr step still launches; a second block would repeat the first one's launch keys)
# fused: the fused block kernels (the triton default), else the per-op ones; on the CPU the fused
# path at one shape (the interpreter runs its programs one by one)
@pytest.mark.parametrize(
    "batch,tokens,fused",
    [(256, 16, False), (7, 5, False), (256, 16, True), (7, 5, True)] if CUDA
    else [(2, 3, False), (1, 1, False), (1, 1, True)],
)  # fmt: skip
def test_pgatr_step_same_with_cached_launch(cached_launch, monkeypatch, batch, tokens, fused):
    torch.manual_seed(0)
    mv_in, hidden, s_in, s_hidden, blocks = (16, 16, 8, 8, 2) if CUDA else (3, 5, 5, 7, 1)
    net = PGATr(mv_in, mv_in, hidden, blocks, s_in, s_in, s_hidden, num_heads=2).to(DEVICE)
    mv = torch.randn(batch, tokens, mv_in, 16, device=DEVICE)
    s = torch.randn(batch, tokens, s_in, device=DEVICE)
    with hpga_fast.backend("triton"), hpga_fast.ops.fused_blocks(fused):
        monkeypatch.setattr(_launch, "FAST", False)
        want = _pgatr_step(net, mv, s)
        monkeypatch.setattr(_launch, "FAST", True)
        first = _pgatr_step(net, mv, s)  # every key new: Triton's launch, entries recorded
        n_keys = len(_launch._CACHE)
        second = _pgatr_step(net, mv, s)  # every launch from the cache
    _assert_same(want, first)
    _assert_same(want, second)
    # the second step added no key (the fused blocks make 2 launches where ≈ 20 kernels ran)
    assert n_keys > (5 if fused else 10) and len(_launch._CACHE) == n_keys
    assert [k[0] for k, e in _launch._CACHE.items() if e is None] == []  # none fell back
    if not CUDA:
        assert len(cached_launch) >= n_keys  # each key launched from the cache at least once
        block = {"_block_fwd_kernel", "_block_bwd_kernel"} if fused else {
            "_ln_fwd_kernel", "_ln_bwd_kernel"}
        assert block | {"_mm_kernel", "_wgrad_kernel"} <= set(cached_launch)


@pytest.mark.parametrize("op", ["geometric_product", "join", "inner_product", "outer_product"])
@pytest.mark.parametrize("rows", [1, 37])
def test_row_ops_same_with_cached_launch(cached_launch, monkeypatch, op, rows):
    fn = getattr(hpga_kernels, op)
    gen = torch.Generator(device=DEVICE).manual_seed(rows)

    def step():
        x = torch.randn(rows, 3, 16, device=DEVICE, generator=gen, requires_grad=True)
        y = torch.randn(rows, 3, 16, device=DEVICE, generator=gen, requires_grad=True)
        inputs = [x, y]
        if op == "join":  # join(x, y, reference)
            r = torch.randn(rows, 1, 16, device=DEVICE, generator=gen, requires_grad=True)
            inputs.append(r)
        out = fn(*inputs)
        out.backward(torch.randn(out.shape, device=DEVICE, generator=gen))
        return [out.detach()] + [t.grad for t in inputs]

    gen.manual_seed(rows)
    monkeypatch.setattr(_launch, "FAST", False)
    want = [step(), step()]
    gen.manual_seed(rows)
    monkeypatch.setattr(_launch, "FAST", True)
    got = [step(), step()]  # the second from the cache, on fresh tensors
    for w, g in zip(want, got):
        _assert_same(w, g)
    if not CUDA:
        assert cached_launch, "the second call did not launch from the cache"


@triton.jit
def _axpb_kernel(x_ptr, out_ptr, n, alpha, beta, BLOCK: tl.constexpr, SHIFT: tl.constexpr = 0):
    offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    x = tl.load(x_ptr + offs, mask=offs < n)
    tl.store(out_ptr + offs, alpha * x + beta + SHIFT, mask=offs < n)


@pytest.mark.parametrize("n", [1, 37])
def test_keyword_tensors_floats_defaults_and_callable_grid(cached_launch, n):
    # tensors and floats given by keyword change per call under one key; a default constexpr and
    # a grid that reads the meta-parameters come from the entry
    for alpha, beta in [(2.0, 0.5), (-3.0, 1.25), (0.25, -7.0)]:
        x = torch.randn(n, device=DEVICE)
        out = torch.full((n,), float("nan"), device=DEVICE)
        _launch.launch(_axpb_kernel, lambda m: (triton.cdiv(m["n"], m["BLOCK"]),), x,
                       out_ptr=out, n=n, alpha=alpha, beta=beta, BLOCK=16)  # fmt: skip
        torch.testing.assert_close(out, alpha * x + beta, rtol=1e-6, atol=1e-6)
    assert len(_launch._CACHE) == 1 and None not in _launch._CACHE.values()
    if not CUDA:
        assert cached_launch == ["_axpb_kernel", "_axpb_kernel"]


def _t(offset_elems: int, dtype=torch.float32) -> torch.Tensor:
    return torch.zeros(64, dtype=dtype)[offset_elems:]


def test_key_separates_what_triton_specialises_on():
    k = _launch._key_of
    assert k(_t(0)) == k(_t(4)) == (torch.float32, True)  # 16-byte aligned views
    assert k(_t(1)) == (torch.float32, False)  # 4 bytes off
    assert k(_t(0)) != k(_t(0, torch.bfloat16))
    assert k(3) == 3 and k(16) != k(32) and k(None) is None and k("tf32") == "tf32"
    assert k(0.5) == k(2.0) == _launch._FP  # one fp32 kernel for every value


def test_default_switch():
    # under TRITON_INTERPRET=1 (CI) Triton's launch runs every time and nothing is cached; on a GPU
    # the cache is on
    _launch.clear_launch_cache()
    x = torch.randn(5, 16, device=DEVICE, requires_grad=True)
    hpga_kernels.geometric_product(x, x).sum().backward()
    if _launch.INTERPRET:
        assert _launch.FAST is False and _launch._CACHE == {}
    else:
        assert _launch.FAST is True and _launch._CACHE
    _launch.clear_launch_cache()
