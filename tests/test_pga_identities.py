"""Algebraic identities, embeddings, shapes and errors, and gradchecks of the reference ops."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hpga_fast import pga
from hpga_fast.pga import layers as L
from hpga_fast.pga import tables

D = torch.float64


def rand(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, 16, dtype=D, generator=g)


def test_associativity():
    x, y, z = rand(50, seed=1), rand(50, seed=2), rand(50, seed=3)
    gp = pga.geometric_product
    assert torch.allclose(gp(gp(x, y), z), gp(x, gp(y, z)), atol=1e-10)


def test_basis_squares_follow_metric():
    for k, m in enumerate(tables.METRIC):
        e = torch.zeros(16, dtype=D)
        e[1 + k] = 1.0
        sq = pga.geometric_product(e, e)
        expected = torch.zeros(16, dtype=D)
        expected[0] = m
        assert torch.equal(sq, expected), k


def test_reverse_and_involution_signs_match_design():
    rev = [1] * 5 + [-1] * 10 + [1]
    inv = [1, -1, -1, -1, -1, 1, 1, 1, 1, 1, 1, -1, -1, -1, -1, 1]
    assert tables.reverse_signs().astype(int).tolist() == rev
    assert tables.involution_signs().astype(int).tolist() == inv


def _random_quats(n, seed):
    return Rotation.random(n, random_state=seed).as_quat()  # scipy: xyzw, as robosuite


def test_rotor_sandwich_matches_scipy_rotation():
    q = _random_quats(64, 0)
    p = np.random.default_rng(1).uniform(-2, 2, (64, 3))
    rotated = Rotation.from_quat(q).apply(p)
    r = pga.embed_rotation(torch.from_numpy(q))
    out = pga.sandwich(r, pga.embed_point(torch.from_numpy(p)))
    assert torch.allclose(out, pga.embed_point(torch.from_numpy(rotated)), atol=1e-6)


def test_translation_sandwich_moves_point():
    t = torch.randn(30, 3, dtype=D)
    p = torch.randn(30, 3, dtype=D)
    out = pga.sandwich(pga.embed_translation(t), pga.embed_point(p))
    assert torch.allclose(pga.extract_point(out), p + t, atol=1e-10)


@pytest.mark.parametrize("shape", [(), (0,), (1,), (7, 3)])
def test_embed_extract_roundtrip(shape):
    p = torch.randn(*shape, 3, dtype=D)
    assert torch.allclose(pga.extract_point(pga.embed_point(p)), p)
    q = torch.nn.functional.normalize(torch.randn(*shape, 4, dtype=D), dim=-1)
    assert torch.allclose(pga.extract_rotation(pga.embed_rotation(q)), q)
    s = torch.randn(shape, dtype=D)
    assert torch.equal(pga.extract_scalar(pga.embed_scalar(s)), s)


def test_embedding_components_match_design():
    mv = pga.embed_point(torch.tensor([1.0, 2.0, 3.0], dtype=D))
    assert mv[14] == 1 and mv[13] == -1 and mv[12] == 2 and mv[11] == -3
    mv = pga.embed_rotation(torch.tensor([0.1, 0.2, 0.3, 0.9], dtype=D))
    assert mv[0] == 0.9 and mv[8] == -0.3 and mv[9] == 0.2 and mv[10] == -0.1
    mv = pga.embed_translation(torch.tensor([2.0, 4.0, 6.0], dtype=D))
    assert mv[0] == 1 and mv[5:8].tolist() == [-1.0, -2.0, -3.0]


def test_extract_point_guards_ideal_points():
    mv = torch.zeros(2, 16, dtype=D)
    mv[:, 13] = 1.0
    assert torch.isfinite(pga.extract_point(mv)).all()


def test_equi_linear_basis_order_and_norm():
    b = tables.equi_linear_basis()
    assert b.shape == (9, 16, 16)
    assert np.allclose(np.linalg.norm(b, axis=(1, 2)), 1.0)
    grades = [{0}, {1, 2, 3, 4}, set(range(5, 11)), set(range(11, 15)), {15}]
    for a, g in enumerate(grades):
        assert set(np.nonzero(np.diag(b[a]))[0]) == g and np.count_nonzero(b[a]) == len(g)
    pairs = [[(1, 0)], [(5, 2), (6, 3), (7, 4)], [(11, 8), (12, 9), (13, 10)], [(15, 14)]]
    for a, pr in zip(range(5, 9), pairs):
        assert sorted(zip(*np.nonzero(b[a]))) == pr


@pytest.mark.parametrize(
    "fn,args",
    [
        (pga.geometric_product, [(3, 16), (3, 15)]),
        (pga.outer_product, [(16,), (4,)]),
        (pga.reverse, [(2, 17)]),
        (pga.dual, [(0,)]),
        (pga.embed_point, [(5, 4)]),
        (pga.embed_rotation, [(3,)]),
        (pga.extract_point, [(3,)]),
    ],
)
def test_wrong_shapes_raise_naming_shape(fn, args):
    tensors = [torch.zeros(*s, dtype=D) for s in args]
    with pytest.raises(ValueError, match=r"got \("):
        fn(*tensors)


def test_equi_linear_wrong_shapes():
    with pytest.raises(ValueError, match=r"\(4, 3, 8\)"):
        pga.equi_linear(torch.zeros(2, 3, 16), torch.zeros(4, 3, 8))
    with pytest.raises(ValueError, match=r"\(2, 5, 16\)"):
        pga.equi_linear(torch.zeros(2, 5, 16), torch.zeros(4, 3, 9))


def _req(*shape, seed):
    return rand(*shape, seed=seed).requires_grad_()


GRADCHECKS = {
    "geometric_product": lambda: (pga.geometric_product, (_req(3, seed=1), _req(3, seed=2))),
    "outer_product": lambda: (pga.outer_product, (_req(3, seed=1), _req(3, seed=2))),
    "join": lambda: (pga.join, (_req(3, seed=1), _req(3, seed=2), _req(3, seed=3))),
    "inner_product": lambda: (pga.inner_product, (_req(3, seed=1), _req(3, seed=2))),
    "dual": lambda: (pga.dual, (_req(2, seed=1),)),
    "reverse": lambda: (pga.reverse, (_req(2, seed=1),)),
    "grade_involution": lambda: (pga.grade_involution, (_req(2, seed=1),)),
    "grade_project": lambda: (lambda x: pga.grade_project(x, 2), (_req(2, seed=1),)),
    "sandwich": lambda: (pga.sandwich, (_req(2, seed=1), _req(2, seed=2))),
    "equi_linear": lambda: (
        pga.equi_linear,
        (
            _req(2, 3, seed=1),
            torch.randn(5, 3, 9, dtype=D, requires_grad=True),
            torch.randn(5, dtype=D, requires_grad=True),
        ),
    ),
    "equi_linear_mixed": lambda: (
        L.equi_linear_mixed,
        (
            _req(2, 3, seed=1),
            torch.randn(2, 4, dtype=D, requires_grad=True),
            torch.randn(5, 3, 9, dtype=D, requires_grad=True),
            torch.randn(5, dtype=D, requires_grad=True),
            torch.randn(5, 4, dtype=D, requires_grad=True),
            torch.randn(6, 3, dtype=D, requires_grad=True),
            torch.randn(6, 4, dtype=D, requires_grad=True),
            torch.randn(6, dtype=D, requires_grad=True),
        ),
    ),
    "equi_layer_norm": lambda: (
        L.equi_layer_norm,
        (_req(2, 3, seed=1), torch.randn(2, 5, dtype=D, requires_grad=True)),
    ),
    "gated_gelu": lambda: (
        L.gated_gelu,
        (_req(2, 3, seed=1), torch.randn(2, 5, dtype=D, requires_grad=True)),
    ),
    "geometric_bilinear": lambda: (
        L.geometric_bilinear,
        (
            _req(2, 3, seed=1),
            torch.randn(2, 4, dtype=D, requires_grad=True),
            torch.randn(8, 3, 9, dtype=D, requires_grad=True),
            _req(2, seed=4),
            torch.randn(8, dtype=D, requires_grad=True),
            torch.randn(8, 4, dtype=D, requires_grad=True),
        ),
    ),
    "geometric_attention": lambda: (
        lambda *a: L.geometric_attention(*a, distance_aware=True, causal=True),
        (
            _req(1, 2, 3, 2, seed=1),
            _req(1, 1, 3, 2, seed=2),
            _req(1, 1, 3, 1, seed=3),
            torch.randn(1, 2, 3, 2, dtype=D, requires_grad=True),
            torch.randn(1, 1, 3, 2, dtype=D, requires_grad=True),
            torch.randn(1, 1, 3, 3, dtype=D, requires_grad=True),
        ),
    ),
    "embed_extract": lambda: (
        lambda p, q: (pga.extract_point(pga.embed_point(p) * 2), pga.embed_rotation(q)),
        (
            torch.randn(3, 3, dtype=D, requires_grad=True),
            torch.randn(3, 4, dtype=D, requires_grad=True),
        ),
    ),
}


@pytest.mark.parametrize("name", sorted(GRADCHECKS))
def test_gradcheck(name):
    fn, args = GRADCHECKS[name]()

    def flat(*a):
        out = fn(*a)
        out = out if isinstance(out, tuple) else (out,)
        return tuple(o for o in out if o is not None)

    assert torch.autograd.gradcheck(flat, args, eps=1e-6, atol=1e-7)
