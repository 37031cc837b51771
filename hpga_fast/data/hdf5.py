"""robomimic low_dim hdf5 layout: reader, writer and layout check.

Layout (robomimic's, plus per-object pose keys of our own)::

    data                     attrs: env_args (JSON: env_name, type, env_kwargs [, task]),
                                    total (sum of num_samples), action_convention,
                                    controller_type, demo_style, demo_source
    data/demo_<i>            attrs: num_samples (T) [, seed] [, model_file, convert_* (converted)]
        actions      (T, 7)  absolute OSC_POSE targets (pos 3, axis-angle 3, gripper 1), float64
        rewards      (T,)
        dones        (T,)    1 at the last step
        states       (T, S)  robosuite flattened sim states (time, qpos, qvel), before actions,
                             float64
        obs/robot0_eef_pos       (T, 3)  float32, as every obs key
        obs/robot0_eef_quat      (T, 4) xyzw (hand body, robosuite's key)
        obs/robot0_gripper_qpos  (T, 2)
        obs/obj_<name>_pos       (T, 3)  per TaskSpec.objects (ours; tasks without a layout)
        obs/obj_<name>_quat      (T, 4)  xyzw
        obs/object               (T, D)  robomimic's flat object vector
        obs/<scalar key>         (T, k)  per TaskSpec.extra_scalars
        next_obs/<key>           every obs key, one step later (robomimic's next_obs): a
                                 virtual dataset over obs/<key> rows 1.. and final_obs
        final_obs    (1, D)  the observation after the last action, every obs key's columns
        (obs/robot0_joint_pos, ..._vel, ..._gripper_qvel: stored, unused)

Not stored (:func:`stored_obs`): keys derivable from stored ones -- ``robot0_joint_pos_cos``/
``_sin``, ``robot0_eef_quat_site``, and ``obj_<name>_pos|_quat`` where ``obs/object`` holds them
(tasks with a robomimic object layout; ``read_demos`` decodes it).

Every dataset is gzip-compressed (after HDF5's byte shuffle), see :func:`put_dataset`; the file
uses HDF5 1.10's format (virtual datasets, compact chunk indexes). Files of the plain layout
(robomimic's own, uncompressed float64) read the same.
    mask/train, mask/valid   byte strings of demo names

What :func:`read_demos` needs per demo: ``actions``, ``obs/robot0_eef_pos``,
``obs/robot0_eef_quat``, ``obs/robot0_gripper_qpos``, the scalar keys, and each object's pose
from the first source present: ``obs/obj_<name>_pos|_quat`` (ours), ``obs/<name>_pos|_quat``
(robosuite's raw keys), or robomimic's ``obs/object`` decoded with
:data:`hpga_fast.envs.registry.ROBOMIMIC_OBJECT_LAYOUT` (lift, can, stack, square; pose entries
first, as in robomimic's released datasets -- not available for mug). ``rewards``, ``dones`` and
``states`` are read when present; ``num_samples`` and every per-step array must agree in length.
``data.attrs["env_args"]`` names the task (our ``task`` field, or ``env_name`` matched against
the registry, or a published name of :mod:`hpga_fast.data.published`) unless ``task=`` is
given. ``mask/*`` is optional: without it every demo counts as
``train``. ``next_obs/<key>`` (robomimic's, same keys as ``obs``) is written, not needed.
``data.attrs`` also record ``action_convention`` ("absolute": actions are OSC_POSE targets;
"delta": robosuite delta commands) and ``controller_type``, and how the demos were made
(``demo_style``, ``demo_source``).

Every problem with a file raises one ``ValueError`` naming the file, the demo and the key.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hpga_fast.atomic import atomic_path

log = logging.getLogger(__name__)

ROBOT_OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
LAYOUT_KEYS = ("actions", "rewards", "dones", "states")


@dataclass
class Demo:
    """One demonstration as the policies consume it.

    Attributes
    ----------
    name : hdf5 group name (``demo_<i>``).
    obs : :func:`extract_obs` keys stacked over time: eef_pos (T, 3), eef_quat (T, 4),
        gripper (T, 2), obj_pos (T, n, 3), obj_quat (T, n, 4), scalars (T, m).
    actions : (T, 7).
    rewards, dones : (T,) or None when the file lacks them.
    states : (T, S) or None.
    env_args : parsed ``data.attrs["env_args"]``.
    task : registry task name.
    splits : mask names that list this demo ("train", "valid").
    attrs : the demo group's attributes.
    """

    name: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray | None
    dones: np.ndarray | None
    states: np.ndarray | None
    env_args: dict
    task: str
    splits: frozenset = field(default_factory=frozenset)
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


def _err(path, demo, key, msg) -> ValueError:
    where = f"{path}"
    if demo is not None:
        where += f", demo {demo!r}"
    if key is not None:
        where += f", key {key!r}"
    return ValueError(f"{where}: {msg}")


def _open(path):
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from None


def _demo_sort_key(name: str):
    m = re.search(r"(\d+)$", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


def _parse_env_args(path, f) -> dict:
    if "data" not in f:
        raise _err(path, None, "data", "missing group")
    raw = f["data"].attrs.get("env_args")
    if raw is None:
        raise _err(path, None, "data.attrs['env_args']", "missing attribute")
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        env_args = json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise _err(path, None, "data.attrs['env_args']", f"not valid JSON ({e})") from None
    if not isinstance(env_args, dict) or "env_name" not in env_args:
        raise _err(path, None, "data.attrs['env_args']", "needs a JSON object with 'env_name'")
    return env_args


def _infer_task(path, env_args: dict, task: str | None) -> str:
    from hpga_fast.envs.registry import TASKS, get_task

    if task is not None:
        return get_task(task).name
    if env_args.get("task") in TASKS:
        return env_args["task"]
    matches = [s.name for s in TASKS.values() if s.env_name == env_args["env_name"]]
    if not matches:  # a published name (robomimic's, MimicGen's Stack_D0, ...)
        from hpga_fast.data.published import PUBLISHED_ENVS

        matches = [PUBLISHED_ENVS[env_args["env_name"]]] if env_args["env_name"] in \
            PUBLISHED_ENVS else []
    if len(matches) != 1:
        raise _err(path, None, "data.attrs['env_args']",
                   f"cannot tell the task from env_name {env_args['env_name']!r}; pass task=")
    return matches[0]


def _read_masks(path, f) -> dict[str, set]:
    masks: dict[str, set] = {}
    if "mask" not in f:
        return masks
    for k in f["mask"]:
        names = set()
        for n in np.asarray(f["mask"][k][()]).reshape(-1):
            names.add(n.decode() if isinstance(n, bytes) else str(n))
        masks[k] = names
    return masks


def _get(path, demo, grp, key) -> np.ndarray:
    if key not in grp:
        raise _err(path, demo, key, "missing dataset")
    return np.asarray(grp[key][()])


def _object_poses(path, demo, obs_grp, task) -> dict[str, np.ndarray]:
    """Raw-style ``<name>_pos`` / ``<name>_quat`` arrays for every task object."""
    from hpga_fast.envs.registry import ROBOMIMIC_OBJECT_LAYOUT, get_task

    spec = get_task(task)
    out = {}
    layout = ROBOMIMIC_OBJECT_LAYOUT.get(spec.name)
    flat = None
    for o in spec.objects:
        for s in ("pos", "quat"):
            ours, raw = f"obj_{o}_{s}", f"{o}_{s}"
            if ours in obs_grp:
                out[raw] = np.asarray(obs_grp[ours][()])
            elif raw in obs_grp:
                out[raw] = np.asarray(obs_grp[raw][()])
            elif layout is not None and "object" in obs_grp:
                if flat is None:
                    flat = np.asarray(obs_grp["object"][()])
                    need = sum(n for _, n in layout)
                    if flat.ndim != 2 or flat.shape[1] < need:
                        raise _err(path, demo, "obs/object",
                                   f"expected (T, >={need}) for task {spec.name!r}, "
                                   f"got {flat.shape}")
                start = 0
                for k, n in layout:
                    if k == raw:
                        out[raw] = flat[:, start:start + n]
                        break
                    start += n
                else:
                    raise _err(path, demo, f"obs/{ours}", "missing, and not in the object layout")
            else:
                raise _err(path, demo, f"obs/{ours}",
                           "missing dataset (nor obs/" + raw
                           + (", obs/object" if layout is not None else "") + ")")
    return out


def read_demos(path, task: str | None = None, demos: Iterable[str] | None = None) -> list[Demo]:
    """Read every demo (or the named ones) of a robomimic-layout file.

    Parameters
    ----------
    path : hdf5 file.
    task : registry task name; inferred from ``env_args`` when None.
    demos : subset of demo names (default: all, in numeric order).

    Returns
    -------
    list of :class:`Demo`. Raises ValueError (file, demo, key) on any missing key or length
    mismatch, FileNotFoundError for a missing file.
    """
    from hpga_fast.envs.registry import extract_obs, get_task

    with _open(path) as f:
        env_args = _parse_env_args(path, f)
        task = _infer_task(path, env_args, task)
        spec = get_task(task)
        masks = _read_masks(path, f)
        data = f["data"]
        names = sorted((k for k in data if k.startswith("demo")), key=_demo_sort_key)
        if demos is not None:
            want = list(demos)
            missing = [d for d in want if d not in data]
            if missing:
                raise _err(path, missing[0], None, "no such demo")
            names = want
        if not names:
            raise _err(path, None, "data", "holds no demo_* groups")
        for k, members in masks.items():
            unknown = sorted(members - set(data))
            if unknown:
                raise _err(path, unknown[0], f"mask/{k}", "lists a demo the file does not hold")
        out = []
        for name in names:
            g = data[name]
            if "obs" not in g:
                raise _err(path, name, "obs", "missing group")
            og = g["obs"]
            actions = _get(path, name, g, "actions").astype(np.float64)
            if actions.ndim != 2 or actions.shape[1] != 7:
                raise _err(path, name, "actions", f"expected shape (T, 7), got {actions.shape}")
            T = len(actions)
            if T == 0:
                raise _err(path, name, "actions", "empty demo")
            if "num_samples" in g.attrs and int(g.attrs["num_samples"]) != T:
                raise _err(path, name, "num_samples",
                           f"attribute says {int(g.attrs['num_samples'])}, actions have {T}")
            raw = {k: _get(path, name, og, k) for k in ROBOT_OBS_KEYS}
            raw.update(_object_poses(path, name, og, spec.name))
            for k in spec.extra_scalars:
                raw[k] = _get(path, name, og, k)
            for k, v in raw.items():
                key = f"obs/{k}" if k in og else f"obs/(object pose) {k}"
                if len(v) != T:
                    raise _err(path, name, key, f"has {len(v)} steps, actions have {T}")
            opt = {}
            for k in ("rewards", "dones", "states"):
                if k in g:
                    v = np.asarray(g[k][()])
                    if len(v) != T:
                        raise _err(path, name, k, f"has {len(v)} steps, actions have {T}")
                    opt[k] = v
                else:
                    opt[k] = None
            raw = {k: (v.reshape(T, -1) if k in spec.extra_scalars else v) for k, v in raw.items()}
            obs = extract_obs(spec, raw)
            out.append(Demo(
                name=name, obs=obs, actions=actions,
                rewards=opt["rewards"], dones=opt["dones"], states=opt["states"],
                env_args=env_args, task=spec.name,
                splits=frozenset(k for k, m in masks.items() if name in m) if masks
                else frozenset({"train"}),
                attrs={k: (v.item() if hasattr(v, "item") else v) for k, v in g.attrs.items()},
            ))
    return out


def check_layout(path) -> dict:
    """Strict check of the full robomimic low_dim layout (what :func:`write_demos` makes).

    Checks: ``data.attrs['env_args']`` JSON with env_name/env_kwargs, ``data.attrs['total']``,
    per demo ``num_samples`` and ``actions/rewards/dones/states`` and the robot obs keys with
    matching lengths, ``mask/train`` and ``mask/valid`` present, disjoint and covering known
    demos; then a full :func:`read_demos`. Returns a summary dict (task, n_demos, total).
    """
    with _open(path) as f:
        env_args = _parse_env_args(path, f)
        if "env_kwargs" not in env_args:
            raise _err(path, None, "data.attrs['env_args']", "lacks 'env_kwargs'")
        data = f["data"]
        names = [k for k in data if k.startswith("demo")]
        total = 0
        for name in names:
            g = data[name]
            if "num_samples" not in g.attrs:
                raise _err(path, name, "num_samples", "missing attribute")
            T = int(g.attrs["num_samples"])
            for k in LAYOUT_KEYS:
                v = _get(path, name, g, k)
                if len(v) != T:
                    raise _err(path, name, k, f"has {len(v)} steps, num_samples is {T}")
            if "obs" not in g:
                raise _err(path, name, "obs", "missing group")
            for k in ROBOT_OBS_KEYS:
                v = _get(path, name, g["obs"], k)
                if len(v) != T:
                    raise _err(path, name, f"obs/{k}", f"has {len(v)} steps, num_samples is {T}")
            total += T
        if "total" not in data.attrs:
            raise _err(path, None, "data.attrs['total']", "missing attribute")
        if int(data.attrs["total"]) != total:
            raise _err(path, None, "data.attrs['total']",
                       f"says {int(data.attrs['total'])}, demos sum to {total}")
        masks = _read_masks(path, f)
        for k in ("train", "valid"):
            if k not in masks:
                raise _err(path, None, f"mask/{k}", "missing dataset")
        if masks["train"] & masks["valid"]:
            raise _err(path, sorted(masks["train"] & masks["valid"])[0], "mask",
                       "demo is in both mask/train and mask/valid")
    demos = read_demos(path)
    return {"task": demos[0].task, "n_demos": len(demos), "total": total,
            "env_name": env_args["env_name"]}


def split_names(names: Sequence[str], seed: int, valid_frac: float = 0.1) -> dict[str, list[str]]:
    """Deterministic train/valid split; at least one valid demo when there are >= 2."""
    names = list(names)
    rng = np.random.default_rng([int(seed), 0x5EED])
    perm = rng.permutation(len(names))
    n_valid = int(round(valid_frac * len(names)))
    if len(names) >= 2:
        n_valid = max(1, n_valid)
    valid = sorted((names[i] for i in perm[:n_valid]), key=_demo_sort_key)
    train = sorted((names[i] for i in perm[n_valid:]), key=_demo_sort_key)
    return {"train": train, "valid": valid}


# Storage: every dataset gzip-compressed (byte-shuffled first, which makes float columns
# compress), one chunk per dataset (a demo's arrays are small and read whole), and HDF5 1.10's
# file format, whose single-chunk index costs a few bytes where 1.8's B-tree node costs ~2 KB per
# dataset (thousands of datasets per file); h5py >= 2.10 / HDF5 >= 1.10 read it, as robomimic
# needs anyway. Observations are float32, what the trainer reads (SequenceDataset.arrays).
LIBVER = ("v110", "latest")
# obs keys not stored: functions of another stored key (joint_pos; eef_quat times the fixed
# site-from-body rotation, hpga_fast.envs.registry.SITE_FROM_BODY)
DERIVED_OBS = ("robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_eef_quat_site")
OBS_DTYPE = np.float32
GZIP_LEVEL = 4


def put_dataset(group, name: str, data: np.ndarray):
    """Create ``group[name]`` holding ``data``, compressed (see :data:`LIBVER`)."""
    data = np.ascontiguousarray(data)
    if data.size == 0:
        return group.create_dataset(name, data=data)
    return group.create_dataset(name, data=data, chunks=data.shape, compression="gzip",
                                compression_opts=GZIP_LEVEL, shuffle=True)


def write_next_obs(demo_group, obs: Mapping[str, np.ndarray],
                   final: Mapping[str, np.ndarray] | None) -> None:
    """robomimic's ``next_obs/<key>`` without a second copy of ``obs``.

    Each ``next_obs/<key>`` is an HDF5 virtual dataset: rows ``0..T-2`` map onto rows
    ``1..T-1`` of ``obs/<key>`` in the same file, row ``T-1`` onto its columns of the one
    ``final_obs`` dataset (1, sum of widths; the observation after the last action, see
    :func:`next_obs_last`; attribute ``keys``: JSON ``[key, first column, width]``). One
    dataset rather than one per key: each HDF5 dataset costs ~0.5 KB of headers, per demo.
    h5py and robomimic read ``next_obs/<key>`` as a plain (T, k) array. ``obs`` values are
    (T, k) datasets of one dtype.
    """
    import h5py

    base = demo_group.name
    og = demo_group["obs"]
    last = next_obs_last(obs, final)
    keys = [k for k in obs if k in og]
    if not keys:
        return
    dtype = og[keys[0]].dtype
    row = np.concatenate([np.asarray(last[k], dtype=dtype).reshape(1, -1) for k in keys], axis=1)
    fin = put_dataset(demo_group, "final_obs", row)
    cols, c = [], 0
    ng = demo_group.create_group("next_obs")
    for k in keys:
        v = og[k]
        T, w = v.shape
        layout = h5py.VirtualLayout(shape=v.shape, dtype=dtype)
        if T > 1:
            layout[: T - 1] = h5py.VirtualSource(".", f"{base}/obs/{k}", shape=v.shape,
                                                 dtype=dtype)[1:]
        layout[T - 1:] = h5py.VirtualSource(".", f"{base}/final_obs", shape=row.shape,
                                            dtype=dtype)[:, c:c + w]
        ng.create_virtual_dataset(k, layout)
        cols.append([k, c, w])
        c += w
    fin.attrs["keys"] = json.dumps(cols)


def stored_obs(task: str, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The observation keys a file stores: ``obs`` as (T, k) arrays of :data:`OBS_DTYPE`,
    less what is derivable from another stored key (:data:`DERIVED_OBS`; and each object's
    pose keys where robomimic's ``object`` vector holds them, :func:`read_demos` decodes it)."""
    from hpga_fast.envs.registry import ROBOMIMIC_OBJECT_LAYOUT, get_task

    spec = get_task(task)
    drop = set(DERIVED_OBS)
    if "object" in obs and spec.name in ROBOMIMIC_OBJECT_LAYOUT:
        drop |= {f"{pre}{o}_{s}" for o in spec.objects for s in ("pos", "quat")
                 for pre in ("", "obj_")}
    return {k: np.asarray(v, dtype=OBS_DTYPE).reshape(len(v), -1) for k, v in obs.items()
            if k not in drop}


