"""The "6D" condition: object poses replaced by estimates from a pose-noise model.

A vision pose estimator (the paper's 6D-pose condition) is not available here; this wrapper
stands in for one by corrupting the true object poses of an :func:`extract_obs` dict with

* white position noise ``N(0, pos_std^2)`` per axis and white rotation noise (uniform random
  axis, angle ``~ N(0, rot_std_deg^2)``),
* a temporally correlated drift per object: an AR(1) process
  ``d_t = rho * d_{t-1} + sqrt(1 - rho^2) * e_t`` in position (stationary std
  ``drift_pos_std``) and in rotation-vector space (stationary std ``drift_rot_std_deg``),
  started from its stationary distribution (``rho = 1`` gives a random walk with step std
  ``drift_pos_std`` and ``drift_rot_std_deg``, started at 0),
* occasional outliers: with probability ``outlier_prob`` per object and step the estimate is
  off by ``N(0, outlier_pos_std^2)`` per axis and by a random-axis rotation of angle
  ``~ N(0, outlier_rot_std_deg^2)``.

Only ``obj_pos`` and ``obj_quat`` change; the robot's proprioception stays exact. Seeded: the
same seed and observation sequence give the same estimates.

The "6d" condition (``data.condition=6d``) applies it with the default parameters to the training
demos (:func:`estimate_demo_poses`, demo ``i`` seeded ``DEMO_NOISE_SEED_OFFSET + i``) and to the
rollouts (episode seeded with its rollout seed). :func:`error_statistics` measures the errors it
gives (docs/experiments.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from hpga_fast.envs.geometry import (
    OBJ_QUAT_REF,
    axisangle_to_quat,
    canonical_quat,
    quat_angle,
    quat_multiply,
    quat_normalize,
)

# Noise seeds of the training demos: disjoint from the rollout seeds (envs.rollout
# EVAL_SEED_OFFSET = 10_000_000 plus small offsets), so no rollout sees a demo's error stream.
DEMO_NOISE_SEED_OFFSET = 20_000_000


@dataclass(frozen=True)
class PoseNoiseConfig:
    """Parameters of :class:`PoseNoise` (metres and degrees). Defaults resemble a decent
    RGB-D pose estimator: 5 mm / 3 deg white noise, 1 cm / 2 deg slow drift, 2 % outliers."""

    pos_std: float = 0.005
    rot_std_deg: float = 3.0
    drift_pos_std: float = 0.01
    drift_rot_std_deg: float = 2.0
    drift_rho: float = 0.95
    outlier_prob: float = 0.02
    outlier_pos_std: float = 0.05
    outlier_rot_std_deg: float = 30.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"PoseNoiseConfig.{f.name} must be a finite number, got {v!r}")
            if v < 0:
                raise ValueError(f"PoseNoiseConfig.{f.name} must be >= 0, got {v!r}")
        if self.drift_rho > 1:
            raise ValueError(f"PoseNoiseConfig.drift_rho must be in [0, 1], got {self.drift_rho!r}")
        if self.outlier_prob > 1:
            raise ValueError(
                f"PoseNoiseConfig.outlier_prob must be in [0, 1], got {self.outlier_prob!r}"
            )

    @classmethod
    def from_dict(cls, d: dict) -> PoseNoiseConfig:
        """Build from a mapping; unknown keys raise ValueError naming them."""
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"unknown PoseNoiseConfig keys {bad}; valid: {sorted(names)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


def _random_rotvec(rng: np.random.Generator, n: int, angle_std: float) -> np.ndarray:
    """n rotation vectors with uniform random axes and N(0, angle_std^2) angles (rad)."""
    axis = rng.standard_normal((n, 3))
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    return axis * rng.normal(0.0, angle_std, (n, 1))


class PoseNoise:
    """Stateful observation wrapper: ``wrapper(obs) -> obs`` with estimated object poses.

    Parameters
    ----------
    cfg : noise parameters.
    seed : seed of the noise stream; :meth:`reset` restarts it (optionally with a new seed).
    """

    def __init__(self, cfg: PoseNoiseConfig | None = None, seed: int = 0):
        self.cfg = cfg if cfg is not None else PoseNoiseConfig()
        if not isinstance(self.cfg, PoseNoiseConfig):
            raise TypeError(f"cfg must be a PoseNoiseConfig, got {type(self.cfg).__name__}")
        self.seed = int(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise stream and the drift state (call at each episode start)."""
        if seed is not None:
            self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0x6D])
        self._drift_pos: np.ndarray | None = None
        self._drift_rot: np.ndarray | None = None

    def _step_drift(self, n: int) -> None:
        c = self.cfg
        rho = c.drift_rho
        sp, sr = c.drift_pos_std, np.deg2rad(c.drift_rot_std_deg)
        if self._drift_pos is None or self._drift_pos.shape[0] != n:
            if rho < 1:  # stationary start
                self._drift_pos = self.rng.normal(0.0, sp, (n, 3))
                self._drift_rot = self.rng.normal(0.0, sr, (n, 3))
            else:  # random walk starts at the truth
                self._drift_pos = np.zeros((n, 3))
                self._drift_rot = np.zeros((n, 3))
            return
        innov = math.sqrt(max(1.0 - rho * rho, 0.0)) if rho < 1 else 1.0
        self._drift_pos = rho * self._drift_pos + innov * self.rng.normal(0.0, sp, (n, 3))
        self._drift_rot = rho * self._drift_rot + innov * self.rng.normal(0.0, sr, (n, 3))

    def __call__(self, obs: dict) -> dict:
        """Corrupt one time step (obj_pos (n, 3), obj_quat (n, 4)); returns a new dict."""
        c = self.cfg
        pos = np.asarray(obs["obj_pos"], dtype=np.float64)
        quat = np.asarray(obs["obj_quat"], dtype=np.float64)
        n = pos.shape[0]
        out = dict(obs)
        if n == 0:
            return out
        self._step_drift(n)
        dpos = self._drift_pos + self.rng.normal(0.0, c.pos_std, (n, 3))
        drot = self._drift_rot + _random_rotvec(self.rng, n, np.deg2rad(c.rot_std_deg))
        outlier = self.rng.random(n) < c.outlier_prob
        o_pos = self.rng.normal(0.0, c.outlier_pos_std, (n, 3))
        o_rot = _random_rotvec(self.rng, n, np.deg2rad(c.outlier_rot_std_deg))
        dpos = np.where(outlier[:, None], dpos + o_pos, dpos)
        q_err = axisangle_to_quat(drot)
        q_err = np.where(outlier[:, None], quat_multiply(axisangle_to_quat(o_rot), q_err), q_err)
        out["obj_pos"] = pos + dpos
        # World-frame error, applied on the left of the true orientation.
        out["obj_quat"] = canonical_quat(quat_normalize(quat_multiply(q_err, quat)), OBJ_QUAT_REF)
        return out


