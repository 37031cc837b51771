"""Teleoperator-style experts: the arm driven as a person with a 6-DoF input device drives it.

The scripted experts (:mod:`hpga_fast.envs.experts`, :mod:`hpga_fast.envs.mug_expert`) move the
commanded pose along planned minimum-jerk curves. Here the same task logic supplies only the
*sub-goals* (hover above the object, descend, lift, carry, ...); an :class:`Operator` gets there
the way a person does through a SpaceMouse or phone interface:

* every control step a velocity command towards the sub-goal, proportional to the error the
  operator saw ``delay`` steps ago (reaction delay), saturated at a per-episode speed, passed
  through a first-order low-pass filter (device and hand inertia) and integrated into the
  commanded pose -- so moves end with overshoot and correction when gain and delay are high;
* a small low-frequency hand tremor on the velocity;
* pauses (holding still for a fraction of a second) before some moves;
* deliberate overshoot past coarse goals, then a correction;
* gripper presses that come a few steps late;
* occasionally a failed grasp (closing too high) that the task logic detects and retries;
* per-episode strategy: approach side (straight down or through a via point on one side),
  grasp yaw among the object's symmetries, rotate first / translate first / both together.

Actions stay absolute OSC_POSE targets (the controller the files record): the operator's delta
commands are integrated into the target pose, as a device that sends deltas to the robot does.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from hpga_fast.envs import geometry as G
from hpga_fast.envs.experts import (
    CLOSE,
    OPEN,
    YAW_LIMIT,
    CanExpert,
    Expert,
    LiftExpert,
    SquareExpert,
    StackExpert,
    _wrap,
)
from hpga_fast.envs.mug_expert import MugExpert

APPROACHES = ("top", "left", "right", "front", "back")
ORDERS = ("together", "rotate_first", "translate_first")
# xy direction of the via point for each approach side (world frame; the robot stands at -x).
_SIDE = {"left": (0.0, 1.0), "right": (0.0, -1.0), "front": (-1.0, 0.0), "back": (1.0, 0.0)}


@dataclasses.dataclass(frozen=True)
class OperatorStyle:
    """One episode's operator: how fast, how reactive, which strategy.

    Attributes
    ----------
    speed, turn_speed : velocity limits (m/s, rad/s).
    gain : proportional gain of the velocity command (1/s).
    alpha : low-pass coefficient (v <- alpha v + (1 - alpha) u).
    delay : reaction delay in control steps.
    tremor : std of the hand tremor added to the velocity (m/s).
    pause_prob, overshoot_prob, fail_prob : per-move pause, per-coarse-move overshoot and
        first-grasp failure probabilities.
    grip_lag : largest extra steps before a gripper press takes effect.
    approach : one of APPROACHES; order : one of ORDERS.
    """

    speed: float
    turn_speed: float
    gain: float
    alpha: float
    delay: int
    tremor: float
    pause_prob: float
    overshoot_prob: float
    fail_prob: float
    grip_lag: int
    approach: str
    order: str

    @classmethod
    def sample(cls, rng: np.random.Generator) -> OperatorStyle:
        u = rng.uniform
        return cls(
            speed=u(0.25, 0.45), turn_speed=u(1.2, 2.0), gain=u(4.5, 6.0), alpha=u(0.2, 0.4),
            delay=int(rng.integers(1, 3)), tremor=u(0.002, 0.008), pause_prob=u(0.05, 0.15),
            overshoot_prob=u(0.2, 0.5), fail_prob=0.15, grip_lag=int(rng.integers(2, 7)),
            approach=str(rng.choice(APPROACHES)), order=str(rng.choice(ORDERS)),
        )


class Operator:
    """Closed-loop velocity driver of a commanded pose (one control step per :meth:`step`).

    Parameters
    ----------
    style : the episode's :class:`OperatorStyle`.
    rng : generator for the tremor.
    freq : control rate (Hz).
    """

    def __init__(self, style: OperatorStyle, rng: np.random.Generator, freq: float = 20.0):
        self.style, self.rng, self.dt = style, rng, 1.0 / freq
        self.tremor_state = np.zeros(3)
        self.begin(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    def begin(self, pos: np.ndarray, quat: np.ndarray, precise: bool = False) -> None:
        """Start a move from rest at the commanded pose (pos (3,), quat (4,) xyzw)."""
        d = 1 if precise else self.style.delay  # a careful operator watches closely
        self.seen = deque([(np.array(pos), np.array(quat))] * (d + 1), maxlen=d + 1)
        self.v = np.zeros(3)
        self.w = np.zeros(3)

    def step(self, pos, quat, goal_pos, goal_quat, vmax: float, wmax: float):
        """One step of the commanded pose towards the goal.

        Returns
        -------
        (pos (3,), quat (4,), position error (m), rotation error (rad)) after the step; the
        errors are of the new pose, so the caller can stop when both are small.
        """
        s = self.style
        old_p, old_q = self.seen[0]
        e_p = np.asarray(goal_pos) - old_p
        e_r = G.quat_to_axisangle(G.quat_multiply(goal_quat, G.quat_conjugate(old_q)))
        u_p = s.gain * e_p
        u_r = s.gain * e_r
        # Translate / rotate ordering: the other motion waits until this one is nearly done.
        if s.order == "rotate_first" and np.linalg.norm(e_r) > np.deg2rad(8.0):
            u_p *= 0.15
        elif s.order == "translate_first" and np.linalg.norm(e_p) > 0.02:
            u_r *= 0.15
        u_p = _clip_norm(u_p, vmax)
        u_r = _clip_norm(u_r, wmax)
        self.tremor_state = 0.9 * self.tremor_state + np.sqrt(1 - 0.81) * self.rng.normal(
            0.0, s.tremor, 3)
        self.v = s.alpha * self.v + (1.0 - s.alpha) * u_p + self.tremor_state
        self.w = s.alpha * self.w + (1.0 - s.alpha) * u_r
        pos = np.asarray(pos) + self.v * self.dt
        quat = G.quat_normalize(G.quat_multiply(G.axisangle_to_quat(self.w * self.dt), quat))
        self.seen.append((pos.copy(), quat.copy()))
        err_p = float(np.linalg.norm(np.asarray(goal_pos) - pos))
        err_r = float(G.quat_angle(goal_quat, quat))
        return pos, quat, err_p, err_r


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def max_drive_steps(dist: float, ang: float, vmax: float, wmax: float) -> int:
    """Step cap of one drive: three times the saturated-speed time plus 2 s."""
    return int(3.0 * 20.0 * max(dist / vmax, ang / wmax)) + 40


class TeleopMixin:
    """Replaces an :class:`Expert`'s min-jerk moves by operator-driven ones.

    Subclass as ``class X(TeleopMixin, LiftExpert)``: the task's ``plan`` stays as written;
    ``move``, ``hold`` and ``try_grasp`` change. ``miss_dz`` is how far above the grasp point a
    deliberately failed grasp closes (clear of the object's top).
    """

    miss_dz = 0.04

    def __init__(self, env, rng: np.random.Generator):
        Expert.__init__(self, env, rng)
        self.style = OperatorStyle.sample(rng)
        self.op = Operator(self.style, rng, float(getattr(env, "control_freq", 20.0)))
        self.speed, self.turn_speed = self.style.speed, self.style.turn_speed
        self.grasps = 0

    # -- moves ---------------------------------------------------------------------------
    def _drive(self, goal_pos, goal_quat, vmax: float, tol: float, precise: bool):
        wmax = self.style.turn_speed * (vmax / self.style.speed)
        dist = float(np.linalg.norm(goal_pos - self.pos))
        ang = float(G.quat_angle(goal_quat, self.quat))
        self.op.begin(self.pos, self.quat, precise)
        for _ in range(max_drive_steps(dist, ang, vmax, wmax)):
            self.pos, self.quat, e_p, e_r = self.op.step(self.pos, self.quat, goal_pos,
                                                         goal_quat, vmax, wmax)
            yield self._action()
            if e_p < tol and e_r < np.deg2rad(3.0) and np.linalg.norm(self.op.v) < 0.02:
                break

    def move(self, goal_pos, goal_quat=None, grip=None, n=None, speed=None):
        """Drive to the goal (``n`` is ignored: the operator stops when there)."""
        rng = self.rng
        goal_pos = np.asarray(goal_pos, dtype=np.float64)
        goal_quat = self.quat if goal_quat is None else G.quat_normalize(goal_quat)
        if grip is not None and grip != self.grip:
            yield from self.hold(0, grip=grip)
        # A slower-than-nominal move is a careful one: slower, smaller tolerance, no overshoot.
        precise = speed is not None and speed < 0.95 * self.style.speed
        vmax = self.style.speed if speed is None else float(speed)
        if rng.random() < self.style.pause_prob:
            yield from self.hold(rng.integers(3, 12))
        d = goal_pos - self.pos
        if not precise and np.linalg.norm(d) > 0.05 and rng.random() < self.style.overshoot_prob:
            over = goal_pos + d / np.linalg.norm(d) * rng.uniform(0.01, 0.03)
            yield from self._drive(over, goal_quat, vmax, 0.01, False)
        yield from self._drive(goal_pos, goal_quat, vmax, 0.004 if precise else 0.015, precise)

    def hold(self, n: int, grip=None):
        if grip is not None and grip != self.grip:
            # The press comes a little late: keep still with the old command first.
            for _ in range(int(self.rng.integers(0, self.style.grip_lag + 1))):
                yield self._action()
            self.grip = grip
        for _ in range(int(n)):
            yield self._action()

    # -- strategies ------------------------------------------------------------------------
    def block_yaw(self, quat_key: str, avoid_key: str | None = None) -> float:
        """Any face pair reachable with a small wrist turn (a person picks one, not always the
        nearest), except that a close neighbour keeps the scripted choice."""
        if avoid_key is not None:
            d = self.obj(avoid_key)[:2] - self.obj(quat_key.replace("_quat", "_pos"))[:2]
            if np.linalg.norm(d) < 0.14:
                return super().block_yaw(quat_key, avoid_key)
        yaw0 = _wrap(float(G.quat_yaw(self.obj(quat_key))), np.pi / 2)
        cands = [y for y in (yaw0, yaw0 + np.pi / 2, yaw0 - np.pi / 2) if abs(y) < YAW_LIMIT]
        return float(cands[int(self.rng.integers(len(cands)))])

    def try_grasp(self, hover, target_fn, q, pos_key: str, min_width: float, lift: float):
        rng = self.rng
        self.grasps += 1
        side = self.style.approach
        if side != "top":
            # Come in from one side: a via point beside and a little below the hover point.
            dx, dy = _SIDE[side]
            r = rng.uniform(0.05, 0.09)
            obj_z = float(self.obj(pos_key)[2])
            via = np.array([hover[0] + r * dx, hover[1] + r * dy,
                            max(hover[2] - 0.03, obj_z + 0.06)])
            yield from self.move(via, q, OPEN)
        miss = self.grasps == 1 and rng.random() < self.style.fail_prob
        if miss:  # close too high: the task logic sees an empty hand and retries
            def aim():
                return target_fn() + np.array([0.0, 0.0, self.miss_dz])
        else:
            aim = target_fn
        return (yield from Expert.try_grasp(self, hover, aim, q, pos_key, min_width, lift))


class TeleopLift(TeleopMixin, LiftExpert):
    """Lift, teleoperator-style."""


class TeleopStack(TeleopMixin, StackExpert):
    """Stack, teleoperator-style."""


class TeleopCan(TeleopMixin, CanExpert):
    """PickPlaceCan, teleoperator-style (the can's top is ~6 cm above its centre)."""

    miss_dz = 0.085


class TeleopSquare(TeleopMixin, SquareExpert):
    """NutAssemblySquare, teleoperator-style (the handle is 1 cm thick)."""

    miss_dz = 0.03


# Mug phases the operator performs carefully (slow, tight tolerance).
_MUG_PRECISE = ("descend", "grasp", "lower", "place", "down_handle", "push")


class TeleopMugExpert:
    """Mug-in-drawer, teleoperator-style: :class:`MugExpert`'s stages give the sub-goals (each
    segment's end pose), the :class:`Operator` drives there; holds, settling and retries are the
    scripted expert's. Same interface as :class:`hpga_fast.envs.mug_expert.MugDrawerExpert`."""

    def __init__(self, env, rng: np.random.Generator):
        self.env, self.rng = env, rng
        self.style = OperatorStyle.sample(rng)
        self.op = Operator(self.style, rng, float(getattr(env, "control_freq", 20.0)))
        self.expert = MugExpert(speed=self.style.speed)

    @property
    def phase(self) -> str:
        return self.expert.phase

    def reset(self, raw: dict) -> None:
        ex = self.expert
        ex.reset(self.env, self.rng)
        self.h_pos = ex.cmd_pos.copy()
        self.h_quat = ex.cmd_rot.as_quat()
        self.arrived, self.n, self.cap, self.wait = True, 0, 0, 0
        self.missed = self.rng.random() >= self.style.fail_prob  # True: no deliberate miss

    def _start_segment(self) -> None:
        ex, s = self.expert, self.style
        if ex.phase == "descend" and not self.missed:
            # Close too high once: MugExpert's lift check sees no mug and retries.
            self.missed = True
            up = np.array([0.0, 0.0, 0.06])
            ex.seg = dataclasses.replace(ex.seg, p1=ex.seg.p1 + up)
            for i, (name, seg) in enumerate(ex.queue):
                if name == "grasp":
                    ex.queue[i] = (name, dataclasses.replace(seg, p0=seg.p0 + up, p1=seg.p1 + up))
        precise = ex.phase in _MUG_PRECISE
        self.vmax = s.speed * (0.5 if precise else 1.0)
        self.wmax = s.turn_speed * (0.5 if precise else 1.0)
        self.tol = 0.003 if precise else 0.008
        dist = float(np.linalg.norm(ex.seg.p1 - self.h_pos))
        ang = float(G.quat_angle(ex.seg.r1.as_quat(), self.h_quat))
        self.arrived = dist < self.tol and ang < np.deg2rad(3.0)
        self.cap = max_drive_steps(dist, ang, self.vmax, self.wmax)
        self.n = 0
        self.wait = int(self.rng.integers(3, 12)) if self.rng.random() < s.pause_prob else 0
        if ex.seg.grip != ex.grip:
            self.wait += int(self.rng.integers(0, s.grip_lag + 1))
        self.op.begin(self.h_pos, self.h_quat, precise)
        if self.arrived:
            ex.t = ex.seg.steps

    def act(self, raw: dict) -> np.ndarray:
        ex, env = self.expert, self.env
        grip_before = ex.grip
        while self.arrived and ex._segment_done(env):
            ex._plan_next(raw, env)
            ex.grip = grip_before
            self._start_segment()
        seg = ex.seg
        grip = ex.grip
        if self.wait > 0:
            self.wait -= 1
        elif not self.arrived:
            goal_q = seg.r1.as_quat()
            self.h_pos, self.h_quat, e_p, e_r = self.op.step(
                self.h_pos, self.h_quat, seg.p1, goal_q, self.vmax, self.wmax)
            self.n += 1
            grip = seg.grip
            if (e_p < self.tol and e_r < np.deg2rad(3.0) and np.linalg.norm(self.op.v) < 0.02) \
                    or self.n >= self.cap:
                self.arrived = True
                ex.t = seg.steps  # the move is over; MugExpert's hold and settling follow
        else:
            ex.t += 1
            grip = seg.grip
        ex.grip = grip
        ex.cmd_pos, ex.cmd_rot = self.h_pos.copy(), Rotation.from_quat(self.h_quat)
        return ex._to_action(env, self.h_pos, Rotation.from_quat(self.h_quat), grip)


TELEOP_EXPERTS = {
    "lift": TeleopLift,
    "stack": TeleopStack,
    "can": TeleopCan,
    "square": TeleopSquare,
    "mug": TeleopMugExpert,
}

STYLES = ("scripted", "teleop")


def expert_class(task: str, style: str):
    """Expert class of ``task`` for a demonstration ``style`` ("scripted" or "teleop")."""
    from hpga_fast.envs.experts import get_expert
    from hpga_fast.envs.registry import get_task

    name = get_task(task).name
    if style == "scripted":
        return get_expert(name)
    if style == "teleop":
        if name not in TELEOP_EXPERTS:
            raise ValueError(f"no teleop-style expert for task {name!r}; have "
                             f"{sorted(TELEOP_EXPERTS)}")
        return TELEOP_EXPERTS[name]
    raise ValueError(f"unknown demo style {style!r}; valid: {list(STYLES)}")


__all__ = ["CLOSE", "OPEN", "Operator", "OperatorStyle", "TELEOP_EXPERTS", "expert_class"]
