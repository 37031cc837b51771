"""Torch reference implementations of the PGA operations on ``(..., 16)`` tensors.

These are the ground truth that the Triton kernels are tested against. They favour clarity over
speed: the bilinear products are dense einsums over the derived (16, 16, 16) tables, which is also
how GATr computes them, so `reference` doubles as the "generic PyTorch" baseline.
"""

from __future__ import annotations

import torch

from hpga_fast.pga import tables


def _check_mv(x: torch.Tensor, name: str = "x") -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != 16:
        raise ValueError(f"{name} must have shape (..., 16), got {tuple(x.shape)}")


_BUILDERS = {
    "gp": lambda: tables.dense_table("gp"),
    "outer": lambda: tables.dense_table("outer"),
    "join": tables.dense_join_table,
    "dual": tables.dual_signs,
    "reverse": tables.reverse_signs,
    "involution": tables.involution_signs,
    "basis": tables.equi_linear_basis,
}
# A plain dict rather than lru_cache: torch.compile traces through lru_cache wrappers (rebuilding
# the tables in Python on every trace) but treats a hit in a global dict as a constant.
_TABLE_CACHE: dict[tuple[str, torch.device, torch.dtype], torch.Tensor] = {}


_WARM: set[tuple[torch.device, torch.dtype]] = set()


def warm_tables(like: torch.Tensor) -> None:
    """Build every derived table for ``like``'s device and dtype now, outside any trace.

    ``torch.compile`` calls this before its compiled functions: a table first built inside a
    trace would have its derivation (Python loops over the blade products) traced too, which
    took minutes for one geometric product on a 2-core CPU instead of seconds.
    """
    key = (like.device, like.dtype)
    if key not in _WARM:
        for name in _BUILDERS:
            table(name, like)
        _WARM.add(key)


def table(name: str, like: torch.Tensor) -> torch.Tensor:
    """A derived table as a tensor on ``like``'s device and dtype (cached)."""
    key = (name, like.device, like.dtype)
    t = _TABLE_CACHE.get(key)
    if t is None:
        t = torch.as_tensor(_BUILDERS[name](), device=like.device, dtype=like.dtype)
        _TABLE_CACHE[key] = t
    return t


