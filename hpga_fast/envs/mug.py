"""Mug-in-drawer task: put a mug into an open drawer and close the drawer.

MimicGen's MugCleanup needs robosuite 1.4 and is not on PyPI, so this module defines the task
for robosuite 1.5.2 with MJCF written for this project (``assets/mug.xml``,
``assets/cabinet.xml``).

Scene (world frame, table top at z = 0.8, robot base at x = -0.56):

- a low cabinet welded to the table at ``cabinet_pos``, its drawer opening along -x (towards the
  robot); the drawer's slide joint reads 0 when closed and ``drawer_open`` (0.16 m, the joint's
  upper limit) at reset;
- a mug (height 0.07 m, outer radius 0.033 m, handle along its local +x) standing upright at a
  uniformly sampled position and yaw in front of the robot, beside the cabinet.

Success: the drawer is closed (joint within ``closed_tol`` of 0), the mug is upright (its z-axis
within ``upright_deg`` of world z), and the mug rests on the drawer bottom (its centre over the
drawer's inner footprint, its bottom within ``rest_tol`` of the drawer's inner bottom surface and
its linear speed below ``rest_speed``).

Observables (modality ``object``), besides robosuite's proprioception:

================  =======  ==============================================================
key               shape    meaning
================  =======  ==============================================================
``mug_pos``       (3,)     mug body origin (the mug's centre), world frame
``mug_quat``      (4,)     mug orientation, xyzw
``drawer_pos``    (3,)     drawer handle body origin (centre of the handle bar), world frame
``drawer_quat``   (4,)     drawer handle orientation, xyzw (the cabinet's orientation)
``drawer_qpos``   (1,)     drawer opening in metres (0 = closed)
================  =======  ==============================================================

Importing this module registers ``MugDrawer`` with robosuite (its environment metaclass does
that on class creation), so ``robosuite.make("MugDrawer", ...)`` works afterwards. robosuite is
imported at module top here on purpose: this module *is* the robosuite environment; the package
``hpga_fast.envs`` must import it lazily.
"""

from __future__ import annotations

import copy
import logging
import os
from typing import Any

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import MujocoXMLObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.mjcf_utils import array_to_string
from robosuite.utils.observables import Observable, sensor
from robosuite.utils.transform_utils import convert_quat, quat2mat

logger = logging.getLogger(__name__)

ASSET_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")

#: Geometry of the assets, in metres; must match the MJCF files.
MUG_HALF_HEIGHT = 0.035
MUG_RADIUS = 0.033
#: Drawer interior half extents around the ``inner_bottom`` site (x, y), see cabinet.xml.
DRAWER_INNER_HALF = (0.096, 0.084)
#: Upper limit of the drawer slide joint (cabinet.xml).
DRAWER_TRAVEL = 0.16

#: Observation keys this task adds, with their shapes.
OBS_SHAPES: dict[str, tuple[int, ...]] = {
    "mug_pos": (3,),
    "mug_quat": (4,),
    "drawer_pos": (3,),
    "drawer_quat": (4,),
    "drawer_qpos": (1,),
}


class MugObject(MujocoXMLObject):
    """The mug (``assets/mug.xml``) with a free joint.

    Parameters
    ----------
    name : str
        Object name; robosuite prefixes every element of the model with ``name + "_"``.
    """

    def __init__(self, name: str = "mug"):
        super().__init__(
            os.path.join(ASSET_DIR, "mug.xml"),
            name=name,
            joints=[{"type": "free", "damping": "0.0005"}],
            obj_type="all",
            duplicate_collision_geoms=True,
        )


class CabinetObject(MujocoXMLObject):
    """The drawer cabinet (``assets/cabinet.xml``), welded to its parent (no free joint).

    Parameters
    ----------
    name : str
        Object name (prefix of all its elements).
    """

    def __init__(self, name: str = "cabinet"):
        super().__init__(
            os.path.join(ASSET_DIR, "cabinet.xml"),
            name=name,
            joints=None,
            obj_type="all",
            duplicate_collision_geoms=True,
        )
        self.drawer_body = self.naming_prefix + "drawer"
        self.handle_body = self.naming_prefix + "handle"
        self.slide_joint = self.naming_prefix + "slide"
        self.inner_bottom_site = self.naming_prefix + "inner_bottom"


