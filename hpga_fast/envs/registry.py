"""Task registry: task name -> robosuite environment, episode length and observation layout.

Built-in tasks: ``lift``, ``can``, ``stack``, ``square`` (robosuite 1.5.2 classes). The Mug task
lives in :mod:`hpga_fast.envs.mug`, which registers itself with :func:`register_task` when
imported; the registry imports it lazily (first access to :data:`TASKS`), and a missing module
or missing robosuite leaves the other tasks working.

Contract for a registered task (what :func:`extract_obs` relies on): the raw robosuite
observation dict holds ``robot0_eef_pos``, ``robot0_eef_quat``, ``robot0_gripper_qpos``, and for
each name ``o`` in ``TaskSpec.objects`` the keys ``f"{o}_pos"`` (3,) and ``f"{o}_quat"`` (4, xyzw),
plus one scalar key per entry of ``TaskSpec.extra_scalars``.

Controller: Panda, BASIC composite controller whose right-arm part is OSC_POSE with
``input_type="absolute"`` and ``input_ref_frame="world"``: an action is
``(x, y, z, ax, ay, az, g)`` = target position of the grip site in the world frame, target
orientation of the grip site as a world-frame rotation vector, gripper command in [-1, 1]
(-1 open, +1 close). Holding an action keeps the end effector at that pose.

Note on frames: robosuite's ``robot0_eef_quat`` is the orientation of the hand *body*; the
controller tracks the grip *site*, which for the Panda is the body frame turned -90 deg about
its own z axis (``SITE_FROM_BODY``). Observations keep robosuite's key (robomimic datasets use
it); actions are in the site frame, as the controller defines them.
"""

from __future__ import annotations

import copy
import importlib
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from hpga_fast.envs.geometry import EEF_QUAT_REF, OBJ_QUAT_REF, canonical_quat

log = logging.getLogger(__name__)

# Grip-site orientation relative to the hand body (right-multiplied), xyzw: -90 deg about z.
SITE_FROM_BODY = np.array([0.0, 0.0, -np.sqrt(0.5), np.sqrt(0.5)])


@dataclass(frozen=True)
class TaskSpec:
    """Static description of a task.

    Attributes
    ----------
    name : registry key ("lift", ...).
    env_name : robosuite environment class name passed to ``robosuite.make``.
    max_steps : episode limit (control steps at 20 Hz) for rollouts and demo generation.
    objects : object names whose pose enters observations (raw keys ``<name>_pos/_quat``).
    default_demos : number of demonstrations the generator makes by default.
    extra_scalars : raw observation keys of scalar features beyond the gripper.
    """

    name: str
    env_name: str
    max_steps: int
    objects: tuple[str, ...]
    default_demos: int = 200
    extra_scalars: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"TaskSpec.name must be a non-empty string, got {self.name!r}")
        if int(self.max_steps) <= 0:
            raise ValueError(f"TaskSpec.max_steps must be positive, got {self.max_steps!r}")
        if int(self.default_demos) <= 0:
            raise ValueError(f"TaskSpec.default_demos must be positive, got {self.default_demos!r}")
        if isinstance(self.objects, str) or isinstance(self.extra_scalars, str):
            raise ValueError("TaskSpec.objects and extra_scalars must be tuples of names")


# factory(**env_kwargs) -> env; None means robosuite.make(spec.env_name, **env_kwargs).
EnvFactory = Callable[..., Any]

_FACTORIES: dict[str, EnvFactory | None] = {}
_EXPERTS: dict[str, Any] = {}
_OPTIONAL_MODULES = ("hpga_fast.envs.mug",)
_optional_loaded = False


def _load_optional() -> None:
    """Import task modules that register themselves (the Mug task) once, tolerating absence."""
    global _optional_loaded
    if _optional_loaded:
        return
    _optional_loaded = True  # set first: the imported module calls register_task
    for mod in _OPTIONAL_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            # Absent module, or robosuite not installed: the other tasks still work.
            log.debug("optional task module %s not loaded: %s", mod, e)
        except Exception:  # a broken module must not take the built-in tasks down with it
            log.warning("optional task module %s failed to import", mod, exc_info=True)


