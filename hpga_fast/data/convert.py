"""Convert a delta-action robomimic / MimicGen file to the absolute OSC_POSE actions we train on.

``python -m hpga_fast.data.convert IN OUT [--workers=N] [--model=file|env] [--report=JSON]``

robomimic's proficient-human files and MimicGen's generated ones store robosuite's default
*delta* OSC_POSE commands. As Diffusion Policy does for robomimic data, each step's absolute
action is the controller's own goal: restore the recorded sim state, hand the delta command to
a delta OSC_POSE controller (world frame, the file's scaling) and read its goal pose -- grip
site position and orientation (as a rotation vector) -- then keep the gripper command.

Checks, per demo (the report: a log line each, ``--report`` JSON, and attributes of the demo
group in OUT):

- ``step_pos_err`` / ``step_rot_err`` (max, mean; m, rad): from each recorded state, one step
  of the absolute action against the recorded next end-effector pose (``obs/robot0_eef_pos``,
  ``robot0_eef_quat``). A conversion is refused, naming the demo, when the max exceeds
  :data:`STEP_POS_TOL` (5 mm) or :data:`STEP_ROT_TOL` (0.05 rad).
- ``replay_pos_err`` / ``replay_rot_err`` (max, mean): the absolute actions replayed open loop
  from the recorded start state, against the recorded path (reported, not a refusal: contact
  can send a replay elsewhere without the conversion being wrong).
- ``delta_success`` / ``abs_success``: the task's success predicate at any step of the delta and
  of the absolute replay. Refused when the delta replay succeeds and the absolute one does not.

Models: files made with robosuite <= 1.4 store the scene's MJCF per demo (``data/demo_k``
attribute ``model_file``). ``--model=file`` (default) loads it into our robosuite 1.5.2 env
(asset paths re-rooted by robosuite's ``edit_model_xml``) before restoring that demo's states;
a demo without the attribute, or whose XML robosuite 1.5.2 cannot load, is refused by name.
``--model=env`` restores the states in our env's own model instead (object sizes and placement
of fixed parts as our env builds them). Either way the state width must equal our model's
``1 + nq + nv``; checked before any work. What is not checked: that a robosuite 1.4 XML loads
in 1.5.2 (no such file is reachable from here; our tests use files our own envs wrote), and
that its physics matches 1.4's -- the step errors above are the measure of both.

Output: the robomimic layout of :mod:`hpga_fast.data.hdf5` (compressed), the input's demo
names, observations (float32) and ``mask/*`` filter keys, actions replaced, ``states`` kept;
``data.attrs["action_convention"] = "absolute"``, env_args for our env with the source's
``env_name`` kept as ``source_env_name``.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from hpga_fast.cli import UserError, check_writable_file, die_with_parent, exit_on_sigterm, run_cli

log = logging.getLogger(__name__)

STEP_POS_TOL = 0.005  # m, max one-step end-effector position error
STEP_ROT_TOL = 0.05  # rad, max one-step end-effector rotation error
MODELS = ("file", "env")


@dataclass
class ConvertArgs:
    """The flags of ``python -m hpga_fast.data.convert IN OUT``."""

    workers: int | None = None  # converting processes; None: min(2, cpu count)
    model: str = "file"  # file: each demo's stored model_file XML; env: our env's model
    report: str | None = None  # also write the per-demo report as JSON here
    overwrite: bool = False  # replace an existing OUT
    no_progress: bool = False  # no progress bar


def _quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle (rad) between xyzw unit quaternions, (..., 4) -> (...)."""
    d = np.abs(np.sum(q1 * q2, axis=-1)) / (np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def inspect_input(path: Path, model: str) -> dict:
    """Everything refusable about IN before any env is stepped (one-line UserError each)."""
    import h5py

    from hpga_fast.data.hdf5 import _demo_sort_key, _read_masks, read_demos
    from hpga_fast.data.published import file_controller, task_of_env_name

    if not path.is_file():
        raise UserError(f"input {str(path)!r}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise UserError(f"input {str(path)!r}: not a readable HDF5 file ({e})") from None
    with f:
        raw = f["data"].attrs.get("env_args") if "data" in f else None
        if raw is None:
            raise UserError(f"input {str(path)!r}: no data.attrs['env_args'] (not robomimic's "
                            "layout)")
        try:
            env_args = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
            env_name = env_args["env_name"]
        except (ValueError, KeyError, TypeError):
            raise UserError(f"input {str(path)!r}: data.attrs['env_args'] is not robomimic's "
                            f"JSON with env_name: {str(raw)[:80]!r}") from None
        try:
            task = task_of_env_name(env_name)
            ctrl = file_controller(env_args)
        except ValueError as e:
            raise UserError(f"input {str(path)!r}: {e}") from None
        conv = f["data"].attrs.get("action_convention")
        conv = conv.decode() if isinstance(conv, bytes) else conv
        if conv == "absolute" or not ctrl["delta"]:
            raise UserError(f"input {str(path)!r} already holds absolute actions "
                            "(nothing to convert): train on it directly")
        if ctrl["type"] != "OSC_POSE":
            raise UserError(f"input {str(path)!r}: controller {ctrl['type']!r}, only delta "
                            "OSC_POSE is converted")
        data = f["data"]
        names = sorted((k for k in data if k.startswith("demo")), key=_demo_sort_key)
        if not names:
            raise UserError(f"input {str(path)!r} holds no demo_* groups")
        for n in names:
            g = data[n]
            for k in ("actions", "states"):
                if k not in g:
                    raise UserError(f"input {str(path)!r}, demo {n!r}: no {k!r} dataset "
                                    "(conversion replays the recorded states)")
            w = g["actions"].shape
            if len(w) != 2 or w[1] != 7:
                raise UserError(f"input {str(path)!r}, demo {n!r}: actions of shape {w}, expected "
                                "(T, 7) (one arm: 6 OSC_POSE deltas and a gripper command)")
            if model == "file" and "model_file" not in g.attrs:
                raise UserError(f"input {str(path)!r}, demo {n!r}: no model_file attribute; "
                                "pass --model=env to use our env's model")
        state_width = {int(data[n]["states"].shape[-1]) for n in names}
        masks = {k: sorted(v, key=_demo_sort_key) for k, v in _read_masks(path, f).items()}
    try:  # obs keys, lengths, object layout: the reader's own checks
        read_demos(path, task=task)
    except ValueError as e:
        raise UserError(str(e)) from None
    return {"task": task, "env_args": env_args, "controller": ctrl, "names": names,
            "state_width": state_width, "masks": masks}


_W: dict = {}


def _init_worker(path: str, task: str, ctrl: dict, model: str, pool_worker: bool = False):
    if pool_worker:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        die_with_parent()
    from hpga_fast.data.published import delta_controller_config
    from hpga_fast.envs.registry import make_env

    _W.update(path=path, task=task, model=model, xml=None,
              delta=make_env(task, 0, controller_configs=delta_controller_config(ctrl)),
              abs=make_env(task, 0))
    for env in (_W["delta"], _W["abs"]):
        env.reset()


def _load_model(xml: str | None) -> None:
    """Both envs on the demo's stored model (unchanged when it is the one already loaded)."""
    if xml is None or xml == _W["xml"]:
        return
    for env in (_W["delta"], _W["abs"]):
        env.reset_from_xml_string(env.edit_model_xml(xml))
    _W["xml"] = xml


def _restore(env, state: np.ndarray) -> None:
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


def _replay(env, state0, actions):
    """Open-loop replay from ``state0``: eef positions/quats after each action, success."""
    from hpga_fast.envs.registry import task_success

    env.reset()
    _restore(env, state0)
    pos, quat, ok = [], [], False
    for a in actions:
        obs, *_ = env.step(a)
        pos.append(obs["robot0_eef_pos"])
        quat.append(obs["robot0_eef_quat"])
        ok = ok or task_success(env)
    return np.array(pos), np.array(quat), ok


def _pool_init(*args) -> None:
    from hpga_fast.envs.pool import guarded_start

    guarded_start(_W, _init_worker, *args)


def convert_demo(name: str) -> tuple[str, np.ndarray | None, dict]:
    """Absolute actions (T, 7) of one demo and its report (``error`` set when it failed)."""
    import h5py
    from scipy.spatial.transform import Rotation

    from hpga_fast.envs.pool import check_started

    check_started(_W, "conversion")  # a worker that could not start ends convert()

    t0 = time.perf_counter()
    with h5py.File(_W["path"], "r") as f:
        g = f["data"][name]
        states = np.asarray(g["states"][()], dtype=np.float64)
        actions = np.asarray(g["actions"][()], dtype=np.float64)
        eef_pos = np.asarray(g["obs/robot0_eef_pos"][()], dtype=np.float64)
        eef_quat = np.asarray(g["obs/robot0_eef_quat"][()], dtype=np.float64)
        xml = g.attrs.get("model_file") if _W["model"] == "file" else None
    if isinstance(xml, bytes):
        xml = xml.decode()
    try:
        _load_model(xml)
    except Exception as e:  # robosuite / mujoco raise several kinds on a model they reject
        return name, None, {"error": f"its model_file XML does not load in our robosuite "
                                     f"({type(e).__name__}: {str(e)[:120]}); try --model=env"}
    denv, aenv = _W["delta"], _W["abs"]
    width = denv.sim.get_state().flatten().shape[0]
    if states.shape[1] != width:
        return name, None, {"error": f"states have {states.shape[1]} columns, our {_W['task']} "
                                     f"model's state has {width} (1 + nq + nv)"}
    ctrl = denv.robots[0].part_controllers["right"]
    out = np.empty_like(actions)
    for t in range(len(actions)):
        _restore(denv, states[t])
        ctrl.update(force=True)
        ctrl.set_goal(actions[t, :6])
        out[t, :3] = ctrl.goal_pos
        out[t, 3:6] = Rotation.from_matrix(ctrl.goal_ori).as_rotvec()
    out[:, 6] = actions[:, 6]
    # one step of each absolute action from its recorded state, against the recorded next pose
    sp, sq = [], []
    for t in range(len(actions) - 1):
        _restore(aenv, states[t])
        obs, *_ = aenv.step(out[t])
        sp.append(obs["robot0_eef_pos"])
        sq.append(obs["robot0_eef_quat"])
    rp, rq, abs_ok = _replay(aenv, states[0], out)
    _, _, delta_ok = _replay(denv, states[0], actions)
    rep = {"steps": len(actions), "delta_success": bool(delta_ok), "abs_success": bool(abs_ok)}
    for what, p, q in (("step", np.array(sp), np.array(sq)), ("replay", rp[:-1], rq[:-1])):
        pe = np.linalg.norm(p - eef_pos[1:], axis=-1) if len(p) else np.zeros(1)
        re = _quat_angle(q, eef_quat[1:]) if len(q) else np.zeros(1)
        rep.update({f"{what}_pos_err_max": float(pe.max()), f"{what}_pos_err_mean": float(pe.mean()),
                    f"{what}_rot_err_max": float(re.max()), f"{what}_rot_err_mean": float(re.mean())})
    rep["wall_s"] = time.perf_counter() - t0
    return name, out, rep


def off_reason(rep: dict) -> str | None:
    """Why a demo's conversion is off (None when it is not)."""
    if "error" in rep:
        return rep["error"]
    if rep["step_pos_err_max"] > STEP_POS_TOL or rep["step_rot_err_max"] > STEP_ROT_TOL:
        return (f"one-step error {rep['step_pos_err_max'] * 1e3:.2f} mm / "
                f"{rep['step_rot_err_max']:.3f} rad exceeds {STEP_POS_TOL * 1e3:g} mm / "
                f"{STEP_ROT_TOL:g} rad")
    if rep["delta_success"] and not rep["abs_success"]:
        return "the delta replay succeeds, the absolute replay does not"
    return None


def _episodes(path: Path, actions: dict, reports: dict):
    """The converted demos as write_demos episodes (obs float32 there; states kept)."""
    import h5py

    with h5py.File(path, "r") as f:
        for name in actions:
            g = f["data"][name]
            obs = {k: g["obs"][k][()] for k in g["obs"]}
            final = ({k: g["next_obs"][k][-1] for k in g["next_obs"]} if "next_obs" in g else {})
            attrs = {k: v for k, v in g.attrs.items() if k != "num_samples"}
            attrs.update({f"convert_{k}": v for k, v in reports[name].items()})
            yield SimpleNamespace(
                name=name, actions=actions[name], states=g["states"][()], obs=obs,
                final_obs=final, attrs=attrs,
                rewards=g["rewards"][()] if "rewards" in g else np.zeros(len(actions[name])))


def convert(inp, out, workers: int | None = None, model: str = "file",
            progress: bool = True) -> dict:
    """Convert ``inp`` (delta actions) to ``out`` (absolute); returns {demo: report}.

    Raises UserError (one line) for a bad input or a conversion that is off.
    """
    import robosuite
    from tqdm import tqdm

    from hpga_fast.data.generate import env_args_for
    from hpga_fast.data.hdf5 import write_demos
    from hpga_fast.envs.pool import WorkerPool

    inp, out = Path(inp), Path(out)
    info = inspect_input(inp, model)
    task, names = info["task"], info["names"]
    workers = min(2, os.cpu_count() or 1, len(names)) if workers is None else int(workers)
    t0 = time.perf_counter()
    init = (str(inp), task, info["controller"], model)
    actions, reports = {}, {}
    pool = None
    bar = tqdm(total=len(names), desc=f"convert {task}", disable=not progress)
    try:
        if workers > 1:
            pool = WorkerPool(workers, _pool_init, (*init, True), "conversion")
            it = pool.imap_unordered(convert_demo, names)
        else:
            _init_worker(*init)
            it = map(convert_demo, names)
        for name, act, rep in it:
            reports[name] = rep
            if act is not None:
                actions[name] = act
            bar.update(1)
    finally:
        if pool is not None:
            pool.terminate()
        _W.clear()
        bar.close()
    for name in names:
        rep = reports[name]
        if "error" not in rep:
            log.info("%s: %d steps, step err %.2f/%.2f mm %.4f/%.4f rad (max/mean), replay err "
                     "%.1f/%.1f mm %.3f/%.3f rad, success delta %s abs %s, %.1f s", name,
                     rep["steps"], rep["step_pos_err_max"] * 1e3, rep["step_pos_err_mean"] * 1e3,
                     rep["step_rot_err_max"], rep["step_rot_err_mean"],
                     rep["replay_pos_err_max"] * 1e3, rep["replay_pos_err_mean"] * 1e3,
                     rep["replay_rot_err_max"], rep["replay_rot_err_mean"],
                     rep["delta_success"], rep["abs_success"], rep["wall_s"])
    off = [(n, off_reason(reports[n])) for n in names if off_reason(reports[n])]
    if off:
        more = f" (and {len(off) - 1} more demos)" if len(off) > 1 else ""
        raise UserError(f"input {str(inp)!r}, demo {off[0][0]!r}: conversion is off: "
                        f"{off[0][1]}{more}; nothing written")
    env_args = env_args_for(task, 0)
    src = info["env_args"]
    env_args.update(source_env_name=src["env_name"],
                    source_env_version=str(src.get("env_version", "unknown")))
    attrs = {"action_convention": "absolute", "controller_type": "OSC_POSE",
             "demo_source": "converted", "converted_from": str(inp), "convert_model": model,
             "demo_style": "published"}
    masks = info["masks"] or None
    write_demos(out, task, list(_episodes(inp, actions, reports)), env_args, attrs=attrs,
                masks=masks)
    log.info("%s: %d demos converted in %.1f s (robosuite %s) -> %s", task, len(names),
             time.perf_counter() - t0, robosuite.__version__, out)
    return reports


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    exit_on_sigterm()
    return run_cli(lambda: _main(argv), log)


def _main(argv) -> int:
    from hpga_fast.flags import parse_in_out

    argv = sys.argv[1:] if argv is None else argv
    got = parse_in_out(argv, ConvertArgs, "python -m hpga_fast.data.convert", __doc__)
    if got is None:
        return 0
    args, inp, out = got
    if args.model not in MODELS:
        raise UserError(f"invalid value {args.model!r} for --model: expected one of {MODELS}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"invalid value {args.workers!r} for --workers: expected >= 1")
    if args.report is not None:
        check_writable_file(args.report, "--report")
    reports = convert(inp, out, args.workers, args.model, progress=not args.no_progress)
    if args.report is not None:
        from hpga_fast.atomic import atomic_path

        with atomic_path(Path(args.report)) as tmp:
            Path(tmp).write_text(json.dumps(reports, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
