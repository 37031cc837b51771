"""Numpy quaternion helpers (xyzw, robosuite's order) and the action <-> pose mapping.

All functions are vectorised over leading dimensions: a quaternion array has shape (..., 4)
ordered (x, y, z, w), a rotation vector (axis * angle) has shape (..., 3).

Hemisphere canonicalisation
---------------------------
q and -q are the same rotation; networks that embed quaternions (the P-GATr rotor embedding
included) see them as different inputs. ``canonical_quat`` picks the sign so that
``q . q_ref >= 0`` for a fixed reference. Two references are used:

* ``EEF_QUAT_REF = (1, 0, 0, 0)`` (180 deg about x) for the end effector and for action
  targets: the Panda's hand points down, close to this rotation, so the sign never flips over
  the workspace the experts use.
* ``OBJ_QUAT_REF = (0, 0, 0, 1)`` (identity) for objects: upright objects rotate about z, which
  keeps them orthogonal to EEF_QUAT_REF (their x component is ~0) -- that reference would flip
  their sign on numerical noise; against identity they flip only at yaw = +-180 deg.

Ties (``q . q_ref == 0``) are broken deterministically: the first non-zero component in the
order (x, y, z, w) is made positive.
"""

from __future__ import annotations

import numpy as np

EEF_QUAT_REF = np.array([1.0, 0.0, 0.0, 0.0])
OBJ_QUAT_REF = np.array([0.0, 0.0, 0.0, 1.0])

# Below this angle (rad) the series expansions are used; sin/cos are exact enough above it.
_SMALL = 1e-8
_TIE_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit-normalise quaternions. q: (..., 4) -> (..., 4). A zero quaternion raises."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero quaternion")
    return q / n


def canonical_quat(q: np.ndarray, ref: np.ndarray = EEF_QUAT_REF) -> np.ndarray:
    """Flip the sign of q so that ``q . ref >= 0`` (ties: first non-zero component positive).

    Parameters
    ----------
    q : (..., 4) xyzw quaternions (need not be unit; the norm is kept).
    ref : (4,) xyzw reference quaternion.

    Returns
    -------
    (..., 4) float64, each row either q or -q.
    """
    q = np.asarray(q, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    dot = q @ ref
    sign = np.sign(dot)
    tie = np.abs(dot) <= _TIE_EPS
    if np.any(tie):
        # The first component whose magnitude exceeds the tie threshold decides.
        big = np.abs(q) > _TIE_EPS
        first = np.argmax(big, axis=-1)
        comp = np.take_along_axis(q, first[..., None], axis=-1)[..., 0]
        tie_sign = np.where(np.sign(comp) == 0, 1.0, np.sign(comp))
        sign = np.where(tie, tie_sign, sign)
    return q * sign[..., None]


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of xyzw quaternions, (..., 4) x (..., 4) -> (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse for unit q), (..., 4) -> (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) -> (..., 3)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def axisangle_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle) (..., 3) -> unit xyzw quaternions (..., 4), w >= 0 for
    angles in [0, pi]."""
    rv = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < _SMALL
    # sin(a/2)/a -> 1/2 - a^2/48 as a -> 0
    safe = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([rv * scale, np.cos(half)], axis=-1)


def quat_to_axisangle(q: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions (..., 4) -> rotation vectors (..., 3) with angle in [0, pi].

    The sign of q is irrelevant (q and -q give the same rotation vector, except exactly at
    angle pi, where both axis directions describe the same rotation).
    """
    q = quat_normalize(q)
    # w >= 0 selects the representative with angle <= pi.
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    w = q[..., 3:4]
    angle = 2.0 * np.arctan2(s, w)
    small = s < _SMALL
    safe = np.where(small, 1.0, s)
    # angle / sin(angle/2) -> 2 / w (w -> 1) for tiny rotations
    scale = np.where(small, 2.0 / np.maximum(w, 1e-12), angle / safe)
    return v * scale


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions (..., 4) -> rotation matrices (..., 3, 3)."""
    q = quat_normalize(q)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Rotation about world z by yaw (rad), (...,) -> (..., 4) xyzw."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], axis=-1)


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Heading of the rotated x axis in the world xy plane (rad), (..., 4) -> (...,)."""
    x_axis = quat_rotate(q, np.array([1.0, 0.0, 0.0]))
    return np.arctan2(x_axis[..., 1], x_axis[..., 0])


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, pi]) of the rotation taking b to a, (..., 4) x (..., 4) -> (...,)."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions a and b (shortest arc), t in [0, 1]."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    safe = np.where(near, 1.0, sin_t)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def action_to_pose(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split absolute OSC_POSE actions into target position, orientation and gripper.

    Parameters
    ----------
    actions : (T, 7) or (7,) -- position (3, world frame), axis-angle (3), gripper (1) in [-1, 1].

    Returns
    -------
    pos : (T, 3); quat : (T, 4) xyzw, canonicalised against EEF_QUAT_REF; grip : (T, 1).
    A (7,) input gives (1, ...) outputs.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.shape[-1] != 7:
        raise ValueError(f"actions must have 7 components, got shape {a.shape}")
    quat = canonical_quat(axisangle_to_quat(a[:, 3:6]), EEF_QUAT_REF)
    return a[:, :3].copy(), quat, a[:, 6:7].copy()


def pose_to_action(pos: np.ndarray, quat: np.ndarray, grip: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_pose`: (T, 3), (T, 4) xyzw (any sign, normalised here),
    (T, 1) or (T,) -> (T, 7) actions with axis-angle angle in [0, pi]."""
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    quat = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    grip = np.asarray(grip, dtype=np.float64).reshape(-1, 1)
    if not (len(pos) == len(quat) == len(grip)):
        raise ValueError(
            f"pos, quat and grip need the same length, got {len(pos)}, {len(quat)}, {len(grip)}"
        )
    return np.concatenate([pos, quat_to_axisangle(quat), grip], axis=-1)