class _TaskDict(dict):
    """dict that imports the optional task modules on first read."""

    def __getitem__(self, k):
        _load_optional()
        return super().__getitem__(k)

    def __contains__(self, k):
        _load_optional()
        return super().__contains__(k)

    def __iter__(self):
        _load_optional()
        return super().__iter__()

    def __len__(self):
        _load_optional()
        return super().__len__()

    def __repr__(self):
        _load_optional()
        return super().__repr__()

    def get(self, k, default=None):
        _load_optional()
        return super().get(k, default)

    def keys(self):
        _load_optional()
        return super().keys()

    def values(self):
        _load_optional()
        return super().values()

    def items(self):
        _load_optional()
        return super().items()


TASKS: dict[str, TaskSpec] = _TaskDict()


def register_task(spec: TaskSpec, factory: EnvFactory | None = None, expert: Any = None) -> None:
    """Add (or replace) a task.

    Parameters
    ----------
    spec : the task description.
    factory : ``factory(**env_kwargs) -> env``; receives the merged kwargs of
        :func:`env_kwargs` (robots, controller_configs, seed, ...). ``None`` uses
        ``robosuite.make(spec.env_name, **env_kwargs)``.
    expert : optional scripted-expert class for the task (see :mod:`hpga_fast.envs.experts`):
        ``expert(env, rng)`` with ``reset(raw_obs)`` and ``act(raw_obs) -> (7,)``.
    """
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task needs a TaskSpec, got {type(spec).__name__}")
    dict.__setitem__(TASKS, spec.name, spec)
    _FACTORIES[spec.name] = factory
    if expert is not None:
        _EXPERTS[spec.name] = expert


for _spec in (
    TaskSpec("lift", "Lift", 300, ("cube",)),
    TaskSpec("can", "PickPlaceCan", 400, ("Can",)),
    TaskSpec("stack", "Stack", 400, ("cubeA", "cubeB")),
    TaskSpec("square", "NutAssemblySquare", 400, ("SquareNut",)),
):
    register_task(_spec)
del _spec