def _runs(indices: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """Maximal runs ``(start, stop)`` of consecutive indices: (0, 2, 3, 4) -> ((0, 1), (2, 5))."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and runs[-1][1] == i:
            runs[-1][1] = i + 1
        else:
            runs.append([i, i + 1])
    return tuple((a, b) for a, b in runs)


# the 8 components without e0 as 4 slices: 0, 2:5, 8:11, 14
_INNER_RUNS = _runs(tables.INNER_PRODUCT_INDICES)


def inner_components(x: torch.Tensor) -> torch.Tensor:
    """The 8 components without e0 (``tables.INNER_PRODUCT_INDICES``): (..., 16) -> (..., 8).

    Slices joined, not ``x[..., index_tensor]``: a gather's backward is an ``index_put``, which
    torch 2.13's inductor miscompiles on the CPU when it tiles it in 2D with several threads (an
    out-of-bounds scatter that aborts the process, pytorch/pytorch#191837), and the slices need
    no index tensor on the device either (which would break CUDA-graph capture if made per call).
    """
    return torch.cat([x[..., a:b] for a, b in _INNER_RUNS], dim=-1)


def _bilinear(name: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    _check_mv(x, "x")
    _check_mv(y, "y")
    x, y = torch.broadcast_tensors(x, y)
    return torch.einsum("ijk,...j,...k->...i", table(name, x), x, y)


def geometric_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Geometric product ``x y``. Shapes ``(..., 16)`` broadcast against each other."""
    return _bilinear("gp", x, y)


def outer_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Outer (wedge) product ``x ∧ y``. Shapes ``(..., 16)``."""
    return _bilinear("outer", x, y)


def dual(x: torch.Tensor) -> torch.Tensor:
    """``dual(x)[i] = s[i] · x[15 − i]`` (not equivariant; a helper for the join)."""
    _check_mv(x)
    return table("dual", x) * x.flip(-1)


def join(x: torch.Tensor, y: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Equivariant join ``reference[..., 14] · dual(dual(x) ∧ dual(y))``.

    Parameters
    ----------
    x, y : (..., 16)
    reference : (..., 16), broadcastable to x; its e123 component fixes the sign/scale, which makes
        the join equivariant also under reflections (GATr's convention).
    """
    _check_mv(reference, "reference")
    return _bilinear("join", x, y) * reference[..., 14:15]


def inner_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Invariant inner product ``Σ_{i without e0} x[i] y[i]``: (..., 16) × (..., 16) -> (..., 1)."""
    _check_mv(x, "x")
    _check_mv(y, "y")
    return (inner_components(x) * inner_components(y)).sum(-1, keepdim=True)


def reverse(x: torch.Tensor) -> torch.Tensor:
    """Reverse: sign −1 on grades 2 and 3."""
    _check_mv(x)
    return x * table("reverse", x)


def grade_involution(x: torch.Tensor) -> torch.Tensor:
    """Grade involution: sign −1 on odd grades."""
    _check_mv(x)
    return x * table("involution", x)


def grade_project(x: torch.Tensor, grade: int) -> torch.Tensor:
    """Projection onto one grade (0..4); other components set to zero."""
    _check_mv(x)
    if grade not in range(5):
        raise ValueError(f"grade must be in 0..4, got {grade!r}")
    key = (f"grade{grade}", x.device, x.dtype)
    mask = _TABLE_CACHE.get(key)
    if mask is None:
        mask = torch.as_tensor(tables.GRADES == grade, device=x.device, dtype=x.dtype)
        _TABLE_CACHE[key] = mask
    return x * mask


def sandwich(u: torch.Tensor, x: torch.Tensor, odd: bool = False) -> torch.Tensor:
    """Group action of a unit versor u on x: ``u x ũ``, or ``u x̂ ũ`` for an odd versor.

    For unit versors ``ũ = u⁻¹``; odd versors (reflections) act with the grade involution of x so
    that the action is the E(3) reflection on every grade.
    """
    if odd:
        x = grade_involution(x)
    return geometric_product(geometric_product(u, x), reverse(u))


def fold_equi_linear(coeffs: torch.Tensor) -> torch.Tensor:
    """Fold ``coeffs (out, in, 9)`` with the basis into a dense weight ``(out, 16, in, 16)``.

    ``y[..., o, m] = Σ_{i, n} W[o, m, i, n] x[..., i, n]``.
    """
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9:
        raise ValueError(f"coeffs must have shape (out, in, 9), got {tuple(coeffs.shape)}")
    return torch.einsum("oia,amn->omin", coeffs, table("basis", coeffs))


def equi_linear(
    x: torch.Tensor, coeffs: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """Equivariant linear map over channels, optional bias on component 0.

    ``y[..., o, :] = Σ_{i, a} coeffs[o, i, a] · (W_a x[..., i, :])`` with the 9 basis maps W_a.

    Parameters
    ----------
    x : (..., in, 16)
    coeffs : (out, in, 9)
    bias : (out,) or None

    Returns
    -------
    (..., out, 16)
    """
    _check_mv(x)
    if coeffs.ndim != 3 or coeffs.shape[-1] != 9:
        raise ValueError(f"coeffs must have shape (out, in, 9), got {tuple(coeffs.shape)}")
    if x.ndim < 2 or x.shape[-2] != coeffs.shape[1]:
        raise ValueError(
            f"x must have shape (..., {coeffs.shape[1]}, 16) to match coeffs "
            f"{tuple(coeffs.shape)}, got {tuple(x.shape)}"
        )
    y = torch.einsum("...in,oia,amn->...om", x, coeffs, table("basis", coeffs))
    if bias is not None:
        if bias.shape != (coeffs.shape[0],):
            raise ValueError(f"bias must have shape ({coeffs.shape[0]},), got {tuple(bias.shape)}")
        y = torch.cat([y[..., :1] + bias[:, None], y[..., 1:]], dim=-1)
    return y
