"""The CPU backends, ``dense`` (hpga_fast.pga.dense) and ``native`` (hpga_fast.pga.native: its
C kernels for the products, the equi-linear layers, the norm and the gated GELU), against the
float64 reference.

Every op in fp32 on fresh random inputs, odd and prime sizes and an empty batch: its outputs and
the gradients of every input and weight (for a random upstream gradient) within 1e-5 relative
error of the reference run in float64. NaN fails the comparison.
"""

from __future__ import annotations

import pytest
import torch

import hpga_fast
from hpga_fast.nn import PGATr
from hpga_fast.pga import dense, native
from hpga_fast.pga import functional as F_
from hpga_fast.pga import layers as L

TOL = 1e-5
# the ops whose forms differ between the two backends run on both (native shares the others)
IMPLS = pytest.mark.parametrize("impl", [dense, native], ids=["dense", "native"])


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (a NaN anywhere gives inf)."""
    a, b = a.detach().double(), b.detach().double()
    if a.numel() == 0:
        return 0.0
    err = (a - b).abs().max()
    if not torch.isfinite(a).all():
        return float("inf")
    return float(err / b.abs().max().clamp_min(1e-30))


def _flat(out):
    if isinstance(out, torch.Tensor):
        return [out]
    return [t for t in out if t is not None]


def _compare(ref_fn, fast_fn, inputs: list, seed: int = 0):
    """Run ``ref_fn`` on float64 copies and ``fast_fn`` on float32 copies of ``inputs`` (None
    kept, ints passed through); compare every output and every floating input's gradient."""
    g = torch.Generator().manual_seed(seed)

    def leaves(dtype):
        return [t.detach().to(dtype).requires_grad_() if isinstance(t, torch.Tensor) else t
                for t in inputs]  # fmt: skip

    r_in, f_in = leaves(torch.float64), leaves(torch.float32)
    r_out, f_out = _flat(ref_fn(*r_in)), _flat(fast_fn(*f_in))
    assert len(r_out) == len(f_out)
    ups = [torch.randn(t.shape, generator=g, dtype=torch.float64) for t in r_out]
    for r, f in zip(r_out, f_out):
        assert f.shape == r.shape and f.dtype == torch.float32
        assert _rel(f, r) < TOL, ("output", _rel(f, r))
    torch.autograd.backward(r_out, ups)
    torch.autograd.backward(f_out, [u.float() for u in ups])
    for i, (r, f) in enumerate(zip(r_in, f_in)):
        if isinstance(r, torch.Tensor):
            assert (r.grad is None) == (f.grad is None), i
            if r.grad is not None:
                assert _rel(f.grad, r.grad) < TOL, ("grad", i, _rel(f.grad, r.grad))


def _t(*shape, seed):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _mv(*shape, seed):
    return _t(*shape, 16, seed=seed)


BATCHES = [(7,), (3, 5), (0,)]
# channels (in, out): the folded GEMM below dense.BY_COMPONENT_MIN_CHANNELS, per component above
CHANNELS = [(5, 3), (17, 19)]


@pytest.mark.parametrize("lead", BATCHES)
@pytest.mark.parametrize("op", ["geometric_product", "outer_product", "inner_product"])
@IMPLS
def test_products(impl, op, lead):
    _compare(getattr(F_, op), getattr(impl, op), [_mv(*lead, seed=1), _mv(*lead, seed=2)])


@IMPLS
def test_product_broadcasts(impl):
    _compare(F_.geometric_product, impl.geometric_product, [_mv(5, 1, seed=1), _mv(1, 3, seed=2)])


@pytest.mark.parametrize("lead", BATCHES)
@IMPLS
def test_join(impl, lead):
    ref = _mv(*lead[:-1], 1, seed=3) if lead[-1] else _mv(0, seed=3)
    _compare(F_.join, impl.join, [_mv(*lead, seed=1), _mv(*lead, seed=2), ref])


@pytest.mark.parametrize("ci,co", CHANNELS)
@pytest.mark.parametrize("lead", [(11,), (2, 3), (0,)])
@pytest.mark.parametrize("bias", [True, False])
@IMPLS
def test_equi_linear(impl, lead, bias, ci, co):
    x, c = _mv(*lead, ci, seed=1), _t(co, ci, 9, seed=2)
    b = _t(co, seed=3) if bias else None
    _compare(F_.equi_linear, impl.equi_linear, [x, c, b])


