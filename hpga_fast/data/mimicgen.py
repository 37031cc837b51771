"""MimicGen-style demo generation: re-target object-centric segments of a few source demos.

After Mandlekar et al. (2023), "MimicGen": a source demo is split into subtask segments at its
gripper events (close = a grasp ends a segment, open = a release ends one); each segment is
tagged with the object its motion is relative to (:data:`SUBTASK_REFS`). For a new scene, when
a segment starts, its commanded end-effector poses ``T_src,t`` are mapped through the
reference object's new pose relative to its pose at the same point of the source demo::

    T_new,t = T_obj,new · T_obj,src⁻¹ · T_src,t            (SE(3), 4x4 homogeneous)

then the arm is interpolated from its current commanded pose to the first mapped pose, and the
mapped segment is executed with the same absolute OSC_POSE controller (gripper commands copied).
Only successful episodes are kept (the generator's success filter).

Where the reference object has a rotational symmetry about its z axis (cubes: 4-fold, the can:
any angle), ``T_obj,new`` is replaced by the symmetric equivalent nearest ``T_obj,src`` -- the
same physical object pose, and the smallest wrist turn. A reference of ``None`` is the world
frame (fixed scene parts: the bin, the square peg).

The source set is read from a file (``--source-demos``, any of our hdf5 files with absolute
actions) or, by default, made on the fly from 10 teleop-style episodes of seeds disjoint from
the generated ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hpga_fast.envs import geometry as G

log = logging.getLogger(__name__)

# Reference object of each subtask segment, in order (None: the world frame).
SUBTASK_REFS: dict[str, tuple[str | None, ...]] = {
    "lift": ("cube", "cube"),
    "stack": ("cubeA", "cubeB", "cubeB"),
    "can": ("Can", None, None),
    "square": ("SquareNut", None, None),
    "mug": ("mug", "drawer", "drawer", "drawer"),
}
# Order of an object's rotational symmetry about its own z axis (0: continuous).
Z_SYMMETRY: dict[str, int] = {"cube": 4, "cubeA": 4, "cubeB": 4, "Can": 0}
# Source seeds start here (plus the generation seed): disjoint from generated episodes.
SOURCE_SEED_OFFSET = 5_000_000
# After a gripper event the segment goes on until the target has moved this far (m) -- the
# lift after a grasp, the rise after a release belong to it (MimicGen's subtask end offset):
# the next segment then starts in free space, and the interpolation into it does not drag the
# held object across the table ...
_EVENT_MOVE = 0.08
# ... or for at most this many steps.
_EVENT_MAX = 100


# ----------------------------------------------------------------------------- SE(3) math
def pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Homogeneous transforms from positions (..., 3) and xyzw quaternions (..., 4) ->
    (..., 4, 4), float64."""
    pos = np.asarray(pos, dtype=np.float64)
    T = np.zeros((*pos.shape[:-1], 4, 4))
    T[..., :3, :3] = G.quat_to_mat(quat)
    T[..., :3, 3] = pos
    T[..., 3, 3] = 1.0
    return T