def absolute_osc_config(ref_frame: str = "world") -> dict[str, Any]:
    """Panda composite-controller config with OSC_POSE taking absolute eef targets.

    Parameters
    ----------
    ref_frame : {"world", "base"}
        Frame of the targets. ``"world"`` matches the frame of ``robot0_eef_pos`` and of the
        object observations, so an action is directly comparable with the observed eef pose.

    Returns
    -------
    dict
        Config for ``controller_configs``: action = target position (3), target orientation of
        the grip site as an axis-angle vector (3), gripper command in [-1, 1] (1 = close).
    """
    from robosuite.controllers import load_composite_controller_config

    cfg = copy.deepcopy(load_composite_controller_config(robot="Panda"))
    arm = cfg["body_parts"]["right"]
    arm["input_type"] = "absolute"
    arm["input_ref_frame"] = ref_frame
    return cfg


class MugDrawer(ManipulationEnv):
    """Put the mug into the open drawer, then close the drawer.

    Parameters
    ----------
    robots : str or list of str
        Robot(s); the task is designed for a single ``"Panda"``.
    mug_x_range, mug_y_range : tuple of float
        World-frame ranges of the mug's initial centre (uniform).
    mug_yaw_range : tuple of float
        Range of the mug's initial yaw in radians (uniform).
    cabinet_pos : tuple of float
        World (x, y) of the cabinet's footprint centre on the table.
    drawer_open : float
        Drawer opening at reset, in metres (at most ``DRAWER_TRAVEL``).
    closed_tol, upright_deg, rest_tol, rest_speed : float
        Success tolerances (see the module docstring).
    reward_shaping : bool
        Add dense staged terms (reach, grasp, mug over drawer, drawer closing) to the sparse
        success reward; the maximum stays ``reward_scale``.
    table_full_size, table_friction, reward_scale, use_object_obs, **kwargs
        As in robosuite's table-top tasks; remaining keyword arguments go to
        ``ManipulationEnv`` (controller_configs, control_freq, horizon, hard_reset, seed, ...).
    """

    def __init__(
        self,
        robots="Panda",
        mug_x_range=(-0.12, 0.06),
        mug_y_range=(0.06, 0.22),
        mug_yaw_range=(-np.pi, np.pi),
        cabinet_pos=(0.10, -0.16),
        drawer_open=DRAWER_TRAVEL,
        closed_tol=0.01,
        upright_deg=20.0,
        rest_tol=0.01,
        rest_speed=0.05,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_object_obs=True,
        reward_scale=1.0,
        reward_shaping=False,
        **kwargs,
    ):
        if not 0.0 <= drawer_open <= DRAWER_TRAVEL:
            raise ValueError(f"drawer_open must lie in [0, {DRAWER_TRAVEL}], got {drawer_open}")
        self.table_full_size = table_full_size
        self.table_friction = table_friction
        self.table_offset = np.array((0.0, 0.0, 0.8))
        self.mug_x_range = tuple(mug_x_range)
        self.mug_y_range = tuple(mug_y_range)
        self.mug_yaw_range = tuple(mug_yaw_range)
        self.cabinet_pos = tuple(cabinet_pos)
        self.drawer_open = float(drawer_open)
        self.closed_tol = float(closed_tol)
        self.cos_upright = float(np.cos(np.deg2rad(upright_deg)))
        self.rest_tol = float(rest_tol)
        self.rest_speed = float(rest_speed)
        self.use_object_obs = use_object_obs
        self.reward_scale = reward_scale
        self.reward_shaping = reward_shaping
        kwargs.setdefault("use_camera_obs", False)
        kwargs.setdefault("has_renderer", False)
        kwargs.setdefault("has_offscreen_renderer", False)
        super().__init__(robots=robots, **kwargs)

    # ------------------------------------------------------------------ model
    def _load_model(self):
        """Build the arena, the robot placement and the two objects."""
        super()._load_model()
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)

        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=self.table_friction,
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])

        self.mug = MugObject("mug")
        self.cabinet = CabinetObject("cabinet")
        # The cabinet is a fixture: its pose is baked into the model instead of being sampled.
        cab_xyz = np.array([self.cabinet_pos[0], self.cabinet_pos[1], self.table_offset[2]])
        self.cabinet.get_obj().set("pos", array_to_string(cab_xyz))

        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=[self.mug, self.cabinet],
        )

    def _setup_references(self):
        """Cache body, site and joint addresses used by observables and the success check."""
        super()._setup_references()
        model = self.sim.model
        self.mug_body_id = model.body_name2id(self.mug.root_body)
        self.drawer_body_id = model.body_name2id(self.cabinet.drawer_body)
        self.handle_body_id = model.body_name2id(self.cabinet.handle_body)
        self.inner_site_id = model.site_name2id(self.cabinet.inner_bottom_site)
        self.slide_qpos_addr = model.get_joint_qpos_addr(self.cabinet.slide_joint)
        self.slide_qvel_addr = model.get_joint_qvel_addr(self.cabinet.slide_joint)
        # A free joint's address is a (start, end) pair.
        self.mug_qvel = slice(*model.get_joint_qvel_addr(self.mug.joints[0]))

    def _setup_observables(self):
        """Add the object observables listed in the module docstring."""
        observables = super()._setup_observables()
        if not self.use_object_obs:
            return observables
        modality = "object"

        @sensor(modality=modality)
        def mug_pos(obs_cache):
            return np.array(self.sim.data.body_xpos[self.mug_body_id])

        @sensor(modality=modality)
        def mug_quat(obs_cache):
            return convert_quat(np.array(self.sim.data.body_xquat[self.mug_body_id]), to="xyzw")

        @sensor(modality=modality)
        def drawer_pos(obs_cache):
            return np.array(self.sim.data.body_xpos[self.handle_body_id])

        @sensor(modality=modality)
        def drawer_quat(obs_cache):
            return convert_quat(np.array(self.sim.data.body_xquat[self.handle_body_id]), to="xyzw")

        @sensor(modality=modality)
        def drawer_qpos(obs_cache):
            return np.array([self.sim.data.qpos[self.slide_qpos_addr]])

        for s in (mug_pos, mug_quat, drawer_pos, drawer_quat, drawer_qpos):
            observables[s.__name__] = Observable(
                name=s.__name__, sensor=s, sampling_rate=self.control_freq
            )
        return observables

    def _get_observations(self, force_update=False):
        """Observations, with ``drawer_qpos`` kept as a (1,) array.

        robosuite unwraps every 1-element observable into a bare scalar; the project's
        observation contract (and robomimic's low-dim layout, one column per scalar) wants
        ``(1,)``.
        """
        obs = super()._get_observations(force_update=force_update)
        if "drawer_qpos" in obs:
            obs["drawer_qpos"] = np.atleast_1d(np.asarray(obs["drawer_qpos"], dtype=np.float64))
        return obs

    # ------------------------------------------------------------------ reset
    def _reset_internal(self):
        """Sample the mug pose from ``self.rng`` and open the drawer.

        The mug is placed with ``self.rng`` directly (not through a placement sampler holding
        its own generator), so that re-seeding ``env.rng`` between episodes re-seeds the layout.
        """
        super()._reset_internal()
        if self.deterministic_reset:
            return
        x = self.rng.uniform(*self.mug_x_range)
        y = self.rng.uniform(*self.mug_y_range)
        yaw = self.rng.uniform(*self.mug_yaw_range)
        # 1 mm above the table so that the first step does not start in penetration.
        z = self.table_offset[2] + MUG_HALF_HEIGHT + 0.001
        quat_wxyz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        self.sim.data.set_joint_qpos(self.mug.joints[0], np.concatenate([[x, y, z], quat_wxyz]))
        self.sim.data.qvel[self.mug_qvel] = 0.0
        self.sim.data.qpos[self.slide_qpos_addr] = self.drawer_open
        self.sim.data.qvel[self.slide_qvel_addr] = 0.0
        self.sim.forward()

    # ---------------------------------------------------------------- success
    def drawer_qpos(self) -> float:
        """Current drawer opening in metres (0 = closed)."""
        return float(self.sim.data.qpos[self.slide_qpos_addr])

    def mug_in_drawer(self) -> bool:
        """Whether the mug stands upright and at rest on the drawer's inner bottom."""
        data = self.sim.data
        mug_pos = np.array(data.body_xpos[self.mug_body_id])
        mug_rot = quat2mat(convert_quat(np.array(data.body_xquat[self.mug_body_id]), to="xyzw"))
        site_pos = np.array(data.site_xpos[self.inner_site_id])
        site_rot = np.array(data.site_xmat[self.inner_site_id]).reshape(3, 3)
        local = site_rot.T @ (mug_pos - site_pos)
        inside = abs(local[0]) < DRAWER_INNER_HALF[0] and abs(local[1]) < DRAWER_INNER_HALF[1]
        resting = abs(local[2] - MUG_HALF_HEIGHT) < self.rest_tol
        upright = mug_rot[2, 2] > self.cos_upright
        lin_vel = data.qvel[self.mug_qvel][:3]
        slow = float(np.linalg.norm(lin_vel)) < self.rest_speed
        return bool(inside and resting and upright and slow)

    def _check_success(self) -> bool:
        """Drawer closed with the mug upright and at rest on the drawer bottom."""
        return self.drawer_qpos() < self.closed_tol and self.mug_in_drawer()

    def reward(self, action=None) -> float:
        """Sparse success reward, optionally with staged shaping.

        Parameters
        ----------
        action : np.ndarray, optional
            Unused.

        Returns
        -------
        float
            ``reward_scale`` on success; otherwise 0, or with shaping a value below it built from
            reaching the mug, grasping it, holding it over the drawer and closing the drawer.
        """
        if self._check_success():
            reward = 1.0
        elif self.reward_shaping:
            gripper = self.robots[0].gripper
            dist = self._gripper_to_target(gripper, self.mug.root_body, return_distance=True)
            reward = 0.2 * (1.0 - np.tanh(10.0 * dist))
            if self._check_grasp(gripper=gripper, object_geoms=self.mug):
                reward += 0.1
            if self.mug_in_drawer():
                opening = np.clip(self.drawer_qpos() / max(self.drawer_open, 1e-6), 0.0, 1.0)
                reward += 0.3 + 0.3 * (1.0 - opening)
        else:
            reward = 0.0
        if self.reward_scale is not None:
            reward *= self.reward_scale
        return float(reward)


