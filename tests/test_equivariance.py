"""Every layer and the whole PGATr commute with E(3) (rotations, translations, reflections)."""

import pytest
import torch
from scipy.spatial.transform import Rotation

from hpga_fast import nn as gnn
from hpga_fast import pga
from hpga_fast.pga import layers as L

TOL = {torch.float64: 1e-10, torch.float32: 1e-4}


def _versor(kind: str, seed: int):
    """A unit versor (float64) and whether it is odd."""
    g = torch.Generator().manual_seed(seed)
    if kind == "rotation":
        q = torch.from_numpy(Rotation.random(random_state=seed).as_quat())
        return pga.embed_rotation(q), False
    if kind == "translation":
        return pga.embed_translation(torch.randn(3, generator=g, dtype=torch.float64)), False
    if kind == "reflection":
        n = torch.randn(3, generator=g, dtype=torch.float64)
        n = n / n.norm()
        u = torch.zeros(16, dtype=torch.float64)
        u[2:5] = n
        u[1] = torch.randn(1, generator=g, dtype=torch.float64)  # plane offset along e0
        return u, True
    if kind == "screw_reflection":
        r, _ = _versor("rotation", seed)
        t, _ = _versor("translation", seed + 1)
        m, _ = _versor("reflection", seed + 2)
        return pga.geometric_product(pga.geometric_product(t, r), m), True
    raise AssertionError(kind)


KINDS = ["rotation", "translation", "reflection", "screw_reflection"]


def act(u, odd, x):
    return pga.sandwich(u.to(x.dtype), x, odd=odd)


def _relerr(a, b):
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def _rand_mv(*shape, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, 16, generator=g, dtype=torch.float64).to(dtype)


def test_versors_are_unit_and_act_on_points_as_e3():
    for kind in KINDS:
        u, odd = _versor(kind, 3)
        p = torch.randn(10, 3, dtype=torch.float64)
        q = pga.extract_point(act(u, odd, pga.embed_point(p)))
        d = torch.cdist(p, p)
        assert torch.allclose(torch.cdist(q, q), d, atol=1e-10), kind  # an isometry


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_primitive_ops(kind, dtype):
    u, odd = _versor(kind, 11)
    x, y, r = (_rand_mv(4, 3, dtype=dtype, seed=s) for s in (1, 2, 3))
    tol = TOL[dtype]
    gx, gy, gr = act(u, odd, x), act(u, odd, y), act(u, odd, r)
    assert _relerr(pga.geometric_product(gx, gy), act(u, odd, pga.geometric_product(x, y))) < tol
    assert _relerr(pga.outer_product(gx, gy), act(u, odd, pga.outer_product(x, y))) < tol
    assert _relerr(pga.join(gx, gy, gr), act(u, odd, pga.join(x, y, r))) < tol
    assert _relerr(pga.inner_product(gx, gy), pga.inner_product(x, y)) < tol
    coeffs = torch.randn(5, 3, 9, dtype=dtype)
    assert _relerr(pga.equi_linear(gx, coeffs), act(u, odd, pga.equi_linear(x, coeffs))) < tol
    for fn in (L.equi_layer_norm, L.gated_gelu):
        assert _relerr(fn(gx)[0], act(u, odd, fn(x)[0])) < tol


def _check_module(module, kind, dtype, mv, s, *extra):
    u, odd = _versor(kind, 5)
    module = module.to(dtype)
    out_mv, out_s = module(mv, s, *extra)
    extra_t = [act(u, odd, e) for e in extra]
    t_mv, t_s = module(act(u, odd, mv), s, *extra_t)
    tol = TOL[dtype]
    assert torch.isfinite(out_mv).all()
    assert _relerr(t_mv, act(u, odd, out_mv)) < tol
    if out_s is not None:
        assert _relerr(t_s, out_s) < tol


MODULES = {
    "equi_linear": lambda: (gnn.EquiLinear(5, 7, 3, 4), 5, 3),
    "equi_linear_no_s": lambda: (gnn.EquiLinear(5, 7), 5, None),
    "layer_norm": lambda: (gnn.EquiLayerNorm(), 5, 3),
    "gated_gelu": lambda: (gnn.GatedGELU(), 5, 3),
    "attention": lambda: (gnn.GeometricAttention(6, 4, num_heads=2), 6, 4),
    "attention_mq_daa": lambda: (
        gnn.GeometricAttention(6, 4, num_heads=3, multi_query=True, distance_aware=True),
        6,
        4,
    ),
    "attention_no_s_causal": lambda: (gnn.GeometricAttention(5, None, 1, causal=True), 5, None),
    "block": lambda: (gnn.PGATrBlock(6, 5, num_heads=2, distance_aware=True), 6, 5),
    "pgatr": lambda: (gnn.PGATr(3, 2, 8, 2, in_s_channels=5, out_s_channels=3), 3, 5),
    "pgatr_no_s": lambda: (gnn.PGATr(3, 2, 7, 2, num_heads=1, multi_query=True), 3, None),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules(name, kind, dtype):
    torch.manual_seed(0)
    module, c, sc = MODULES[name]()
    mv = _rand_mv(2, 5, c, dtype=dtype, seed=7)
    s = None if sc is None else torch.randn(2, 5, sc, dtype=torch.float64).to(dtype)
    _check_module(module, kind, dtype, mv, s)


@pytest.mark.parametrize("kind", KINDS)
def test_bilinear_with_transformed_reference(kind):
    torch.manual_seed(0)
    module = gnn.GeometricBilinear(5, 6, 3, 4).double()
    mv = _rand_mv(2, 4, 5, dtype=torch.float64, seed=8)
    ref = gnn.reference_multivector(mv)
    _check_module(module, kind, torch.float64, mv, torch.randn(2, 4, 3, dtype=torch.float64), ref)


@pytest.mark.parametrize("kind", KINDS)
def test_check_can_fail(kind):
    # Negative control: a generic dense linear map on the 16 components is not equivariant, so the
    # same comparison must report a large error.
    u, odd = _versor(kind, 13)
    x = _rand_mv(4, 3, dtype=torch.float64, seed=1)
    w = torch.randn(16, 16, dtype=torch.float64)
    err = _relerr(act(u, odd, x) @ w.T, act(u, odd, x @ w.T))
    assert err > 1e-3
