"""Observation / action dictionaries <-> multivector tokens and flat state vectors.

Token layout per time step (paper §III: key-link and object poses as multivectors):

- observations x_o (B, H_o, K_o, 16): ``[eef point, eef rotor, gripper_0 .. gripper_{g−1},
  (object_i point, object_i rotor) for each object, scalar_0 .. scalar_{m−1}]``, so
  ``K_o = 2 + g + 2·n_obj + m``;
- actions x_a (B, H_p, K_a=3, 16): ``[target point, target rotor, gripper scalar]``.

Positions embed as PGA points (``embed_point``), quaternions (xyzw) as rotors, scalars in
component 0. Decoding extracts the point, normalises the quaternion and reads component 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from hpga_fast import pga

__all__ = [
    "TokenLayout",
    "obs_to_tokens",
    "action_to_tokens",
    "tokens_to_action",
    "flat_obs",
    "flat_action",
    "unflat_action",
    "ACTION_DIM",
    "ACTIVE_BLADES",
    "action_blade_mask",
    "action_constants",
]

ACTION_DIM = 8  # flat action: position 3 + quaternion 4 + gripper 1
K_A = 3


@dataclass(frozen=True)
class TokenLayout:
    """Sizes that fix the token and flat layouts of one task."""

    n_obj: int
    n_grip: int = 2
    n_scalars: int = 0

    @property
    def k_obs(self) -> int:
        return 2 + self.n_grip + 2 * self.n_obj + self.n_scalars

    @property
    def k_act(self) -> int:
        return K_A

    @property
    def flat_obs_dim(self) -> int:
        return 7 + self.n_grip + 7 * self.n_obj + self.n_scalars

    def feature_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step feature shape of every key (for the normalizer's buffers)."""
        return {
            "eef_pos": (3,),
            "eef_quat": (4,),
            "gripper": (self.n_grip,),
            "obj_pos": (self.n_obj, 3),
            "obj_quat": (self.n_obj, 4),
            "scalars": (self.n_scalars,),
            "action_pos": (3,),
            "action_quat": (4,),
            "action_grip": (1,),
        }


def obs_to_tokens(obs: dict[str, torch.Tensor], layout: TokenLayout) -> torch.Tensor:
    """Embed (normalised) observations.

    Parameters
    ----------
    obs : dict with ``eef_pos (B, H, 3), eef_quat (B, H, 4), gripper (B, H, g),
        obj_pos (B, H, n, 3), obj_quat (B, H, n, 4), scalars (B, H, m)``

    Returns
    -------
    Tensor (B, H, K_o, 16)
    """
    parts = [
        pga.embed_point(obs["eef_pos"]).unsqueeze(-2),
        pga.embed_rotation(obs["eef_quat"]).unsqueeze(-2),
        pga.embed_scalar(obs["gripper"]),
    ]
    if layout.n_obj:
        op = pga.embed_point(obs["obj_pos"])  # (B, H, n, 16)
        oq = pga.embed_rotation(obs["obj_quat"])
        parts.append(torch.stack([op, oq], dim=-2).flatten(-3, -2))  # interleave per object
    if layout.n_scalars:
        parts.append(pga.embed_scalar(obs["scalars"]))
    return torch.cat(parts, dim=-2)


def action_to_tokens(pos: torch.Tensor, quat: torch.Tensor, grip: torch.Tensor) -> torch.Tensor:
    """(B, H, 3), (B, H, 4), (B, H, 1) -> (B, H, 3, 16)."""
    return torch.stack(
        [pga.embed_point(pos), pga.embed_rotation(quat), pga.embed_scalar(grip[..., 0])], dim=-2
    )


def tokens_to_action(x_a: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, H, 3, 16) -> dict(action_pos (B, H, 3), action_quat (B, H, 4) unit,
    action_grip (B, H, 1))."""
    pos = pga.extract_point(x_a[..., 0, :])
    quat = F.normalize(pga.extract_rotation(x_a[..., 1, :]), dim=-1, eps=1e-8)
    grip = pga.extract_scalar(x_a[..., 2, :]).unsqueeze(-1)
    return {"action_pos": pos, "action_quat": quat, "action_grip": grip}


# Blades that carry data in each action token; the rest are constant for every action
# (point: e0ij trivector part, e123 = 1; rotor: scalar + bivector e12, e13, e23; gripper: scalar).
ACTIVE_BLADES = ((11, 12, 13), (0, 8, 9, 10), (0,))


# Built once per (device, dtype): rebuilding them per step would copy index lists host-to-device
# every training step, which costs a sync-free but real copy and breaks CUDA-graph capture.
_CONST_CACHE: dict[tuple, torch.Tensor] = {}


def action_blade_mask(device=None) -> torch.Tensor:
    """(K_a, 16) bool: True on the components that vary between actions (cached per device)."""
    key = ("mask", torch.device(device) if device is not None else None)
    m = _CONST_CACHE.get(key)
    if m is None:
        m = torch.zeros(K_A, 16, dtype=torch.bool)
        for k, idx in enumerate(ACTIVE_BLADES):
            m[k, list(idx)] = True
        m = _CONST_CACHE[key] = m.to(device)
    return m


def action_constants(device=None, dtype=torch.float32) -> torch.Tensor:
    """(K_a, 16): the values of the constant components (embedded point has e123 = 1)."""
    key = ("const", torch.device(device) if device is not None else None, dtype)
    c = _CONST_CACHE.get(key)
    if c is None:
        z = torch.zeros(1, 1, 3, dtype=dtype)
        q = torch.zeros(1, 1, 4, dtype=dtype)
        g = torch.zeros(1, 1, 1, dtype=dtype)
        c = action_to_tokens(z, q, g)[0, 0] * (~action_blade_mask(None))
        c = _CONST_CACHE[key] = c.to(device)
    return c


def flat_obs(obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """Concatenate the observation keys per step: (B, H, flat_obs_dim)."""
    b_h = obs["eef_pos"].shape[:-1]
    return torch.cat(
        [
            obs["eef_pos"],
            obs["eef_quat"],
            obs["gripper"],
            obs["obj_pos"].reshape(*b_h, -1),
            obs["obj_quat"].reshape(*b_h, -1),
            obs["scalars"].reshape(*b_h, -1),
        ],
        dim=-1,
    )


def flat_action(pos: torch.Tensor, quat: torch.Tensor, grip: torch.Tensor) -> torch.Tensor:
    """(B, H, 3), (B, H, 4), (B, H, 1) -> (B, H, 8)."""
    return torch.cat([pos, quat, grip], dim=-1)


def unflat_action(a: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, H, 8) -> dict(action_pos, action_quat (not yet normalised), action_grip)."""
    return {"action_pos": a[..., :3], "action_quat": a[..., 3:7], "action_grip": a[..., 7:8]}
