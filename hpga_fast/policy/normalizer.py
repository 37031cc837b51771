"""Normalizers fitted on a dataset, stored as buffers so they travel with the weights.

Two modes:

``"multivector"`` (geometry-keeping, for networks that see PGA embeddings)
    All positions (end-effector, objects, action targets) share one workspace offset (per-axis
    mid-range) and ONE isotropic scale (the largest half-range), so the map is a similarity
    transform: distances keep their ratios and rotations stay rotations. Quaternions are left
    unchanged (a rotation has no scale). Gripper and extra scalars are min-max scaled to [−1, 1]
    per dimension (scalars are E(3)-invariant, any affine map keeps equivariance).

``"minmax"`` / ``"gaussian"`` (flat baselines, Chi et al.)
    Every feature dimension independently to [−1, 1], or to zero mean and unit variance.

Keys handled: ``eef_pos, eef_quat, gripper, obj_pos, obj_quat, scalars`` (observations,
shape ``(B, H_o, ...)``) and ``action_pos, action_quat, action_grip`` (``(B, H_p, ...)``).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer", "LatentScaler", "POS_KEYS", "QUAT_KEYS", "OBS_KEYS", "ACTION_KEYS"]

OBS_KEYS = ("eef_pos", "eef_quat", "gripper", "obj_pos", "obj_quat", "scalars")
ACTION_KEYS = ("action_pos", "action_quat", "action_grip")
POS_KEYS = ("eef_pos", "obj_pos", "action_pos")
QUAT_KEYS = ("eef_quat", "obj_quat", "action_quat")
# Below this range a dimension is treated as constant (mapped to 0) instead of blown up.
_MIN_RANGE = 1e-4


class Normalizer(nn.Module):
    """Per-key affine maps ``x_n = (x − offset) · inv_scale`` with feature-shaped buffers.

    Parameters
    ----------
    mode : {"multivector", "minmax", "gaussian"}
    feature_shapes : dict key -> tuple
        Shape of one time step of each key (e.g. ``obj_pos: (n_obj, 3)``), used to allocate the
        buffers before :meth:`fit` (or before ``load_state_dict``).
    """

    def __init__(self, mode: str, feature_shapes: dict[str, tuple[int, ...]]) -> None:
        super().__init__()
        if mode not in ("multivector", "minmax", "gaussian"):
            raise ValueError(f"unknown normalizer mode {mode!r}")
        self.mode = mode
        self.keys = tuple(feature_shapes)
        for k, shp in feature_shapes.items():
            self.register_buffer(f"{k}__offset", torch.zeros(shp))
            self.register_buffer(f"{k}__inv_scale", torch.ones(shp))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # ------------------------------------------------------------------ fitting
    @torch.no_grad()
    def fit(self, data: dict[str, torch.Tensor]) -> None:
        """Fit on tensors shaped ``(N, horizon, *feature_shape)`` (any leading dims work)."""
        if self.mode == "multivector":
            self._fit_multivector(data)
        else:
            for k in self.keys:
                self._fit_per_dim(k, data[k])
        self.fitted.fill_(True)

    def _buf(self, k: str) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, f"{k}__offset"), getattr(self, f"{k}__inv_scale")

    def _fit_per_dim(self, k: str, x: torch.Tensor, mode: str | None = None) -> None:
        off, inv = self._buf(k)
        fshape = off.shape
        flat = x.detach().double().reshape(-1, *fshape) if off.numel() else None
        if flat is None or flat.shape[0] == 0:
            return
        mode = mode or self.mode
        if mode == "gaussian":
            mean, std = flat.mean(0), flat.std(0, unbiased=False)
            off.copy_(mean)
            inv.copy_(torch.where(std < _MIN_RANGE, torch.ones_like(std), 1.0 / std))
        else:  # minmax to [-1, 1]
            lo, hi = flat.amin(0), flat.amax(0)
            half = (hi - lo) / 2
            off.copy_((hi + lo) / 2)
            inv.copy_(torch.where(half < _MIN_RANGE, torch.ones_like(half), 1.0 / half))

    def _fit_multivector(self, data: dict[str, torch.Tensor]) -> None:
        pos = [data[k].detach().double().reshape(-1, 3) for k in POS_KEYS if k in self.keys]
        allp = torch.cat([p for p in pos if p.numel()], dim=0)
        lo, hi = allp.amin(0), allp.amax(0)
        center = (hi + lo) / 2
        scale = max(float(((hi - lo) / 2).max()), _MIN_RANGE)
        for k in POS_KEYS:
            if k in self.keys:
                off, inv = self._buf(k)
                off.copy_(center.expand_as(off))
                inv.fill_(1.0 / scale)
        for k in self.keys:
            if k in POS_KEYS:
                continue
            if k in QUAT_KEYS:
                off, inv = self._buf(k)
                off.zero_()
                inv.fill_(1.0)
            else:
                self._fit_per_dim(k, data[k], mode="minmax")

    # ------------------------------------------------------------------ apply
    def normalize(self, k: str, x: torch.Tensor) -> torch.Tensor:
        off, inv = self._buf(k)
        return (x - off.to(x.dtype)) * inv.to(x.dtype)

    def unnormalize(self, k: str, x: torch.Tensor) -> torch.Tensor:
        off, inv = self._buf(k)
        return x / inv.to(x.dtype) + off.to(x.dtype)

    def normalize_dict(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Normalise every key this normalizer knows; other keys pass through."""
        return {k: (self.normalize(k, v) if k in self.keys else v) for k, v in batch.items()}

    @property
    def position_scale(self) -> float:
        """Multivector mode: the isotropic length unit (metres per normalised unit)."""
        return float(1.0 / self._buf("action_pos")[1].flatten()[0])


class LatentScaler(nn.Module):
    """Per-component min-max map of the diffused action latent to [−1, 1].

    The clean latent of hPGA-DP is the embedded action grid ``(B, H_p, K_a, 16)`` in geometric
    units; its rotor blades span ~0.3 for yaw within ±50°, its trivector blades the workspace
    share of the isotropic position scale. Chi et al. scale every diffused action dimension to
    [−1, 1] so that each carries signal against the same unit noise; this does the same per
    token slot and blade, fitted over the dataset (shared across the H_p steps). It is used for
    the diffusion process only: the encoder and the decoder see geometric units. Components
    that never vary (range below ``_MIN_RANGE``) map to 0.

    Parameters
    ----------
    shape : (K_a, 16)
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        super().__init__()
        self.register_buffer("offset", torch.zeros(shape))
        self.register_buffer("inv_scale", torch.ones(shape))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> None:
        """Fit on latents ``(..., K_a, 16)`` (every leading dim pooled)."""
        flat = x.detach().double().reshape(-1, *self.offset.shape)
        if flat.shape[0] == 0:
            raise ValueError("LatentScaler.fit needs at least one sample, got an empty tensor")
        lo, hi = flat.amin(0), flat.amax(0)
        half = (hi - lo) / 2
        self.offset.copy_((hi + lo) / 2)
        self.inv_scale.copy_(torch.where(half < _MIN_RANGE, torch.ones_like(half), 1.0 / half))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Geometric units -> diffusion space; ``x (..., K_a, 16)``."""
        return (x - self.offset.to(x.dtype)) * self.inv_scale.to(x.dtype)

    def unnormalize(self, z: torch.Tensor) -> torch.Tensor:
        """Diffusion space -> geometric units; ``z (..., K_a, 16)``."""
        return z / self.inv_scale.to(z.dtype) + self.offset.to(z.dtype)