# (in_s, out_s, which scalar weights, bias, residual)
MIXED = [
    (3, 5, ("s2mv", "mv2s", "s2s"), True, False),
    (3, 5, ("s2mv", "mv2s", "s2s"), True, True),
    (3, 5, ("mv2s", "s2s"), False, True),
    (3, None, ("s2mv",), True, False),
    (None, 2, ("mv2s",), True, False),
    (None, None, (), False, True),
]


@pytest.mark.parametrize("ci,co", CHANNELS)
@pytest.mark.parametrize("n", [13, 0])
@pytest.mark.parametrize("in_s,out_s,ws,bias,residual", MIXED)
@IMPLS
def test_equi_linear_mixed(impl, n, in_s, out_s, ws, bias, residual, ci, co):
    assert min(CHANNELS[1]) >= dense.BY_COMPONENT_MIN_CHANNELS > max(CHANNELS[0])
    x = _mv(n, ci, seed=1)
    s = _t(n, in_s, seed=2) if in_s else None
    c = _t(co, ci, 9, seed=3)
    b = _t(co, seed=4) if bias else None
    w_s2mv = _t(co, in_s, seed=5) if "s2mv" in ws else None
    w_mv2s = _t(out_s, ci, seed=6) if "mv2s" in ws else None
    w_s2s = _t(out_s, in_s, seed=7) if "s2s" in ws else None
    b_s = _t(out_s, seed=8) if (bias and out_s) else None
    r_mv = _mv(n, co, seed=9) if residual else None
    r_s = _t(n, out_s, seed=10) if (residual and out_s) else None

    def call(impl):
        def f(x, s, c, b, w1, w2, w3, bs, rm, rs):
            res = (rm, rs) if rm is not None else None
            return impl(x, s, c, b, w1, w2, w3, bs, residual=res)

        return f

    args = [x, s, c, b, w_s2mv, w_mv2s, w_s2s, b_s, r_mv, r_s]
    _compare(call(L.equi_linear_mixed), call(impl.equi_linear_mixed), args)


@pytest.mark.parametrize("shape", [(7, 3), (2, 5, 1), (0, 3), (293, 17)])
@IMPLS
def test_norm_gelu(impl, shape):
    """(293, 17): enough rows for the native kernels' parallel loops."""
    x, s = _mv(*shape, seed=1), _t(*shape[:-1], 11, seed=2)
    if shape[0]:
        x[0, 0] *= 0.01  # below the clamp: the clamped branch too
    _compare(L.equi_layer_norm, impl.equi_layer_norm, [x, s])
    _compare(L.equi_layer_norm, impl.equi_layer_norm, [x, None])
    _compare(L.gated_gelu, impl.gated_gelu, [x, s])
    _compare(L.gated_gelu, impl.gated_gelu, [x, None])


@IMPLS
def test_norm_with_skip_and_reference(impl):
    x, s = _mv(3, 5, 7, seed=1), _t(3, 5, 2, seed=2)

    def f(impl):
        return lambda x, s: impl(x, s, 0.01, reference=True)

    _compare(f(L.equi_layer_norm_with_skip), f(impl.equi_layer_norm_with_skip), [x, s])


@pytest.mark.parametrize("n", [5, 0])
@pytest.mark.parametrize("scalars", [True, False])
@IMPLS
def test_geometric_bilinear(impl, n, scalars):
    h, ci = 3, 5
    x = _mv(n, 2, ci, seed=1)
    s = _t(n, 2, 7, seed=2) if scalars else None
    ref = _mv(n, 1, seed=3)
    args = [x, s, _t(4 * h, ci, 9, seed=4), ref, _t(4 * h, seed=5),
            _t(4 * h, 7, seed=6) if scalars else None]  # fmt: skip
    _compare(L.geometric_bilinear, impl.geometric_bilinear, args)


ATTN = [  # (B, H, Hk, N, M, C, S, distance_aware, causal)
    (2, 3, 3, 5, 7, 2, 3, True, False),
    (2, 3, 1, 5, 5, 2, 3, True, True),
    (1, 2, 2, 7, 7, 3, None, False, True),
    (0, 2, 2, 3, 3, 2, 3, True, False),
]