# Layout of robomimic's flat ``object`` observation (robosuite's object-state as robomimic's
# released low_dim datasets store it, robosuite <= 1.4): (raw key, size) in order. Only the pose
# entries are read back; robosuite 1.5 reordered PickPlace/NutAssembly's object-state (relative
# poses first), so the generator composes ``object`` from this table instead of copying it.
ROBOMIMIC_OBJECT_LAYOUT: dict[str, tuple[tuple[str, int], ...]] = {
    "lift": (("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3)),
    "stack": (
        ("cubeA_pos", 3), ("cubeA_quat", 4), ("cubeB_pos", 3), ("cubeB_quat", 4),
        ("gripper_to_cubeA", 3), ("gripper_to_cubeB", 3), ("cubeA_to_cubeB", 3),
    ),
    "can": (
        ("Can_pos", 3), ("Can_quat", 4), ("Can_to_robot0_eef_pos", 3),
        ("Can_to_robot0_eef_quat", 4),
    ),
    "square": (
        ("SquareNut_pos", 3), ("SquareNut_quat", 4), ("SquareNut_to_robot0_eef_pos", 3),
        ("SquareNut_to_robot0_eef_quat", 4),
    ),
}


def robomimic_object_vector(task: str, raw_obs: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """robomimic's flat ``object`` vector for a raw observation (None for tasks without a
    documented layout, e.g. mug)."""
    layout = ROBOMIMIC_OBJECT_LAYOUT.get(get_task(task).name)
    if layout is None:
        return None
    return np.concatenate([np.asarray(raw_obs[k], dtype=np.float64).reshape(-1) for k, _ in layout])


def get_task(task: str | TaskSpec) -> TaskSpec:
    """Look a task up by name; unknown names raise ValueError listing the valid ones."""
    if isinstance(task, TaskSpec):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")
    return TASKS[task]


def registered_expert(task: str) -> Any:
    """Expert class registered with the task (None for the built-ins, see experts.py)."""
    _load_optional()
    return _EXPERTS.get(task)


def osc_absolute_controller_config() -> dict:
    """Panda BASIC composite controller config with an absolute, world-frame OSC_POSE arm.

    Starts from robosuite's ``default_panda.json`` and changes only ``input_type`` and
    ``input_ref_frame`` of the arm part (gains and limits stay robosuite's defaults).
    """
    from robosuite.controllers import load_composite_controller_config

    cfg = copy.deepcopy(load_composite_controller_config(controller=None, robot="Panda"))
    parts = cfg["body_parts"]
    # robosuite 1.5 flattens "arms": {"right": ...} to "right" when loading; accept both.
    arm = parts["right"] if "right" in parts else parts["arms"]["right"]
    if arm.get("type") != "OSC_POSE":
        raise RuntimeError(f"expected an OSC_POSE arm controller, got {arm.get('type')!r}")
    arm["input_type"] = "absolute"
    arm["input_ref_frame"] = "world"
    return cfg


def env_kwargs(task: str | TaskSpec, seed: int, **kw) -> dict:
    """The full keyword arguments :func:`make_env` passes to the factory (JSON-serialisable).

    ``seed`` seeds robosuite's generator at construction, which also fixes per-model random
    properties (Lift's cube size); per-episode placements are reseeded by :func:`reset_env`.
    """
    spec = get_task(task)
    out = dict(
        robots="Panda",
        controller_configs=osc_absolute_controller_config(),
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        control_freq=20,
        # Reloading the model each reset costs ~250 ms; the model does not change between
        # episodes of these tasks.
        hard_reset=False,
        # Episode length is enforced by our loops (TaskSpec.max_steps), not by robosuite.
        horizon=10 * spec.max_steps,
        ignore_done=True,
        reward_shaping=False,
        seed=int(seed),
    )
    out.update(kw)
    return out


def make_env(task: str, seed: int = 0, **kw):
    """Build the robosuite environment of ``task`` (see :func:`env_kwargs` for the defaults;
    ``kw`` overrides them)."""
    spec = get_task(task)
    kwargs = env_kwargs(spec, seed, **kw)
    factory = _FACTORIES.get(spec.name)
    if factory is None:
        import robosuite

        return robosuite.make(spec.env_name, **kwargs)
    return factory(**kwargs)


def reset_env(env, seed: int) -> dict:
    """Reseed the env's generator in place (placement samplers share it) and reset.

    Returns the raw observation dict. Episodes are thus a function of ``seed`` alone, whatever
    ran in the env before.
    """
    env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
    return env.reset()


def task_success(env) -> bool:
    """robosuite's success predicate for the current state."""
    return bool(env._check_success())


def extract_obs(task: str | TaskSpec, raw_obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Policy observation dict from a raw robosuite observation (or time-stacked arrays).

    Parameters
    ----------
    task : task name or spec.
    raw_obs : mapping with the keys of the module contract; arrays may carry leading dims
        (e.g. (T, 3) for ``robot0_eef_pos``) -- they are kept.

    Returns
    -------
    dict with float64 arrays ``eef_pos (..., 3)``, ``eef_quat (..., 4)`` (xyzw, canonical vs
    EEF_QUAT_REF), ``gripper (..., 2)``, ``obj_pos (..., n_obj, 3)``, ``obj_quat (..., n_obj, 4)``
    (canonical vs OBJ_QUAT_REF) and ``scalars (..., n_extra)``.
    """
    spec = get_task(task)

    def get(key):
        try:
            return np.asarray(raw_obs[key], dtype=np.float64)
        except KeyError:
            raise KeyError(
                f"observation for task {spec.name!r} lacks key {key!r} "
                f"(has: {sorted(raw_obs)})"
            ) from None

    eef_pos = get("robot0_eef_pos")
    lead = eef_pos.shape[:-1]
    obj_pos = [get(f"{o}_pos") for o in spec.objects]
    obj_quat = [get(f"{o}_quat") for o in spec.objects]
    scalars = [get(k).reshape(*lead, -1) for k in spec.extra_scalars]
    return {
        "eef_pos": eef_pos,
        "eef_quat": canonical_quat(get("robot0_eef_quat"), EEF_QUAT_REF),
        "gripper": get("robot0_gripper_qpos"),
        "obj_pos": np.stack(obj_pos, axis=-2) if obj_pos else np.zeros((*lead, 0, 3)),
        "obj_quat": (
            canonical_quat(np.stack(obj_quat, axis=-2), OBJ_QUAT_REF)
            if obj_quat
            else np.zeros((*lead, 0, 4))
        ),
        "scalars": np.concatenate(scalars, axis=-1) if scalars else np.zeros((*lead, 0)),
    }
