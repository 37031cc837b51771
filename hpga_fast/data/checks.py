"""Does a demo file fit the run? Checked from its attributes and first demo, before reading it.

:func:`check_demo_file` compares a robomimic-layout hdf5 file (:mod:`hpga_fast.data.hdf5`)
with the task a run trains: the task the file was recorded on, the observation keys that task
needs, the width of robomimic's flat ``obs/object`` vector, and the action convention. Each
mismatch is one ``ValueError`` naming the file's side and the run's.

Action convention: ``data.attrs["action_convention"]`` is ``"absolute"`` (OSC_POSE targets,
what the policies train on and :mod:`hpga_fast.envs` executes) or ``"delta"`` (robosuite's
default controller input: offsets from the current pose). Without the attribute (robomimic's
and MimicGen's published files) the recorded controller config decides (delta: refused, with
the ``hpga_fast.data.convert`` command); files with neither are read as absolute, with a
warning.
"""

from __future__ import annotations

import logging
from pathlib import Path

__all__ = ["ACTION_CONVENTIONS", "POLICY_ACTION_CONVENTION", "check_demo_file"]

log = logging.getLogger(__name__)

ACTION_CONVENTIONS = ("absolute", "delta")
POLICY_ACTION_CONVENTION = "absolute"


def _attr_str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def check_demo_file(path: str | Path, task: str) -> dict:
    """Check that the demo file ``path`` can train a policy for ``task``.

    Parameters
    ----------
    path : hdf5 file in the robomimic layout.
    task : the run's registry task name.

    Returns
    -------
    dict with ``task`` (the file's), ``action_convention`` (None when the file does not say)
    and ``object_width`` (columns of ``obs/object`` in the first demo, None without it).

    Raises
    ------
    ValueError
        One line naming the file, and both sides of the first mismatch found.
    """
    from hpga_fast.data.hdf5 import (
        ROBOT_OBS_KEYS,
        _demo_sort_key,
        _infer_task,
        _open,
        _parse_env_args,
    )
    from hpga_fast.envs.registry import ROBOMIMIC_OBJECT_LAYOUT, get_task

    spec = get_task(task)
    with _open(path) as f:
        env_args = _parse_env_args(path, f)
        try:
            file_task = _infer_task(path, env_args, None)
        except ValueError:
            file_task = None  # env_name shared by several tasks: the keys below decide
        if file_task is not None and file_task != spec.name:
            raise ValueError(
                f"data file {str(path)!r} holds {file_task!r} demos (data.attrs['env_args']), "
                f"but the run's task is {spec.name!r}; pass --task={file_task} or a "
                f"{spec.name} file as --data.path"
            )
        data = f["data"]
        conv = data.attrs.get("action_convention")
        conv = None if conv is None else _attr_str(conv)
        if conv is not None and conv not in ACTION_CONVENTIONS:
            raise ValueError(
                f"data file {str(path)!r}: data.attrs['action_convention'] is {conv!r}, "
                f"expected one of {list(ACTION_CONVENTIONS)}"
            )
        if conv is None:  # robomimic's / MimicGen's files: their controller config says it
            from hpga_fast.data.published import file_controller

            try:
                conv = "delta" if file_controller(env_args)["delta"] else None
            except ValueError:  # no controller config recorded
                pass
        if conv is not None and conv != POLICY_ACTION_CONVENTION:
            raise ValueError(
                f"data file {str(path)!r} holds {conv!r} actions "
                f"(data.attrs['action_convention']), but the policies train on "
                f"{POLICY_ACTION_CONVENTION!r} OSC_POSE targets; convert it with "
                f"python -m hpga_fast.data.convert {path} OUT.hdf5"
            )
        if conv is None:
            log.warning(
                "data file %s does not record its action convention "
                "(no data.attrs['action_convention']): reading its actions as %s OSC_POSE "
                "targets, the project's default",
                path,
                POLICY_ACTION_CONVENTION,
            )
        names = sorted((k for k in data if k.startswith("demo")), key=_demo_sort_key)
        if not names or "obs" not in data[names[0]]:
            return {"task": file_task, "action_convention": conv, "object_width": None}
        first = names[0]
        obs = data[first]["obs"]
        have = sorted(obs)
        layout = ROBOMIMIC_OBJECT_LAYOUT.get(spec.name)
        width = int(obs["object"].shape[-1]) if "object" in obs else None
        if width is not None and layout is not None:
            need = sum(n for _, n in layout)
            if width != need:
                raise ValueError(
                    f"data file {str(path)!r}, demo {first!r}: obs/object has {width} columns, "
                    f"but task {spec.name!r} has a {need}-column object vector "
                    f"({', '.join(k for k, _ in layout)})"
                )
        needed = list(ROBOT_OBS_KEYS) + list(spec.extra_scalars)
        missing = [k for k in needed if k not in obs]
        for o in spec.objects:
            for s in ("pos", "quat"):
                if (
                    f"obj_{o}_{s}" not in obs
                    and f"{o}_{s}" not in obs
                    and not (layout is not None and width is not None)
                ):
                    missing.append(f"obj_{o}_{s}")
        if missing:
            raise ValueError(
                f"data file {str(path)!r}, demo {first!r}: lacks observation key(s) "
                f"{', '.join('obs/' + k for k in missing)} that task {spec.name!r} needs "
                f"(the file has {', '.join(have)})"
            )
    return {"task": file_task, "action_convention": conv, "object_width": width}