def matrix_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_matrix`: (..., 4, 4) -> positions (..., 3), xyzw quats (..., 4)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=np.float64)
    lead = T.shape[:-2]
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(*lead, 4)
    return T[..., :3, 3].copy(), q


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) (R^T, -R^T p), exact for orthonormal R."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_segment(eef: np.ndarray, obj_src: np.ndarray, obj_new: np.ndarray) -> np.ndarray:
    """Map a segment's end-effector poses recorded at object pose ``obj_src`` to ``obj_new``.

    Parameters
    ----------
    eef : (n, 4, 4) end-effector poses of the source segment (world frame).
    obj_src, obj_new : (4, 4) reference-object poses in the source and the new scene.

    Returns
    -------
    (n, 4, 4): ``obj_new @ inv(obj_src) @ eef`` -- every pose keeps its pose relative to the
    object.
    """
    return np.asarray(obj_new) @ se3_inverse(obj_src) @ np.asarray(eef, dtype=np.float64)


def _rot_z(a: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(a), np.sin(a)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def nearest_symmetric(obj_new: np.ndarray, obj_src: np.ndarray, order: int) -> np.ndarray:
    """The pose among ``obj_new @ Rz(k 2pi / order)`` (any angle for ``order == 0``) whose
    rotation is closest to ``obj_src``'s; ``order == 1`` returns ``obj_new``."""
    if order == 1:
        return obj_new
    M = obj_new[:3, :3].T @ obj_src[:3, :3]
    best = float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))  # best z turn, any angle
    if order > 1:
        step = 2 * np.pi / order
        best = step * round(best / step)
    return obj_new @ _rot_z(best)


# ----------------------------------------------------------------------------- segmentation
@dataclass(frozen=True)
class SourceSegment:
    """Steps ``start:end`` of a source demo, relative to object ``ref`` (None: world)."""

    start: int
    end: int
    ref: str | None


def segment_boundaries(grip: np.ndarray) -> list[int]:
    """Step indices where a gripper command changes sign (grip (T,) in [-1, 1])."""
    s = np.sign(np.asarray(grip, dtype=np.float64))
    s[s == 0] = -1.0
    return [int(t) for t in np.nonzero(s[1:] != s[:-1])[0] + 1]


def split_demo(actions: np.ndarray, refs: tuple[str | None, ...]) -> list[SourceSegment]:
    """Split a demo's absolute actions (T, 7) into one segment per entry of ``refs``.

    A segment ends once the gripper event that closes it is done: after the change of the
    gripper command, when the commanded position has moved ``_EVENT_MOVE`` from where it was
    (the lift or rise that follows) or ``_EVENT_MAX`` steps later. Raises ValueError when the number of
    gripper events does not match ``refs`` (e.g. a demo with a retried grasp).
    """
    actions = np.asarray(actions, dtype=np.float64)
    events = segment_boundaries(actions[:, 6])
    if len(events) != len(refs) - 1:
        raise ValueError(f"{len(events)} gripper events, the task's segments need "
                         f"{len(refs) - 1}")
    cuts = []
    for i, t in enumerate(events):
        stop = min(events[i + 1] if i + 1 < len(events) else len(actions), t + _EVENT_MAX)
        moved = np.linalg.norm(actions[t:stop, :3] - actions[t, :3], axis=1) > _EVENT_MOVE
        cuts.append(t + int(np.argmax(moved)) if moved.any() else stop)
    edges = [0, *cuts, len(actions)]
    return [SourceSegment(edges[i], edges[i + 1], refs[i]) for i in range(len(refs))]


@dataclass
class SourceDemo:
    """One source demo: absolute actions (T, 7), object poses per name ((T, 3), (T, 4) xyzw)
    and its segments."""

    actions: np.ndarray
    obj_pos: dict[str, np.ndarray]
    obj_quat: dict[str, np.ndarray]
    segments: list[SourceSegment]
    name: str = ""


def make_source_demo(task: str, actions, obj_pos: dict, obj_quat: dict, name: str = ""
                     ) -> SourceDemo:
    """Build a :class:`SourceDemo` (raises ValueError if it does not split into the task's
    segments)."""
    refs = SUBTASK_REFS.get(task)
    if refs is None:
        raise ValueError(f"no subtask segmentation for task {task!r}; have "
                         f"{sorted(SUBTASK_REFS)}")
    actions = np.asarray(actions, dtype=np.float64)
    return SourceDemo(actions, {k: np.asarray(v, np.float64) for k, v in obj_pos.items()},
                      {k: np.asarray(v, np.float64) for k, v in obj_quat.items()},
                      split_demo(actions, refs), name)


# ----------------------------------------------------------------------------- execution
class MimicGenExpert:
    """Executes one source demo's segments re-targeted to the current scene.

    ``MimicGenExpert(env, rng, sources=[...])`` then ``reset(raw)`` and ``act(raw) -> (7,)``,
    the interface of :func:`hpga_fast.envs.experts.run_expert_episode`. The source demo is
    drawn from ``rng``; each segment is mapped when it starts, from the live object pose.

    Parameters
    ----------
    sources : the source demos (same task).
    speed : speed (m/s) of the interpolation into each mapped segment.
    noise : std (m) of Gaussian noise on executed target positions (MimicGen's action noise).
    """

    def __init__(self, env, rng: np.random.Generator, sources: list[SourceDemo],
                 speed: float = 0.15, noise: float = 0.001):
        if not sources:
            raise ValueError("MimicGenExpert needs at least one source demo")
        self.env, self.rng, self.sources = env, rng, sources
        self.speed, self.noise = float(speed), float(noise)

    def reset(self, raw: dict) -> None:
        self.src = self.sources[int(self.rng.integers(len(self.sources)))]
        self.seg_i = 0
        self.queue: list[np.ndarray] = []
        q = raw.get("robot0_eef_quat_site")
        if q is None:
            from hpga_fast.envs.registry import SITE_FROM_BODY

            q = G.quat_multiply(raw["robot0_eef_quat"], SITE_FROM_BODY)
        self.last = G.pose_to_action(raw["robot0_eef_pos"], q, -1.0)[0]

    def _ref_pose(self, raw: dict, ref: str | None, t_src: int) -> tuple[np.ndarray, np.ndarray]:
        if ref is None:
            return np.eye(4), np.eye(4)
        src = pose_matrix(self.src.obj_pos[ref][t_src], self.src.obj_quat[ref][t_src])
        new = pose_matrix(raw[f"{ref}_pos"], raw[f"{ref}_quat"])
        return src, nearest_symmetric(new, src, Z_SYMMETRY.get(ref, 1))

    def _plan_segment(self, raw: dict) -> None:
        seg = self.src.segments[self.seg_i]
        self.seg_i += 1
        if seg.end <= seg.start:  # the source succeeded before this segment began
            return
        a = self.src.actions[seg.start:seg.end]
        pos, quat, grip = G.action_to_pose(a)
        src, new = self._ref_pose(raw, seg.ref, seg.start)
        p_new, q_new = matrix_pose(transform_segment(pose_matrix(pos, quat), src, new))
        # Interpolate from the current command to the mapped start (gripper unchanged).
        p0, q0, g0 = G.action_to_pose(self.last)
        dist = float(np.linalg.norm(p_new[0] - p0[0]))
        ang = float(G.quat_angle(q_new[0], q0[0]))
        n = int(np.clip(round(max(dist / self.speed, ang / 1.5) * 20.0), 3, 60))
        for s in np.arange(1, n + 1) / n:
            p = p0[0] + s * (p_new[0] - p0[0])
            self.queue.append(G.pose_to_action(p, G.quat_slerp(q0[0], q_new[0], float(s)),
                                               g0[0])[0])
        p_new = p_new + self.rng.normal(0.0, self.noise, p_new.shape)
        self.queue.extend(G.pose_to_action(p_new, q_new, grip))

    def act(self, raw: dict) -> np.ndarray:
        while not self.queue and self.seg_i < len(self.src.segments):
            self._plan_segment(raw)
        if self.queue:
            self.last = self.queue.pop(0)
        return self.last


# ----------------------------------------------------------------------------- source sets
def source_from_episode(task: str, ep) -> SourceDemo:
    """:class:`SourceDemo` of an :class:`hpga_fast.envs.experts.Episode` (raw object keys)."""
    from hpga_fast.envs.registry import get_task

    objs = get_task(task).objects
    return make_source_demo(task, ep.actions, {o: ep.obs[f"{o}_pos"] for o in objs},
                            {o: ep.obs[f"{o}_quat"] for o in objs}, name=f"seed_{ep.seed}")


def load_sources(path, task: str) -> list[SourceDemo]:
    """Source demos from one of our hdf5 files; demos that do not split into the task's
    segments (a retried grasp) are left out with a log line. Raises ValueError if the file
    holds delta actions, another task, or no usable demo."""
    import h5py

    from hpga_fast.data.hdf5 import read_demos
    from hpga_fast.envs.registry import get_task

    spec = get_task(task)
    with h5py.File(path, "r") as f:
        conv = f["data"].attrs.get("action_convention", "absolute") if "data" in f else None
    if isinstance(conv, bytes):
        conv = conv.decode()
    if conv != "absolute":
        raise ValueError(f"{path}: source demos need absolute actions, the file says "
                         f"action_convention={conv!r}")
    out = []
    for d in read_demos(path):
        if d.task != spec.name:
            raise ValueError(f"{path}: demos of task {d.task!r}, need {spec.name!r}")
        pos = {o: d.obs["obj_pos"][:, i] for i, o in enumerate(spec.objects)}
        quat = {o: d.obs["obj_quat"][:, i] for i, o in enumerate(spec.objects)}
        try:
            out.append(make_source_demo(spec.name, d.actions, pos, quat, name=d.name))
        except ValueError as e:
            log.info("%s: %s left out of the source set (%s)", path, d.name, e)
    if not out:
        raise ValueError(f"{path}: no demo splits into the {spec.name} subtasks "
                         f"{SUBTASK_REFS.get(spec.name)}")
    return out


def make_sources(task: str, n: int, seed: int, style: str = "teleop",
                 max_attempts: int | None = None, env=None) -> list[SourceDemo]:
    """``n`` source demos made on the fly: successful ``style`` episodes of seeds
    ``SOURCE_SEED_OFFSET + seed + i`` that split cleanly into the task's segments."""
    from hpga_fast.envs.experts import run_expert_episode
    from hpga_fast.envs.registry import get_task, make_env
    from hpga_fast.envs.teleop import expert_class

    spec = get_task(task)
    cls = expert_class(spec.name, style)
    env = make_env(spec.name, seed) if env is None else env
    max_attempts = 4 * n + 10 if max_attempts is None else int(max_attempts)
    out: list[SourceDemo] = []
    attempts = 0
    for i in range(max_attempts):
        if len(out) >= n:
            break
        attempts += 1
        ep = run_expert_episode(env, spec.name, SOURCE_SEED_OFFSET + seed + i, expert_cls=cls)
        if not ep.success:
            continue
        try:
            out.append(source_from_episode(spec.name, ep))
        except ValueError as e:
            log.debug("source episode %d left out: %s", ep.seed, e)
    if len(out) < n:
        raise RuntimeError(f"{spec.name}: only {len(out)} of {n} source demos within "
                           f"{max_attempts} {style} attempts")
    log.info("%s: %d %s source demos from %d attempts", spec.name, n, style, attempts)
    return out
