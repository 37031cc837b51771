"""Scripted expert for the Mug-in-drawer task, on privileged simulator state.

The expert commands absolute grip-site targets (robosuite OSC_POSE with ``input_type="absolute"``:
position, axis-angle orientation, gripper in [-1, 1] with 1 = close). Its motion is a chain of
minimum-jerk segments between waypoints, so the commanded targets are smooth; waypoint offsets,
heights, speeds and pauses are drawn per episode from the generator passed to :meth:`reset`, so
two episodes never follow one identical path.

Plan: approach above the mug with the fingers closing perpendicular to its handle, descend, grasp
the body below the rim, lift, carry it over the exposed part of the open drawer while turning the
fingers to close along the drawer's width (the hand then clears the drawer walls), lower it to
the drawer bottom (closed loop on the observed mug-in-hand offset), release, rise, go in front of
the drawer handle, and push the drawer closed. A failed grasp (mug not lifted) sends the expert
back to the approach; an incomplete push is repeated.

``python -m hpga_fast.envs.mug_check`` runs it in the environment and logs its success rate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

logger = logging.getLogger(__name__)

#: Gripper commands of robosuite's Panda gripper.
OPEN, CLOSE = -1.0, 1.0

#: Drawer-handle geometry from cabinet.xml (metres): handle bar x minus the drawer's inner
#: front face x, the handle bar radius, and where the bar sits when the drawer is closed.
HANDLE_TO_INNER_FRONT = 0.040
HANDLE_BAR_RADIUS = 0.007
#: Half of the closed fingers' extent along the push direction (Panda finger width ~2 cm).
FINGER_HALF_DEPTH = 0.010
#: Mug half height, outer radius and reach from its axis to the handle's outer side (mug.xml).
MUG_HALF_HEIGHT = 0.035
MUG_RADIUS = 0.033
MUG_REACH = 0.0565
#: Lower end of the grasp-yaw window (site x-axis heading, rad); see ``_plan_stage``.
YAW_LO = -np.pi / 18
#: Settling tolerances of the grip site (m, rad), see :class:`Segment`.
SETTLE_POS, SETTLE_ROT = 0.008, 0.08
#: Wrist turn rate of the plan (rad/s): faster turns make the OSC lag in position.
TURN_RATE = np.pi / 3


def down_rotation(yaw: float) -> np.ndarray:
    """Grip-site rotation pointing the fingers down, their closing axis at ``yaw`` in world xy.

    Parameters
    ----------
    yaw : float
        Angle of the site's x-axis (the Panda's finger-closing axis) about world z, radians.

    Returns
    -------
    np.ndarray
        (3, 3) rotation matrix with columns (x, y, z) of the site frame: z = -world z.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def min_jerk(s: float) -> float:
    """Minimum-jerk time scaling: 0 → 1 with zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


@dataclass
class Segment:
    """A smooth move of the commanded pose, then a hold.

    Attributes
    ----------
    p0, p1 : np.ndarray
        Start and end positions (3,), world frame.
    r0, r1 : Rotation
        Start and end orientations of the grip site.
    steps : int
        Control steps of the move.
    grip : float
        Gripper command during the segment.
    hold : int
        Extra steps holding the end pose (lets the gripper close or the arm settle).
    settle : int
        After the hold, up to this many more steps holding the end pose until the grip site
        is within ``SETTLE_POS`` / ``SETTLE_ROT`` of it (the OSC lags behind large moves,
        especially wrist turns; the next stage must not start from a lagging hand).
    """

    p0: np.ndarray
    p1: np.ndarray
    r0: Rotation
    r1: Rotation
    steps: int
    grip: float
    hold: int = 0
    settle: int = 0

    def __post_init__(self):
        self._slerp = Slerp([0.0, 1.0], Rotation.concatenate([self.r0, self.r1]))

    def pose(self, t: int) -> tuple[np.ndarray, Rotation]:
        """Commanded pose ``t`` steps into the segment."""
        s = min_jerk((t + 1) / max(self.steps, 1))
        return self.p0 + s * (self.p1 - self.p0), self._slerp([s])[0]

    @property
    def length(self) -> int:
        return self.steps + self.hold


class MugExpert:
    """Scripted expert for ``MugDrawer``.

    Use: ``expert.reset(env, rng)`` right after ``env.reset()``, then
    ``action = expert.act(obs, env)`` every step. Actions are 7-D absolute OSC_POSE targets in
    the controller's input frame (world or robot base, read from the env's controller).

    Parameters
    ----------
    speed : float
        Nominal Cartesian speed of free moves, m/s (scaled per episode).
    """

    def __init__(self, speed: float = 0.35):
        self.speed = speed
        self.rng = np.random.default_rng()
        self.phase = "idle"
        self.retries = 0

    # ----------------------------------------------------------------- helpers
    def _sample_params(self) -> None:
        """Per-episode randomisation of the plan."""
        u = self.rng.uniform
        self.p = {
            "speed": self.speed * u(0.8, 1.2),
            "hover": u(0.08, 0.12),  # approach height above the grasp point
            "grasp_dz": u(-0.004, 0.004),  # grasp point below/above the mug centre
            "grasp_hold": int(self.rng.integers(6, 10)),
            "lift_z": u(0.99, 1.03),  # grip-site height while carrying
            "place_dx": u(-0.008, 0.008),
            "place_dy": u(-0.012, 0.012),
            "place_drop": u(0.002, 0.005),  # release this far above the drawer bottom
            "release_hold": int(self.rng.integers(5, 9)),
            "rise_z": u(0.96, 1.0),
            "push_dy": u(-0.03, 0.03),  # where along the handle bar the fingers push
            "push_dz": u(-0.005, 0.005),
            "push_speed": u(0.12, 0.18),
            "retreat": u(0.05, 0.09),
        }

    def _duration(self, p0: np.ndarray, p1: np.ndarray, speed: float, r0=None, r1=None) -> int:
        """Steps for a move at ``speed`` (m/s) and at most ``TURN_RATE`` of rotation."""
        dist = float(np.linalg.norm(p1 - p0))
        steps = dist / speed * self.freq
        if r0 is not None and r1 is not None:
            ang = float((r1 * r0.inv()).magnitude())
            steps = max(steps, ang / TURN_RATE * self.freq)
        return max(int(np.ceil(steps)), 3)

    def _move(self, p1, r1=None, speed=None, grip=None, hold=0, settle=0) -> Segment:
        """Segment from the current command to ``p1`` (and ``r1``); advances the command."""
        r1 = self.cmd_rot if r1 is None else r1
        speed = self.p["speed"] if speed is None else speed
        grip = self.grip if grip is None else grip
        p1 = np.asarray(p1, dtype=float)
        steps = self._duration(self.cmd_pos, p1, speed, self.cmd_rot, r1)
        seg = Segment(self.cmd_pos.copy(), p1, self.cmd_rot, r1, steps, grip, hold, settle)
        # Planning several segments at once chains them: the next starts where this one ends.
        self.cmd_pos, self.cmd_rot, self.grip = p1.copy(), r1, grip
        return seg

    def _segment_done(self, env) -> bool:
        """Whether the current segment (move, hold, settling) is over."""
        seg = self.seg
        if seg is None:
            return True
        if self.t < seg.length:
            return False
        if self.t >= seg.length + seg.settle:
            return True
        pos, mat = self._site_pose(env)
        rot_err = (seg.r1 * Rotation.from_matrix(mat).inv()).magnitude()
        return bool(np.linalg.norm(pos - seg.p1) < SETTLE_POS and rot_err < SETTLE_ROT)

    def _site_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        ctrl = env.robots[0].part_controllers["right"]
        return np.array(ctrl.ref_pos), np.array(ctrl.ref_ori_mat)

    def _to_action(self, env, pos: np.ndarray, rot: Rotation, grip: float) -> np.ndarray:
        """World-frame target to the controller's input frame, as a 7-D action."""
        ctrl = env.robots[0].part_controllers["right"]
        mat = rot.as_matrix()
        if getattr(ctrl, "input_ref_frame", "world") == "base":
            o_pos, o_rot = np.asarray(ctrl.origin_pos), np.asarray(ctrl.origin_ori)
            pos = o_rot.T @ (pos - o_pos)
            mat = o_rot.T @ mat
        rotvec = Rotation.from_matrix(mat).as_rotvec()
        return np.concatenate([pos, rotvec, [grip]]).astype(np.float64)

    # ------------------------------------------------------------------- API
    def reset(self, env, rng: np.random.Generator) -> None:
        """Start a new episode (call after ``env.reset()``).

        Parameters
        ----------
        env : MugDrawer
            The environment (read for privileged state and the controller frame).
        rng : np.random.Generator
            Source of this episode's randomisation.
        """
        self.rng = rng
        self.freq = float(env.control_freq)
        self._sample_params()
        pos, mat = self._site_pose(env)
        self.cmd_pos, self.cmd_rot = pos, Rotation.from_matrix(mat)
        self.grip = OPEN
        self.retries = 0
        self.push_tries = 0
        self.mug_z0 = None
        self.queue: list[tuple[str, Segment]] = []
        self.seg: Segment | None = None
        self.t = 0
        self.phase = "start"

    def act(self, obs_raw: dict, env) -> np.ndarray:
        """Next action.

        Parameters
        ----------
        obs_raw : dict
            The env's observation dict (``mug_pos``, ``mug_quat``, ``drawer_pos``,
            ``drawer_qpos``, ``robot0_eef_pos`` are read).
        env : MugDrawer
            The environment (privileged state: drawer inner-bottom site, controller).

        Returns
        -------
        np.ndarray
            (7,) absolute target: position, axis-angle, gripper.
        """
        while self._segment_done(env):
            self._plan_next(obs_raw, env)
        pos, rot = self.seg.pose(min(self.t, self.seg.steps - 1))
        self.t += 1
        self.cmd_pos, self.cmd_rot, self.grip = pos, rot, self.seg.grip
        return self._to_action(env, pos, rot, self.seg.grip)

    # ------------------------------------------------------------------ plan
    def _plan_next(self, obs: dict, env) -> None:
        """Pop the next segment, planning the next stage from the current state if needed."""
        if self.seg is not None:
            # Finish a segment exactly on its end pose before the next one starts from there.
            self.cmd_pos, self.cmd_rot, self.grip = self.seg.p1, self.seg.r1, self.seg.grip
        if not self.queue:
            self._plan_stage(obs, env)
        self.phase, self.seg = self.queue.pop(0)
        self.t = 0

    def _plan_stage(self, obs: dict, env) -> None:
        """Queue the segments of the stage that follows ``self.phase``."""
        p = self.p
        mug_pos = np.asarray(obs["mug_pos"], dtype=float)
        handle = np.asarray(obs["drawer_pos"], dtype=float)
        opening = float(np.asarray(obs["drawer_qpos"]).ravel()[0])
        q = self.queue

        if self.phase in ("start", "retry"):
            self.mug_z0 = mug_pos[2]
            handle_dir = Rotation.from_quat(obs["mug_quat"]).as_matrix()[:, 0]
            phi = np.arctan2(handle_dir[1], handle_dir[0])
            # Fingers close perpendicular to the handle. The hand is symmetric, so yaw and
            # yaw + pi are equivalent; take the one in [YAW_LO, YAW_LO + pi). That window holds
            # the start and place yaw (pi/2), keeps the last wrist joint away from its upper
            # limit, and stays clear of yaw = pi, where the action quaternion canonicalised
            # against EEF_QUAT_REF (hpga_fast.envs.geometry) flips sign -- a flip would make
            # the demonstrated actions discontinuous.
            yaw = float(np.mod(phi + np.pi / 2 - YAW_LO, np.pi) + YAW_LO)
            grasp_rot = Rotation.from_matrix(down_rotation(yaw))
            grasp = mug_pos + np.array([0.0, 0.0, p["grasp_dz"]])
            above = grasp + np.array([0.0, 0.0, p["hover"]])
            # Go up first when starting low (a retry), so that the hand never sweeps the mug.
            if self.cmd_pos[2] < above[2] - 0.02:
                q.append(("clear", self._move([*self.cmd_pos[:2], above[2]], grip=OPEN)))
            q.append(("approach", self._move(above, grasp_rot, grip=OPEN, hold=2, settle=20)))
            q.append(("descend", self._move(grasp, speed=0.5 * p["speed"], hold=2, settle=10)))
            q.append(("grasp", self._move(grasp, grip=CLOSE, hold=p["grasp_hold"])))
            lift = grasp + np.array([0.0, 0.0, 0.06])
            q.append(("lift", self._move(lift, speed=0.6 * p["speed"])))
            return

        if self.phase == "lift":
            # Held = the fingers stopped on the mug (a closed empty hand reads ~0.001 apart)
            # and the mug came up with the hand.
            fingers = np.asarray(obs["robot0_gripper_qpos"], dtype=float)
            held = fingers[0] - fingers[1] > 0.02 and mug_pos[2] > self.mug_z0 + 0.015
            if not held and self.retries < 2:
                # The mug stayed on the table: open, back off upwards and try again.
                self.retries += 1
                logger.debug("grasp failed, retry %d", self.retries)
                # Hold long enough for a dropped mug to settle before it is located again.
                q.append(("retry", self._move(self.cmd_pos, grip=OPEN, hold=12)))
                return
            high = np.array([*self.cmd_pos[:2], p["lift_z"]])
            q.append(("raise", self._move(high, speed=0.7 * p["speed"])))
            return

        if self.phase == "raise":
            # Carry to above the drawer, turning the fingers to close along the drawer's width.
            goal = self._place_goal(obs, env, handle, opening)
            eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
            over = np.array([*(goal + eef - mug_pos)[:2], self.cmd_pos[2]])
            place_rot = Rotation.from_matrix(down_rotation(np.pi / 2))
            q.append(("carry", self._move(over, place_rot, hold=3, settle=20)))
            return

        if self.phase in ("carry", "lower"):
            # Re-aim through the mug-in-hand offset observed now (the grasp may have slipped or
            # the mug swung during the carry); lower fast to 4 cm above, then slowly.
            goal = self._place_goal(obs, env, handle, opening)
            eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
            place = goal + eef - mug_pos
            if self.phase == "carry":
                near = place + np.array([0.0, 0.0, 0.04])
                q.append(("lower", self._move(near, speed=0.6 * p["speed"], settle=10)))
            else:
                q.append(("place", self._move(place, speed=0.2 * p["speed"], hold=4)))
            return

        if self.phase == "place":
            q.append(("release", self._move(self.cmd_pos, grip=OPEN, hold=p["release_hold"])))
            up = np.array([*self.cmd_pos[:2], p["rise_z"]])
            q.append(("rise", self._move(up, speed=0.6 * p["speed"])))
            return

        if self.phase == "rise":
            # In front of the handle, fingers closed, then push along +x (the drawer's closing
            # direction, as the cabinet stands unrotated) until the drawer hits its stop.
            contact_x = handle[0] - HANDLE_BAR_RADIUS - FINGER_HALF_DEPTH
            y = handle[1] + p["push_dy"]
            z = handle[2] + p["push_dz"]
            front = np.array([contact_x - 0.05, y, self.cmd_pos[2]])
            q.append(("to_handle", self._move(front, grip=CLOSE)))
            low = np.array([front[0], y, z])
            q.append(("down_handle", self._move(low, speed=0.7 * p["speed"], hold=2, settle=10)))
            end = np.array([contact_x + opening + 0.01, y, z])
            q.append(("push", self._move(end, speed=p["push_speed"], hold=4)))
            return

        if self.phase == "push":
            if opening > 0.004 and self.push_tries < 2:
                self.push_tries += 1
                end = self.cmd_pos + np.array([opening + 0.01, 0.0, 0.0])
                q.append(("push", self._move(end, speed=p["push_speed"], hold=4)))
                return
            back = self.cmd_pos + np.array([-p["retreat"], 0.0, 0.5 * p["retreat"]])
            q.append(("retreat", self._move(back, speed=0.6 * p["speed"])))
            return

        # done: hold still
        q.append(("done", self._move(self.cmd_pos, hold=1000)))

    def _place_goal(self, obs: dict, env, handle: np.ndarray, opening: float) -> np.ndarray:
        """Where the mug centre must end: in the exposed part of the open drawer, resting on
        its bottom, with equal clearance to the drawer front and to the cabinet on both sides
        of the mug (its handle included) -- the handle direction after the carry's wrist turn
        is predicted from the current mug and hand yaws."""
        p = self.p
        bottom_z = float(env.sim.data.site_xpos[env.inner_site_id][2])
        inner_front_x = handle[0] + HANDLE_TO_INNER_FRONT
        # Handle direction once the fingers close along world y (site x-axis heading pi/2).
        _, mat = self._site_pose(env)
        hand_yaw = np.arctan2(mat[1, 0], mat[0, 0])
        mug_dir = Rotation.from_quat(obs["mug_quat"]).as_matrix()[:, 0]
        handle_yaw = np.arctan2(mug_dir[1], mug_dir[0]) + (np.pi / 2 - hand_yaw)
        toward_front = np.cos(handle_yaw) < 0.0  # handle points at the drawer front (-x)
        back_ext = MUG_RADIUS if toward_front else MUG_REACH
        front_ext = MUG_REACH if toward_front else MUG_RADIUS
        slack = max(opening - front_ext - back_ext, 0.0)
        x = inner_front_x + front_ext + 0.5 * slack + p["place_dx"]
        y = handle[1] + p["place_dy"]
        return np.array([x, y, bottom_z + MUG_HALF_HEIGHT + p["place_drop"]])


class MugDrawerExpert:
    """Adapter to the interface of :mod:`hpga_fast.envs.experts`.

    ``MugDrawerExpert(env, rng)``, then ``reset(raw_obs)`` and ``act(raw_obs) -> (7,)``;
    registered with the task registry by :func:`hpga_fast.envs.mug.register`.

    Parameters
    ----------
    env : MugDrawer
        The environment.
    rng : np.random.Generator
        The episode's generator.
    """

    def __init__(self, env, rng: np.random.Generator):
        self.env = env
        self.rng = rng
        self.expert = MugExpert()

    @property
    def phase(self) -> str:
        """Current stage of the plan (for logging)."""
        return self.expert.phase

    def reset(self, raw: dict) -> None:
        """Start an episode (``raw`` is unused: the plan starts from the simulator state)."""
        self.expert.reset(self.env, self.rng)

    def act(self, raw: dict) -> np.ndarray:
        """Next 7-D absolute action."""
        return self.expert.act(raw, self.env)