def estimate_demo_poses(
    obs: dict[str, np.ndarray], seed: int, cfg: PoseNoiseConfig | None = None
) -> dict[str, np.ndarray]:
    """One demo's object poses as the estimator would have tracked them, step by step.

    Parameters
    ----------
    obs : the demo's observations over time: ``obj_pos (T, n, 3)``, ``obj_quat (T, n, 4)`` and
        any other keys (returned unchanged).
    seed : noise seed (one stream per demo, drift carried across its steps).
    cfg : noise parameters (default :class:`PoseNoiseConfig`).

    Returns
    -------
    dict with the same keys and shapes; ``obj_pos`` and ``obj_quat`` estimated (float64).
    """
    pn = PoseNoise(cfg, seed=seed)
    pos = np.asarray(obs["obj_pos"], dtype=np.float64)
    quat = np.asarray(obs["obj_quat"], dtype=np.float64)
    steps = [pn({"obj_pos": pos[t], "obj_quat": quat[t]}) for t in range(pos.shape[0])]
    out = dict(obs)
    if steps:
        out["obj_pos"] = np.stack([x["obj_pos"] for x in steps])
        out["obj_quat"] = np.stack([x["obj_quat"] for x in steps])
    return out


def error_statistics(
    cfg: PoseNoiseConfig | None = None, episodes: int = 200, steps: int = 150, seed: int = 0
) -> dict[str, float]:
    """Position (mm) and rotation (deg) error of the estimates over simulated episodes.

    One object held still for ``steps`` steps per episode (the errors do not depend on the
    pose), ``episodes`` independent streams. Returns mean, median, 95th and 99th percentile of
    the per-step error, the fraction of steps over 2 cm / 10 deg, and the lag-1 autocorrelation
    of one position axis (how slowly the error moves).
    """
    rng = np.random.default_rng(seed)
    pos0 = np.zeros((1, 3))
    quat0 = quat_normalize(rng.standard_normal((1, 4)))
    dp, dr, x = [], [], []
    for e in range(episodes):
        pn = PoseNoise(cfg, seed=seed * 1_000_003 + e)
        for _ in range(steps):
            o = pn({"obj_pos": pos0, "obj_quat": quat0})
            d = o["obj_pos"][0] - pos0[0]
            dp.append(1000.0 * float(np.linalg.norm(d)))
            dr.append(float(np.rad2deg(quat_angle(o["obj_quat"][0], quat0[0]))))
            x.append(float(d[0]))
    dp_a, dr_a, x_a = np.array(dp), np.array(dr), np.array(x).reshape(episodes, steps)
    with np.errstate(invalid="ignore", divide="ignore"):  # no noise: undefined (nan)
        lag1 = float(np.corrcoef(x_a[:, :-1].ravel(), x_a[:, 1:].ravel())[0, 1])
    out = {}
    for name, a in (("pos_mm", dp_a), ("rot_deg", dr_a)):
        out[f"{name}_mean"] = float(a.mean())
        out[f"{name}_median"] = float(np.median(a))
        out[f"{name}_p95"] = float(np.percentile(a, 95))
        out[f"{name}_p99"] = float(np.percentile(a, 99))
    out["frac_pos_over_20mm"] = float(np.mean(dp_a > 20.0))
    out["frac_rot_over_10deg"] = float(np.mean(dr_a > 10.0))
    out["pos_axis_lag1_autocorr"] = lag1
    return out