@pytest.mark.parametrize("b,h,hk,n,m,c,s,dist,causal", ATTN)
def test_geometric_attention(b, h, hk, n, m, c, s, dist, causal):
    q, k, v = _mv(b, h, n, c, seed=1), _mv(b, hk, m, c, seed=2), _mv(b, hk, m, c + 1, seed=3)
    qs = _t(b, h, n, s, seed=4) if s else None
    ks = _t(b, hk, m, s, seed=5) if s else None
    vs = _t(b, hk, m, 2, seed=6)

    def f(impl):
        return lambda *a: impl(*a, distance_aware=dist, causal=causal)

    _compare(f(L.geometric_attention), f(dense.geometric_attention), [q, k, v, qs, ks, vs])


@pytest.mark.parametrize(
    "lead,hk,dist,causal,scalars",
    [((2,), 3, True, False, True), ((2, 3), 1, True, True, True), ((2,), 3, False, True, False),
     ((0,), 3, True, False, True)],
)  # fmt: skip
@IMPLS
def test_packed_attention(impl, lead, hk, dist, causal, scalars):
    h, c, s, n = 3, 2, 5, 7
    qkv = _mv(*lead, n, (h + 2 * hk) * c, seed=1)
    qkv_s = _t(*lead, n, (h + 2 * hk) * s, seed=2) if scalars else None

    def f(fn):
        return lambda a, b: fn(a, b, h, hk, distance_aware=dist, causal=causal)

    _compare(f(L.packed_geometric_attention), f(impl.packed_geometric_attention), [qkv, qkv_s])


def _block_and_weights(mv_ch=5, s_ch=3, heads=2, multi_query=False):
    from hpga_fast.nn import PGATrBlock

    torch.manual_seed(0)
    blk = PGATrBlock(mv_ch, s_ch, heads, multi_query=multi_query, distance_aware=True)
    with torch.no_grad():  # non-zero biases, so their gradients are checked too
        for p in blk.parameters():
            if p.ndim == 1:
                p.normal_()
    return blk, [None if w is None else w.detach().double() for w in blk.block_weights()]


@pytest.mark.parametrize("n,multi_query,mv_ch", [(7, False, 5), (7, True, 5), (0, False, 5),
                                                 (3, False, 16)])  # fmt: skip
@IMPLS
def test_pgatr_block(impl, n, multi_query, mv_ch):
    """16 channels: the per-component equi-linear inside the block too."""
    blk, weights = _block_and_weights(mv_ch=mv_ch, multi_query=multi_query)
    a = blk.attn

    def f(impl):
        def run(mv, s, *w):
            return impl(mv, s, list(w), a.num_heads, a.kv_heads, True, False, 0.01)

        return run

    mv, s = _mv(n, 11, mv_ch, seed=1) * 0.5, _t(n, 11, 3, seed=2)
    _compare(f(L.pgatr_block), f(impl.pgatr_block), [mv, s, *weights])


@pytest.mark.parametrize("backend", ["dense", "native"])
def test_pgatr_model_matches_float64_reference(backend):
    """A whole P-GATr (two blocks) through the nn modules: the CPU backend in fp32 against
    the reference backend in float64, outputs and every parameter's gradient."""
    torch.manual_seed(0)
    net = PGATr(3, 2, 5, 2, 4, 3, 6, num_heads=2, distance_aware=True)
    ref = PGATr(3, 2, 5, 2, 4, 3, 6, num_heads=2, distance_aware=True).double()
    ref.load_state_dict(net.state_dict())
    mv, s = _mv(3, 13, 3, seed=1), _t(3, 13, 4, seed=2)
    with hpga_fast.backend("reference"):
        r = ref(mv, s)
        (r[0].square().sum() + r[1].square().sum()).backward()
    with hpga_fast.backend(backend):
        f = net(mv.float(), s.float())
        (f[0].square().sum() + f[1].square().sum()).backward()
    for a, b in zip(f, r):
        assert _rel(a, b) < TOL
    for (name, p), q in zip(net.named_parameters(), ref.parameters()):
        assert _rel(p.grad, q.grad) < TOL, name


@IMPLS
def test_cpu_backends_reject_bad_shapes(impl):
    with pytest.raises(ValueError, match=r"\(\.\.\., 16\)"):
        impl.geometric_product(torch.zeros(3, 15), torch.zeros(3, 16))
    with pytest.raises(ValueError, match="coeffs"):
        impl.equi_linear(torch.zeros(2, 4, 16), torch.zeros(3, 5, 9))
    with pytest.raises(ValueError, match="residual"):
        impl.equi_linear_mixed(torch.zeros(2, 4, 16), None, torch.zeros(3, 4, 9),
                                w_mv2s=torch.zeros(2, 4), residual=(torch.zeros(2, 3, 16), None))
