"""Scripted experts on privileged simulator state, commanding absolute OSC_POSE targets.

Each expert is a small state machine written as a Python generator of actions: segments move
the commanded pose from where it is to a goal along a minimum-jerk profile (smooth, zero
velocity at both ends), with the gripper command held per segment. Goals are computed from the
simulator state when a segment starts (closed loop at segment boundaries), and the placing
segments re-target every step from the grasped object's pose (closed loop on grasp offsets).

Per-episode randomisation (drawn from the episode's generator): approach heights, lateral
offsets, speeds, pauses and, where the object's symmetry allows, the grasp yaw -- so episodes
do not share one path.

Run ``python -m hpga_fast.envs.experts --task=lift --episodes=100`` to measure success and
steps/s.

Orientation convention: the commanded orientation is ``Rz(yaw) * SITE_DOWN`` where
``SITE_DOWN`` is the grip-site orientation with the fingers pointing down and closing along the
world y axis (yaw = 0). A yaw of psi makes the fingers close along the direction
``psi + 90 deg`` in the table plane. Yaws stay inside (-135, 90) deg: beyond +90 the canonical
action quaternion (vs EEF_QUAT_REF) changes sign.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from hpga_fast.envs import geometry as G
from hpga_fast.envs.registry import (
    SITE_FROM_BODY,
    get_task,
    make_env,
    registered_expert,
    reset_env,
    robomimic_object_vector,
    task_success,
)

log = logging.getLogger(__name__)

# Grip site pointing down, fingers closing along world y: Rx(pi) * SITE_FROM_BODY.
SITE_DOWN = G.quat_multiply(np.array([1.0, 0.0, 0.0, 0.0]), SITE_FROM_BODY)

OPEN, CLOSE = -1.0, 1.0
# Largest wrist yaw (rad) the experts command away from the rest pose.
YAW_LIMIT = np.deg2rad(50.0)


def _wrap(a: float, period: float) -> float:
    """Wrap an angle into [-period/2, period/2)."""
    return (a + 0.5 * period) % period - 0.5 * period


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


class Expert:
    """Base class: holds the commanded pose and yields min-jerk segments.

    Parameters
    ----------
    env : the robosuite env (privileged access to ``env.sim``).
    rng : numpy Generator for this episode's randomisation.
    """

    def __init__(self, env, rng: np.random.Generator):
        self.env = env
        self.rng = rng
        self.raw: dict = {}
        self._gen: Iterator[np.ndarray] | None = None
        self._last: np.ndarray | None = None
        # Per-episode style: one speed for the whole episode (m/s) and pause lengths.
        self.speed = float(rng.uniform(0.18, 0.32))
        self.turn_speed = float(rng.uniform(1.2, 2.0))  # rad/s

    # -- interface -------------------------------------------------------------------------
    def reset(self, raw: dict) -> None:
        """Start an episode from its first raw observation."""
        self.raw = raw
        self.pos = np.array(raw["robot0_eef_pos"], dtype=np.float64)
        if "robot0_eef_quat_site" in raw:
            q = np.asarray(raw["robot0_eef_quat_site"], dtype=np.float64)
        else:
            q = G.quat_multiply(raw["robot0_eef_quat"], SITE_FROM_BODY)
        self.quat = G.quat_normalize(q)
        self.grip = OPEN
        self._gen = self.plan()
        self._last = None

    def act(self, raw: dict) -> np.ndarray:
        """Next action (7,) given the current raw observation."""
        self.raw = raw
        try:
            a = next(self._gen)
        except StopIteration:
            a = self._last if self._last is not None else self._action()
        self._last = a
        return a

    def plan(self) -> Iterator[np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- helpers -----------------------------------------------------------------------------
    def _action(self) -> np.ndarray:
        return G.pose_to_action(self.pos, self.quat, self.grip)[0]

    def down(self, yaw: float) -> np.ndarray:
        return G.quat_multiply(G.quat_from_yaw(yaw), SITE_DOWN)

    def n_steps(self, goal_pos, goal_quat, speed=None, lo=6, hi=80) -> int:
        speed = self.speed if speed is None else speed
        d = np.linalg.norm(np.asarray(goal_pos) - self.pos)
        ang = float(G.quat_angle(goal_quat, self.quat))
        t = max(d / speed, ang / self.turn_speed)
        return int(np.clip(round(t * 20.0), lo, hi))

    def move(self, goal_pos, goal_quat=None, grip=None, n=None, speed=None):
        """Min-jerk segment from the commanded pose to the goal over n steps."""
        goal_pos = np.asarray(goal_pos, dtype=np.float64)
        goal_quat = self.quat if goal_quat is None else G.quat_normalize(goal_quat)
        if grip is not None:
            self.grip = grip
        if n is None:
            n = self.n_steps(goal_pos, goal_quat, speed)
        p0, q0 = self.pos.copy(), self.quat.copy()
        for s in _min_jerk(np.arange(1, n + 1) / n):
            self.pos = p0 + s * (goal_pos - p0)
            self.quat = G.quat_slerp(q0, goal_quat, float(s))
            yield self._action()

    def hold(self, n: int, grip=None):
        if grip is not None:
            self.grip = grip
        for _ in range(int(n)):
            yield self._action()

    def body_pos(self, name: str) -> np.ndarray:
        sim = self.env.sim
        return np.array(sim.data.body_xpos[sim.model.body_name2id(name)])

    def obj(self, key: str) -> np.ndarray:
        return np.asarray(self.raw[key], dtype=np.float64)

    def grip_width(self) -> float:
        q = np.asarray(self.raw["robot0_gripper_qpos"], dtype=np.float64)
        return float(q[0] - q[1])

    def retreat(self, dz: float = 0.08):
        """Open and move up (after a missed grasp)."""
        yield from self.hold(6, grip=OPEN)
        yield from self.move(self.pos + np.array([0.0, 0.0, dz]), grip=OPEN)

    def settle(self, tol: float = 0.01, max_n: int = 15):
        """Hold the command until the grip site is within ``tol`` (m) and 5 deg of it."""
        for _ in range(max_n):
            err = np.linalg.norm(np.asarray(self.raw["robot0_eef_pos"]) - self.pos)
            q = self.raw.get("robot0_eef_quat_site")
            ang = 0.0 if q is None else float(G.quat_angle(q, self.quat))
            if err < tol and ang < np.deg2rad(5.0):
                return
            yield self._action()

    def block_yaw(self, quat_key: str, avoid_key: str | None = None) -> float:
        """Grasp yaw for a box: fingers close across a pair of faces. Among the face pairs
        reachable with a small wrist turn (|yaw| < 50 deg: larger turns make the redundant arm
        reconfigure), prefer the one whose closing axis is across the line to a close neighbour
        (the open fingers then pass beside it), else the one nearer the rest yaw."""
        yaw0 = _wrap(float(G.quat_yaw(self.obj(quat_key))), np.pi / 2)
        cands = [y for y in (yaw0, yaw0 + np.pi / 2, yaw0 - np.pi / 2) if abs(y) < YAW_LIMIT]
        if avoid_key is not None and len(cands) > 1:
            d = self.obj(avoid_key)[:2] - self.obj(quat_key.replace("_quat", "_pos"))[:2]
            if np.linalg.norm(d) < 0.14:
                phi = np.arctan2(d[1], d[0])
                # closing axis at yaw + 90 deg; |cos| of its angle to the neighbour: small is good
                return min(cands, key=lambda y: abs(np.cos(y + np.pi / 2 - phi)))
        return min(cands, key=abs)

    def clear_offset(self, center: np.ndarray, yaw: float, avoid: np.ndarray | None,
                     avoid_half: float = 0.025) -> np.ndarray:
        """Shift (3,) of the grasp point away from a neighbour lying on the closing axis, so
        that the open finger on that side (reaching ~5.8 cm from the grip centre) clears it
        (at most 1.2 cm: the other finger must still pass outside the grasped object)."""
        if avoid is None:
            return np.zeros(3)
        axis = np.array([np.cos(yaw + np.pi / 2), np.sin(yaw + np.pi / 2), 0.0])
        d = np.asarray(avoid, dtype=np.float64)[:3] - center
        along = float(d[:2] @ axis[:2])
        across = float(np.linalg.norm(d[:2] - along * axis[:2]))
        face = abs(along) - avoid_half  # neighbour's near face, along the closing axis
        if across < 0.05 and face < 0.058:
            return -np.sign(along) * axis * float(np.clip(0.058 - face, 0.0, 0.012))
        return np.zeros(3)

    def try_grasp(self, hover, target_fn, q, pos_key: str, min_width: float, lift: float):
        """One grasp attempt: hover, descend to ``target_fn()`` (evaluated after hovering, so it
        sees the object's current pose), close, lift by ``lift``. True if the fingers stopped on
        the object (width > min_width) and it rose with them."""
        rng = self.rng
        yield from self.move(hover, q, OPEN)
        yield from self.settle()
        yield from self.hold(rng.integers(0, 4))
        yield from self.move(target_fn(), q, OPEN, speed=self.speed * rng.uniform(0.5, 0.8))
        yield from self.settle(0.005, 10)
        yield from self.hold(rng.integers(1, 4))
        z0 = float(self.obj(pos_key)[2])
        yield from self.hold(rng.integers(10, 14), grip=CLOSE)
        yield from self.move(self.pos + np.array([0.0, 0.0, lift]),
                             speed=self.speed * rng.uniform(0.5, 0.8))
        return self.grip_width() > min_width and self.obj(pos_key)[2] > z0 + 0.5 * lift

    def grasp_block(self, pos_key: str, quat_key: str, half: float, avoid_key: str | None = None,
                    tries: int = 3, lift: float = 0.05):
        """Grasp a box from above (faces aligned), retrying a grasp that does not lift it.
        Returns (via StopIteration) whether the box is held."""
        rng = self.rng
        for _ in range(tries):
            p = self.obj(pos_key)
            yaw = self.block_yaw(quat_key, avoid_key) + rng.uniform(-0.05, 0.05)
            q = self.down(yaw)
            hover = p + np.array([*rng.normal(0, 0.01, 2), rng.uniform(0.06, 0.12)])

            def target(yaw=yaw):
                p = self.obj(pos_key)
                avoid = self.obj(avoid_key) if avoid_key is not None else None
                return (p + np.array([0.0, 0.0, rng.uniform(-0.2, 0.2) * half])
                        + self.clear_offset(p, yaw, avoid))

            if (yield from self.try_grasp(hover, target, q, pos_key, half, lift)):
                return True
            yield from self.retreat()
        return False


class LiftExpert(Expert):
    """Lift: grasp the cube and raise it."""

    def plan(self):
        half = 0.02
        yield from self.grasp_block("cube_pos", "cube_quat", half)
        up = self.pos + np.array([*self.rng.normal(0, 0.02, 2), self.rng.uniform(0.12, 0.2)])
        yield from self.move(up, grip=CLOSE)
        yield from self.hold(30)


class StackExpert(Expert):
    """Stack: grasp cubeA, carry it above cubeB, lower it on top and release."""

    def plan(self):
        rng = self.rng
        yield from self.grasp_block("cubeA_pos", "cubeA_quat", 0.02, avoid_key="cubeB_pos")
        up = self.pos + np.array([0.0, 0.0, rng.uniform(0.08, 0.14)])
        yield from self.move(up, grip=CLOSE)
        b = self.obj("cubeB_pos")
        # Offset between the grip site and the held cube, kept while placing.
        off = self.pos - self.obj("cubeA_pos")
        # Carry height: cubeA bottom clears cubeB top by a random margin.
        z_carry = b[2] + 0.025 + 0.02 + rng.uniform(0.04, 0.08) + off[2]
        above = np.array([b[0] + off[0], b[1] + off[1], z_carry])
        yaw_b = _wrap(float(G.quat_yaw(self.obj("cubeB_quat"))), np.pi / 2)
        yaw_now = float(G.quat_yaw(G.quat_multiply(self.quat, G.quat_conjugate(SITE_DOWN))))
        # Turning the held cube to cubeB's yaw is not needed for success; a partial turn
        # varies the motion.
        yaw = yaw_now + rng.uniform(0.0, 1.0) * _wrap(yaw_b - yaw_now, np.pi / 2)
        q = self.down(float(np.clip(yaw, -YAW_LIMIT, YAW_LIMIT)))
        yield from self.move(above, q)
        yield from self.hold(rng.integers(1, 4))
        # Lower with the target re-computed from the live cube poses.
        n = int(rng.integers(18, 28))
        p0 = self.pos.copy()
        for s in _min_jerk(np.arange(1, n + 1) / n):
            b = self.obj("cubeB_pos")
            a = self.obj("cubeA_pos")
            off = self.pos - a
            goal = np.array([b[0] + off[0], b[1] + off[1], b[2] + 0.025 + 0.02 + 0.004 + off[2]])
            self.pos = p0 + s * (goal - p0)
            yield self._action()
        yield from self.hold(rng.integers(2, 5))
        yield from self.hold(rng.integers(6, 10), grip=OPEN)
        up = self.pos + np.array([0.0, 0.0, rng.uniform(0.06, 0.1)])
        yield from self.move(up, grip=OPEN)
        yield from self.hold(30)


class CanExpert(Expert):
    """PickPlaceCan: grasp the can from above and drop it into its bin quadrant."""

    def plan(self):
        rng = self.rng
        env = self.env
        for _ in range(3):
            can = self.obj("Can_pos")
            q = self.down(rng.uniform(-0.7, 0.7))  # a cylinder: any yaw works; vary it
            hover = can + np.array([*rng.normal(0, 0.01, 2), rng.uniform(0.08, 0.14)])

            def target():
                return self.obj("Can_pos") + np.array([0.0, 0.0, rng.uniform(0.0, 0.02)])

            if (yield from self.try_grasp(hover, target, q, "Can_pos", 0.03, 0.06)):
                break
            yield from self.retreat()
        z_carry = rng.uniform(1.0, 1.08)
        yield from self.move(self.pos + np.array([0, 0, z_carry - self.pos[2]]), grip=CLOSE)
        # Target: this object's quadrant of bin 2, with a random spot near its centre.
        target = np.array(env.target_bin_placements[env.object_to_id["can"]], dtype=np.float64)
        off = self.pos - self.obj("Can_pos")
        drop_xy = target[:2] + rng.uniform(-0.03, 0.03, 2) + off[:2]
        via = np.array([*(0.5 * (self.pos[:2] + drop_xy)), z_carry + rng.uniform(0.0, 0.04)])
        yield from self.move(via, self.down(rng.uniform(-0.5, 0.5)))
        yield from self.move(np.array([*drop_xy, z_carry]))
        # Lower until the can's bottom is ~2-4 cm above the bin floor, then open.
        z_drop = target[2] + 0.06 + rng.uniform(0.02, 0.04) + off[2]
        yield from self.move(np.array([*drop_xy, z_drop]), speed=self.speed * 0.7)
        yield from self.hold(rng.integers(1, 4))
        yield from self.hold(rng.integers(6, 10), grip=OPEN)
        yield from self.move(self.pos + np.array([0, 0, rng.uniform(0.08, 0.12)]), grip=OPEN)
        yield from self.hold(30)


class SquareExpert(Expert):
    """NutAssemblySquare: grasp the nut's handle, align the nut's yaw with the square peg,
    lower it around the peg and release."""

    def plan(self):
        rng = self.rng
        env = self.env
        nut = env.nuts[env.nut_id]
        handle_site = env.sim.model.site_name2id(nut.important_sites["handle"])
        peg = self.body_pos("peg1")  # the square peg (robosuite: peg1 <-> SquareNut)
        theta = float(G.quat_yaw(self.obj("SquareNut_quat")))  # centre -> handle direction
        # Fingers must close across the handle: psi = theta (mod 180 deg).
        psi = _wrap(theta, np.pi)
        q = self.down(psi)
        for _ in range(3):
            handle = np.array(env.sim.data.site_xpos[handle_site])
            hover = handle + np.array([*rng.normal(0, 0.005, 2), rng.uniform(0.06, 0.1)])

            def target():
                # Grip the handle's middle-to-outer part, a little above the table.
                handle = np.array(env.sim.data.site_xpos[handle_site])
                th = float(G.quat_yaw(self.obj("SquareNut_quat")))
                direc = np.array([np.cos(th), np.sin(th), 0.0])
                return handle + direc * rng.uniform(-0.004, 0.008) + np.array([0, 0, 0.003])

            if (yield from self.try_grasp(hover, target, q, "SquareNut_pos", 0.015, 0.05)):
                break
            yield from self.retreat()
            theta = float(G.quat_yaw(self.obj("SquareNut_quat")))
            psi = _wrap(theta, np.pi)
            q = self.down(psi)
        # Lift clear of the peg top (z 0.95).
        yield from self.move(self.pos + np.array([0, 0, rng.uniform(1.04, 1.1) - self.pos[2]]))
        # Nut yaw to a multiple of 90 deg (square peg), turning the gripper the short way that
        # keeps its yaw near zero.
        theta = float(G.quat_yaw(self.obj("SquareNut_quat")))
        delta0 = _wrap(-theta, np.pi / 2)
        cands = [delta0 + k * np.pi / 2 for k in (-1, 0, 1)]
        delta = min(cands, key=lambda d: abs(psi + d))
        q = self.down(psi + delta)
        # Carry: place the nut centre above the peg given the current grasp offset; the offset
        # rotates with the gripper.
        rot = G.quat_from_yaw(delta)
        off = G.quat_rotate(rot, self.pos - self.obj("SquareNut_pos"))
        above = np.array([peg[0] + off[0], peg[1] + off[1], self.pos[2]])
        yield from self.move(above, q)
        yield from self.hold(rng.integers(3, 6))
        # Fine alignment and descent, re-targeted every step from the live nut pose.
        n = int(rng.integers(30, 40))
        z0 = self.pos[2]
        z_end = 0.86 + (self.pos[2] - self.obj("SquareNut_pos")[2])
        for i in range(n + 6):
            s = _min_jerk(np.array(min(i + 1, n) / n))
            nutp = self.obj("SquareNut_pos")
            err = peg[:2] - nutp[:2]
            xy = self.pos[:2] + 0.3 * np.clip(err, -0.01, 0.01)
            self.pos = np.array([xy[0], xy[1], z0 + s * (z_end - z0)])
            yield self._action()
        yield from self.hold(rng.integers(6, 10), grip=OPEN)
        yield from self.move(self.pos + np.array([0, 0, rng.uniform(0.08, 0.12)]), grip=OPEN)
        yield from self.hold(30)


EXPERTS: dict[str, type[Expert]] = {
    "lift": LiftExpert,
    "stack": StackExpert,
    "can": CanExpert,
    "square": SquareExpert,
}


def get_expert(task: str) -> type[Expert]:
    """Expert class of a task (built-ins here, others from :func:`registry.register_task`)."""
    spec = get_task(task)
    cls = EXPERTS.get(spec.name) or registered_expert(spec.name)
    if cls is None:
        raise ValueError(f"no scripted expert for task {spec.name!r}; have {sorted(EXPERTS)}")
    return cls


# Raw observation keys stored per step (robomimic low_dim names), beyond the object keys.
ROBOT_KEYS = (
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_eef_quat_site",
    "robot0_gripper_qpos",
    "robot0_gripper_qvel",
    "robot0_joint_pos",
    "robot0_joint_pos_cos",
    "robot0_joint_pos_sin",
    "robot0_joint_vel",
)


@dataclass
class Episode:
    """One expert episode. Arrays are over the T executed actions; ``obs[k][t]`` and
    ``states[t]`` are taken *before* ``actions[t]``."""

    seed: int
    success: bool
    length: int
    actions: np.ndarray  # (T, 7)
    rewards: np.ndarray  # (T,)
    states: np.ndarray  # (T, n_state) robosuite flattened sim states
    obs: dict[str, np.ndarray] = field(default_factory=dict)  # raw key -> (T, ...)
    steps_per_s: float = 0.0
    # The same keys after the last action (robomimic's next_obs of the last step), (...).
    final_obs: dict[str, np.ndarray] = field(default_factory=dict)


def run_expert_episode(env, task: str, seed: int, max_steps: int | None = None,
                       record: bool = True, tail: int = 0, expert_cls=None) -> Episode:
    """Reset ``env`` to episode ``seed`` and run the task's expert until success or the limit.

    Parameters
    ----------
    env : env from :func:`make_env` for ``task``.
    seed : episode seed (placements and the expert's randomisation both derive from it).
    max_steps : step limit (default: TaskSpec.max_steps).
    record : keep observations, states and actions (False: only outcome and length).
    tail : extra steps recorded after the first success (0: stop at success).
    expert_cls : ``expert_cls(env, rng)`` with ``reset``/``act`` (default: the task's scripted
        expert; see :func:`hpga_fast.envs.teleop.expert_class`).
    """
    spec = get_task(task)
    max_steps = spec.max_steps if max_steps is None else int(max_steps)
    raw = reset_env(env, seed)
    # A separate stream for the expert so that its draws do not shift the env's placements.
    cls = get_expert(spec.name) if expert_cls is None else expert_cls
    expert = cls(env, np.random.default_rng([int(seed), 7]))
    expert.reset(raw)
    keys = [k for k in ROBOT_KEYS if k in raw]
    keys += [f"{o}_{s}" for o in spec.objects for s in ("pos", "quat")]
    keys += list(spec.extra_scalars)
    obs: dict[str, list] = {k: [] for k in keys}
    # robomimic's flat object vector: its documented layout, else robosuite's object-state.
    has_layout = robomimic_object_vector(spec.name, raw) is not None
    has_object = has_layout or "object-state" in raw
    if has_object:
        obs["object"] = []

    def object_vec(r):
        if has_layout:
            return robomimic_object_vector(spec.name, r)
        return np.asarray(r["object-state"], dtype=np.float64)

    actions, rewards, states = [], [], []
    success, left = False, None
    t0 = time.perf_counter()
    steps = 0
    for _ in range(max_steps):
        a = expert.act(raw)
        if record:
            for k in keys:
                obs[k].append(np.array(raw[k], dtype=np.float64).reshape(-1))
            if has_object:
                obs["object"].append(object_vec(raw))
            states.append(np.array(env.sim.get_state().flatten()))
            actions.append(a)
        raw, r, _, _ = env.step(a)
        steps += 1
        if record:
            rewards.append(float(r))
        if not success and task_success(env):
            success = True
            left = tail
        if success:
            if left <= 0:
                break
            left -= 1
    dt = time.perf_counter() - t0
    ep = Episode(seed=int(seed), success=success, length=steps,
                 actions=np.asarray(actions).reshape(-1, 7), rewards=np.asarray(rewards),
                 states=np.asarray(states), steps_per_s=steps / max(dt, 1e-9))
    if record:
        ep.obs = {k: np.stack(v) for k, v in obs.items()}
        ep.final_obs = {k: np.array(raw[k], dtype=np.float64).reshape(-1) for k in keys}
        if has_object:
            ep.final_obs["object"] = object_vec(raw)
    return ep


def replay_actions(env, state0: np.ndarray, actions: np.ndarray) -> tuple[bool, int]:
    """Replay ``actions`` (T, 7) from the flattened sim state ``state0``.

    Follows robosuite's reset-to pattern: reset, load the state, forward. Returns
    (success at any step, first success step or -1).
    """
    env.reset()
    env.sim.set_state_from_flattened(np.asarray(state0, dtype=np.float64))
    env.sim.forward()
    for t, a in enumerate(np.asarray(actions)):
        env.step(a)
        if task_success(env):
            return True, t
    return False, -1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Measure a scripted expert's success rate.")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    from tqdm import tqdm

    env = make_env(args.task, args.seed)
    ok, steps, lengths = 0, 0, []
    failed = []
    t0 = time.perf_counter()
    for i in tqdm(range(args.episodes), desc=f"expert {args.task}"):
        ep = run_expert_episode(env, args.task, args.seed + i, record=False)
        ok += ep.success
        steps += ep.length
        if ep.success:
            lengths.append(ep.length)
        else:
            failed.append(args.seed + i)
    dt = time.perf_counter() - t0
    log.info("task=%s success=%d/%d (%.3f) mean_len=%.1f env_steps/s=%.1f failed_seeds=%s",
             args.task, ok, args.episodes, ok / args.episodes,
             float(np.mean(lengths)) if lengths else float("nan"), steps / dt, failed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
