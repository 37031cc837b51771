"""Embeddings of geometric objects into PGA multivectors and their extraction (GATr conventions).

- point (x, y, z) -> [14] = 1, [13] = −x, [12] = y, [11] = −z (a trivector)
- quaternion (x, y, z, w) in robosuite's xyzw order -> rotor [0] = w, [8] = −z, [9] = y, [10] = −x
- translation t -> translator [0] = 1, [5:8] = −t / 2
- scalar s -> [0] = s
"""

from __future__ import annotations

import torch

_POINT_EPS = 1e-6


def _check_last(x: torch.Tensor, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")


def _zeros(x: torch.Tensor, lead: torch.Size) -> torch.Tensor:
    return torch.zeros(*lead, 16, dtype=x.dtype, device=x.device)


def embed_point(p: torch.Tensor) -> torch.Tensor:
    """(..., 3) Euclidean points -> (..., 16) trivectors."""
    _check_last(p, 3, "p")
    mv = _zeros(p, p.shape[:-1])
    mv[..., 14] = 1.0
    mv[..., 13] = -p[..., 0]
    mv[..., 12] = p[..., 1]
    mv[..., 11] = -p[..., 2]
    return mv


def extract_point(mv: torch.Tensor, eps: float = _POINT_EPS) -> torch.Tensor:
    """(..., 16) -> (..., 3). Divides by the homogeneous e123 coordinate, guarded near zero."""
    _check_last(mv, 16, "mv")
    w = mv[..., 14]
    # Keep the sign of w but never divide by |w| < eps: a decoder output near an ideal point must
    # not blow up into inf/NaN positions.
    w = torch.where(w.abs() < eps, torch.full_like(w, eps) * torch.where(w < 0, -1.0, 1.0), w)
    return torch.stack([-mv[..., 13], mv[..., 12], -mv[..., 11]], dim=-1) / w[..., None]


def embed_rotation(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions in xyzw order -> (..., 16) rotors."""
    _check_last(q, 4, "q")
    mv = _zeros(q, q.shape[:-1])
    mv[..., 0] = q[..., 3]
    mv[..., 8] = -q[..., 2]
    mv[..., 9] = q[..., 1]
    mv[..., 10] = -q[..., 0]
    return mv


def extract_rotation(mv: torch.Tensor) -> torch.Tensor:
    """(..., 16) -> (..., 4) quaternion xyzw (not normalised: callers normalise decoder outputs)."""
    _check_last(mv, 16, "mv")
    return torch.stack([-mv[..., 10], mv[..., 9], -mv[..., 8], mv[..., 0]], dim=-1)


def embed_translation(t: torch.Tensor) -> torch.Tensor:
    """(..., 3) translation vectors -> (..., 16) translators."""
    _check_last(t, 3, "t")
    mv = _zeros(t, t.shape[:-1])
    mv[..., 0] = 1.0
    mv[..., 5:8] = -0.5 * t
    return mv


def embed_scalar(s: torch.Tensor) -> torch.Tensor:
    """(...) scalars -> (..., 16) with the scalar in component 0."""
    if not isinstance(s, torch.Tensor):
        raise TypeError(f"s must be a torch.Tensor, got {type(s).__name__}")
    mv = _zeros(s, s.shape)
    mv[..., 0] = s
    return mv


def extract_scalar(mv: torch.Tensor) -> torch.Tensor:
    """(..., 16) -> (...) component 0."""
    _check_last(mv, 16, "mv")
    return mv[..., 0]