def next_obs_last(obs: Mapping[str, np.ndarray], final: Mapping[str, np.ndarray] | None
                  ) -> dict[str, np.ndarray]:
    """The last row of robomimic's ``next_obs`` per key: ``final[k]``, or the last observation
    repeated where ``final`` lacks k."""
    out = {}
    for k, v in obs.items():
        v = np.asarray(v)
        out[k] = np.asarray(final[k]).reshape(v.shape[1:]) if final and k in final else v[-1]
    return out


def write_demos(path, task: str, episodes: Sequence, env_args: Mapping, split_seed: int = 0,
                valid_frac: float = 0.1, attrs: Mapping | None = None,
                masks: Mapping[str, Sequence[str]] | None = None) -> None:
    """Write episodes in the robomimic layout, atomically (temp file + ``os.replace``).

    Parameters
    ----------
    path : destination file (parent folders are created).
    task : registry task name (fixes which raw object keys become ``obj_<name>_*``).
    episodes : objects with ``actions (T, 7)``, ``rewards (T,)``, ``states (T, S)``,
        ``obs`` (raw robosuite key -> (T, ...)) and ``seed`` (see experts.Episode).
    env_args : robomimic env metadata (env_name, type, env_kwargs, ...), stored as JSON.
    split_seed : seed of the train/valid split.
    valid_frac : share of demos in ``mask/valid``.
    attrs : extra attributes of the ``data`` group (e.g. ``action_convention``,
        ``controller_type``, ``demo_style``); values must be str, int or float.
    masks : filter key -> demo names to store as ``mask/<key>`` (None: a train/valid split
        from ``split_seed``).

    An episode may carry ``name`` (its group name; default ``demo_<i>``), ``attrs`` (the demo
    group's attributes) and ``states = None`` (no ``states`` dataset).

    Each demo also gets ``next_obs/<key>`` (robomimic's layout) from the episode's ``obs`` and,
    for the last step, its ``final_obs`` where the episode has one.
    """
    import h5py

    from hpga_fast.envs.registry import get_task

    spec = get_task(task)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    renames = {f"{o}_{s}": f"obj_{o}_{s}" for o in spec.objects for s in ("pos", "quat")}
    with atomic_path(path) as tmp, h5py.File(tmp, "w", libver=LIBVER) as f:
        data = f.create_group("data")
        names, total = [], 0
        for i, ep in enumerate(episodes):
            name = getattr(ep, "name", None) or f"demo_{i}"
            g = data.create_group(name)
            T = len(ep.actions)
            g.attrs["num_samples"] = T
            if getattr(ep, "seed", None) is not None:
                g.attrs["seed"] = int(ep.seed)
            for k, v in dict(getattr(ep, "attrs", None) or {}).items():
                g.attrs[k] = v
            # actions and states stay float64: replay (generate.replay_check, data.convert)
            # restores states and re-runs actions, and contact dynamics amplify rounding
            put_dataset(g, "actions", np.asarray(ep.actions, dtype=np.float64))
            put_dataset(g, "rewards", np.asarray(ep.rewards, dtype=np.float64))
            dones = np.zeros(T, dtype=np.int64)
            dones[-1] = 1
            put_dataset(g, "dones", dones)
            if getattr(ep, "states", None) is not None:
                put_dataset(g, "states", np.asarray(ep.states, dtype=np.float64))
            og = g.create_group("obs")
            obs = stored_obs(spec.name, ep.obs)
            for k, v in obs.items():
                put_dataset(og, renames.get(k, k), v)
            write_next_obs(g, {renames.get(k, k): v for k, v in obs.items()},
                           {renames.get(k, k): v
                            for k, v in (getattr(ep, "final_obs", None) or {}).items()})
            names.append(name)
            total += T
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(dict(env_args))
        data.attrs["action_convention"] = "absolute"  # OSC_POSE targets, not offsets
        for k, v in dict(attrs or {}).items():
            data.attrs[k] = v
        split = split_names(names, split_seed, valid_frac) if masks is None else masks
        mask = f.create_group("mask")
        for k, v in split.items():
            mask.create_dataset(k, data=np.array(v, dtype="S"))
    log.info("wrote %d demos (%d steps) to %s", len(names), total, path)
