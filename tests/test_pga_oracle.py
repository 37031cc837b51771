"""The algebra against an independent GA library (clifford), used only here, in float64."""

import clifford  # the test extra: an independent GA library
import numpy as np
import pytest
import torch

from hpga_fast import pga
from hpga_fast.pga import tables

LAYOUT, _ = clifford.Cl(3, 0, 1)  # clifford's e1 is the null vector: our e0
VECS = [LAYOUT.blades[f"e{i + 1}"] for i in range(4)]


def _blade_mv(blade):
    mv = LAYOUT.scalar + 0  # the unit scalar
    for v in blade:
        mv = mv * VECS[v]
    return mv


# Column i: clifford coefficients of our basis blade i (built by multiplying basis vectors, so the
# correspondence itself uses no table of ours).
TO_CLIFFORD = np.stack([_blade_mv(b).value for b in tables.BLADES], axis=1)
FROM_CLIFFORD = np.linalg.inv(TO_CLIFFORD)


def to_cf(x: np.ndarray):
    return LAYOUT.MultiVector(TO_CLIFFORD @ x)


def from_cf(mv) -> np.ndarray:
    return FROM_CLIFFORD @ mv.value


def _rand(n, seed):
    return np.random.default_rng(seed).standard_normal((n, 16))


def _max_err(ours, theirs):
    return float(np.max(np.abs(ours - theirs)))


N = 40


def test_mapping_is_signed_permutation():
    assert np.allclose(np.abs(TO_CLIFFORD).sum(0), 1)
    assert np.allclose(np.abs(TO_CLIFFORD).sum(1), 1)


@pytest.mark.parametrize(
    "name,ours,theirs",
    [
        ("geometric_product", pga.geometric_product, lambda a, b: a * b),
        ("outer_product", pga.outer_product, lambda a, b: a ^ b),
    ],
)
def test_bilinear_products(name, ours, theirs):
    x, y = _rand(N, 1), _rand(N, 2)
    out = ours(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    ref = np.stack([from_cf(theirs(to_cf(a), to_cf(b))) for a, b in zip(x, y)])
    assert _max_err(out, ref) < 1e-10, name


def test_reverse():
    x = _rand(N, 3)
    out = pga.reverse(torch.from_numpy(x)).numpy()
    ref = np.stack([from_cf(~to_cf(a)) for a in x])
    assert _max_err(out, ref) < 1e-10


def test_grade_involution_and_projection():
    x = _rand(N, 4)
    out = pga.grade_involution(torch.from_numpy(x)).numpy()
    ref = np.stack([from_cf(to_cf(a).gradeInvol()) for a in x])
    assert _max_err(out, ref) < 1e-10
    for k in range(5):
        out = pga.grade_project(torch.from_numpy(x), k).numpy()
        ref = np.stack([from_cf(to_cf(a)(k)) for a in x])
        assert _max_err(out, ref) < 1e-10


def test_dual_is_complement():
    # Oracle for GATr's dual: the right complement with blade(15-i) ∧ dual-image = e0123 sign.
    x = _rand(N, 5)
    out = pga.dual(torch.from_numpy(x)).numpy()
    pss = _blade_mv((0, 1, 2, 3))
    top = int(np.argmax(np.abs(pss.value)))
    for a, d in zip(x, out):
        for i, b in enumerate(tables.BLADES):
            # blade(15-i) ∧ blade(i) = s_i e0123: the dual moves x's complement coefficient to i
            s = (_blade_mv(tables.BLADES[15 - i]) ^ _blade_mv(b)).value[top] / pss.value[top]
            assert abs(d[i] - s * a[15 - i]) < 1e-10
    expected = [1, -1, 1, -1, 1, 1, -1, 1, 1, -1, 1, -1, 1, -1, 1, 1]
    assert tables.dual_signs().astype(int).tolist() == expected  # DESIGN.md's list


def test_join_matches_regressive_product():
    x, y, r = _rand(N, 6), _rand(N, 7), _rand(N, 8)
    out = pga.join(torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(r)).numpy()
    d = tables.dual_signs()

    def dual_np(a):
        return d * a[::-1]

    ref = np.stack(
        [
            rr[14] * dual_np(from_cf(to_cf(dual_np(a)) ^ to_cf(dual_np(b))))
            for a, b, rr in zip(x, y, r)
        ]
    )
    assert _max_err(out, ref) < 1e-10
    assert len(tables.join_terms()) == 81


def test_inner_product_is_scalar_part_of_reverse_product():
    x, y = _rand(N, 9), _rand(N, 10)
    out = pga.inner_product(torch.from_numpy(x), torch.from_numpy(y)).numpy()[:, 0]
    ref = np.array([(to_cf(a) * ~to_cf(b))(0).value[0] for a, b in zip(x, y)])
    assert _max_err(out, ref) < 1e-10


def test_term_counts():
    gp = tables.product_terms("gp")
    assert len(gp) == 192
    per_out = np.bincount([o for o, *_ in gp], minlength=16)
    has_e0 = np.array([0 in b for b in tables.BLADES])
    assert (per_out[~has_e0] == 8).all() and (per_out[has_e0] == 16).all()
    assert len(tables.product_terms("outer")) == 81
