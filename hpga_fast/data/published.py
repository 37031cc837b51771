"""What the published robomimic and MimicGen low_dim files hold, mapped to our tasks.

Environment names (``data.attrs["env_args"]["env_name"]``) mapped to a registry task where the
task is the same (same objects, same success predicate, a state vector our env restores):

============================  ===========  ===================================================
env_name                      our task     note
============================  ===========  ===================================================
``Lift``                      ``lift``     robomimic proficient-human (ph) Lift
``PickPlaceCan``              ``can``      robomimic ph Can
``NutAssemblySquare``         ``square``   robomimic ph Square
``Stack``                     ``stack``    robosuite's Stack
``Stack_D0``                  ``stack``    MimicGen: cubes placed in +-0.08 m, as robosuite's
``Stack_D1``                  ``stack``    MimicGen: cubes placed in +-0.20 m (wider start)
``Square_D0``                 ``square``   MimicGen: nut placed as robosuite's
============================  ===========  ===================================================

Refused, one line each: ``Square_D1``/``Square_D2`` (the peg moves with the episode: a
different scene from our fixed-peg Square), ``MugCleanup_*`` (MimicGen's mug task: the drawer
starts *closed* and must be opened, a ShapeNet mug, a drawer on the table's far side; ours,
:mod:`hpga_fast.envs.mug`, starts with the drawer open beside the mug, with our own MJCF, so
neither the task nor the state vector is the same), and every other name.

``obs/object`` layouts: :data:`hpga_fast.envs.registry.ROBOMIMIC_OBJECT_LAYOUT` (robosuite
<= 1.4's object-state, which robomimic and MimicGen stored: Lift 10, Can 14, Stack 23, Square
14 columns); MimicGen's MugCleanup stores 29 (:data:`MUG_CLEANUP_OBJECT_LAYOUT`), read nowhere
since the task is refused. Filter keys: ``mask/train`` and ``mask/valid`` (robomimic's names;
its ``20_percent`` etc. are ignored), see :func:`hpga_fast.data.hdf5.read_demos`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

__all__ = ["PUBLISHED_ENVS", "delta_controller_config", "task_of_env_name"]

PUBLISHED_ENVS: dict[str, str] = {
    "Lift": "lift",
    "PickPlaceCan": "can",
    "NutAssemblySquare": "square",
    "Stack": "stack",
    "Stack_D0": "stack",
    "Stack_D1": "stack",
    "Square_D0": "square",
}

_REFUSED = {
    "Square_D1": "MimicGen moves the peg each episode; our square's peg is fixed",
    "Square_D2": "MimicGen moves the peg each episode; our square's peg is fixed",
    "MugCleanup": "MimicGen's mug task (drawer starts closed, ShapeNet mug) is not our "
                  "mug-in-drawer task (drawer starts open, our own MJCF)",
}

# MimicGen MugCleanup's object-state (robosuite 1.4 observables order), for the record.
MUG_CLEANUP_OBJECT_LAYOUT = (
    ("object_pos", 3), ("object_quat", 4), ("object_to_robot0_eef_pos", 3),
    ("object_to_robot0_eef_quat", 4), ("drawer_pos", 3), ("drawer_quat", 4),
    ("drawer_to_robot0_eef_pos", 3), ("drawer_to_robot0_eef_quat", 4), ("drawer_joint_pos", 1),
)


def task_of_env_name(env_name: str) -> str:
    """Our task for a published ``env_name``; ValueError (one line) for any other name."""
    if env_name in PUBLISHED_ENVS:
        return PUBLISHED_ENVS[env_name]
    for prefix, why in _REFUSED.items():
        if env_name == prefix or env_name.startswith(prefix + "_"):
            raise ValueError(f"env_name {env_name!r} is not supported: {why}")
    raise ValueError(f"env_name {env_name!r} is not supported; known: "
                     f"{', '.join(sorted(PUBLISHED_ENVS))}")


def _arm_part(cfg: Mapping) -> Mapping | None:
    """The arm controller's settings: robosuite <= 1.4's flat dict or 1.5's composite one."""
    if not isinstance(cfg, Mapping):
        return None
    parts = cfg.get("body_parts")
    if isinstance(parts, Mapping):
        arm = parts.get("right", (parts.get("arms") or {}).get("right"))
        return arm if isinstance(arm, Mapping) else None
    return cfg if "type" in cfg else None


def file_controller(env_args: Mapping) -> dict:
    """The recorded arm controller: ``type``, ``delta`` (bool) and its input/output scaling.

    robosuite <= 1.4 says ``control_delta``, 1.5 ``input_type``; robosuite's defaults (delta,
    +-1 -> +-0.05 m / +-0.5 rad) fill what the file omits.
    """
    arm = _arm_part((env_args.get("env_kwargs") or {}).get("controller_configs"))
    if arm is None:
        raise ValueError("env_args has no env_kwargs.controller_configs arm controller")
    delta = bool(arm.get("control_delta", arm.get("input_type", "delta") == "delta"))
    return {
        "type": str(arm.get("type")),
        "delta": delta,
        "input_max": arm.get("input_max", 1),
        "input_min": arm.get("input_min", -1),
        "output_max": arm.get("output_max", [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]),
        "output_min": arm.get("output_min", [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5]),
    }


def delta_controller_config(recorded: Mapping) -> dict:
    """Our composite controller with the arm as the recorded delta OSC_POSE: world frame (as
    robosuite <= 1.4's OSC, whose deltas are world-frame offsets of the grip site), the
    recorded input/output scaling, robosuite 1.5's gains."""
    from hpga_fast.envs.registry import osc_absolute_controller_config

    cfg = copy.deepcopy(osc_absolute_controller_config())
    parts = cfg["body_parts"]
    arm = parts["right"] if "right" in parts else parts["arms"]["right"]
    arm.update(input_type="delta", input_ref_frame="world",
               **{k: recorded[k] for k in ("input_max", "input_min", "output_max", "output_min")})
    return cfg
