"""Blade tables of the projective geometric algebra G(3,0,1), derived from first principles.

Every table here is computed from the basis-blade list and the metric (e0² = 0, e1² = e2² = e3² = 1)
by multiplying basis vectors and counting transpositions; nothing is typed in by hand. The blade
order matches GATr v1.4 so that its data and checkpoints map one to one.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

# Blade order, index 0..15: 1, e0, e1, e2, e3, e01, e02, e03, e12, e13, e23, e012, e013, e023,
# e123, e0123. Each blade is the sorted tuple of its basis-vector indices.
BLADES: tuple[tuple[int, ...], ...] = (
    (),
    (0,), (1,), (2,), (3,),
    (0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3),
    (0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3),
    (0, 1, 2, 3),
)  # fmt: skip
METRIC: tuple[int, ...] = (0, 1, 1, 1)
NUM_COMPONENTS = 16
BLADE_INDEX = {b: i for i, b in enumerate(BLADES)}
GRADES = np.array([len(b) for b in BLADES], dtype=np.int64)


def _blade_product(a: tuple[int, ...], b: tuple[int, ...], outer: bool = False):
    """Product of two basis blades: (sign, blade) or (0, None) when it vanishes.

    The concatenated vector list is bubble-sorted (each swap of distinct vectors flips the sign),
    then equal neighbours contract by the metric. With ``outer`` any shared vector kills the term.
    """
    if outer and set(a) & set(b):
        return 0, None
    vecs = list(a) + list(b)
    sign = 1
    for i in range(len(vecs)):
        for j in range(len(vecs) - 1 - i):
            if vecs[j] > vecs[j + 1]:
                vecs[j], vecs[j + 1] = vecs[j + 1], vecs[j]
                sign = -sign
    out: list[int] = []
    for v in vecs:
        if out and out[-1] == v:
            out.pop()
            sign *= METRIC[v]
        else:
            out.append(v)
    if sign == 0:
        return 0, None
    return sign, tuple(out)


@functools.cache
def product_terms(kind: str) -> tuple[tuple[int, int, int, int], ...]:
    """Non-zero terms ``(out, left, right, sign)`` of the geometric ('gp') or outer product.

    ``product(x, y)[out] = Σ sign · x[left] · y[right]`` over the returned terms.
    """
    if kind not in ("gp", "outer"):
        raise ValueError(f"kind must be 'gp' or 'outer', got {kind!r}")
    terms = []
    for (i, a), (j, b) in itertools.product(enumerate(BLADES), repeat=2):
        sign, blade = _blade_product(a, b, outer=kind == "outer")
        if sign:
            terms.append((BLADE_INDEX[blade], i, j, sign))
    terms.sort()
    return tuple(terms)


@functools.cache
def dense_table(kind: str) -> np.ndarray:
    """Dense (16, 16, 16) table ``T[out, left, right]`` of the 'gp' or 'outer' product."""
    table = np.zeros((16, 16, 16), dtype=np.float64)
    for o, i, j, s in product_terms(kind):
        table[o, i, j] = s
    return table


@functools.cache
def dual_signs() -> np.ndarray:
    """Signs s with ``dual(x)[i] = s[i] · x[15 − i]``.

    s[i] is the sign of ``blade[15 − i] ∧ blade[i]`` relative to the pseudoscalar e0123: the dual
    maps the complement blade onto blade i so that complement ∧ blade = +e0123 (GATr's convention).
    """
    signs = np.zeros(16, dtype=np.float64)
    for i, b in enumerate(BLADES):
        sign, blade = _blade_product(BLADES[15 - i], b, outer=True)
        assert blade == (0, 1, 2, 3)
        signs[i] = sign
    return signs


@functools.cache
def reverse_signs() -> np.ndarray:
    """Reverse: (−1)^(k(k−1)/2) per blade of grade k (−1 on indices 5..14)."""
    return np.array([(-1.0) ** (k * (k - 1) // 2) for k in GRADES])


@functools.cache
def involution_signs() -> np.ndarray:
    """Grade involution: (−1)^k per blade of grade k (−1 on indices 1..4 and 11..14)."""
    return np.array([(-1.0) ** k for k in GRADES])


@functools.cache
def join_terms() -> tuple[tuple[int, int, int, int], ...]:
    """Terms ``(out, left, right, sign)`` of ``dual(dual(x) ∧ dual(y))`` (the regressive product).

    Derived by pushing the two input duals and the output dual through the outer-product terms, so
    the join is one bilinear map with 81 non-zero terms.
    """
    s = dual_signs()
    terms = []
    for o, i, j, sign in product_terms("outer"):
        # dual(x)[i] = s[i] x[15-i], dual(z)[15-o] = s[15-o] z[o]
        terms.append((15 - o, 15 - i, 15 - j, int(sign * s[i] * s[j] * s[15 - o])))
    terms.sort()
    return tuple(terms)


@functools.cache
def dense_join_table() -> np.ndarray:
    table = np.zeros((16, 16, 16), dtype=np.float64)
    for o, i, j, s in join_terms():
        table[o, i, j] = s
    return table


# Components without e0: the inner product sums x[i]·y[i] over these (each Euclidean blade b has
# b̃ b = +1, blades with e0 are null).
INNER_PRODUCT_INDICES: tuple[int, ...] = tuple(i for i, b in enumerate(BLADES) if 0 not in b)


@functools.cache
def equi_linear_basis() -> np.ndarray:
    """The 9 Pin(3,0,1)-equivariant linear maps on multivectors, shape (9, 16, 16) as [a, out, in].

    Order: grade projections onto grades 0..4, then left multiplication by e0 from grade k to grade
    k+1 for k = 0..3. Each map is divided by its Frobenius norm.
    """
    maps = []
    for k in range(5):
        maps.append(np.diag((GRADES == k).astype(np.float64)))
    e0 = BLADE_INDEX[(0,)]
    for k in range(4):
        m = np.zeros((16, 16))
        for o, i, j, sign in product_terms("gp"):
            if i == e0 and GRADES[j] == k:
                m[o, j] = sign
        maps.append(m)
    basis = np.stack(maps)
    return basis / np.linalg.norm(basis, axis=(1, 2), keepdims=True)