def make_env(seed: int | None = None, **kwargs) -> MugDrawer:
    """Build the Mug-in-drawer env with the project's defaults.

    Parameters
    ----------
    seed : int, optional
        Seed of the env's generator (robot initial-joint noise and mug layout).
    **kwargs
        Overrides of the defaults: Panda, absolute world-frame OSC_POSE, 20 Hz, horizon 500,
        no rendering, ``hard_reset=False`` (reset in ms instead of rebuilding the model).

    Returns
    -------
    MugDrawer
    """
    params: dict[str, Any] = dict(
        robots="Panda",
        controller_configs=absolute_osc_config(),
        control_freq=20,
        horizon=500,
        hard_reset=False,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        ignore_done=False,
        reward_shaping=False,
    )
    params.update(kwargs)
    return MugDrawer(seed=seed, **params)


def register() -> None:
    """Register the ``mug`` task and its scripted expert with ``hpga_fast.envs.registry``.

    Called on import of this module (the registry imports it lazily on first use).
    """
    from hpga_fast.envs.mug_expert import MugDrawerExpert
    from hpga_fast.envs.registry import TaskSpec, register_task

    spec = TaskSpec(
        name="mug",
        env_name="MugDrawer",
        max_steps=500,
        objects=("mug", "drawer"),
        default_demos=300,
        extra_scalars=("drawer_qpos",),
    )
    register_task(spec, make_env, expert=MugDrawerExpert)


__all__ = [
    "OBS_SHAPES",
    "CabinetObject",
    "MugDrawer",
    "MugObject",
    "absolute_osc_config",
    "make_env",
    "register",
]


try:
    register()
except ImportError:  # registry not importable: the env itself still works
    logger.warning("hpga_fast.envs.registry unavailable; task 'mug' not registered", exc_info=True)
