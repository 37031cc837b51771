"""Copy a demo file keeping only what training reads, so that it travels to an offline GPU host.

``python -m hpga_fast.data.trim IN OUT [--overwrite]``

A GPU call here carries at most 64 MiB, the simulator bundle (≈ 41 MB) included, and a recipe
file is mostly simulator states: the 200 teleop-style Lift demos of the main job take 7.6 MiB,
their copy 1.9 MiB. The copy keeps every attribute, the ``mask/`` filter keys, and per demo
``actions``, ``rewards``, ``dones`` and the observation keys
:func:`hpga_fast.data.hdf5.read_demos` reads
(end-effector pose, gripper, object poses or robomimic's ``object`` vector, the task's scalar
keys), each compressed as the generator writes them. It drops ``states``, ``next_obs``,
``final_obs`` and the stored but unused joint and gripper-velocity keys.

Training on the copy loads the same tensors as on the original (``tests/test_data.py``). The
copy cannot be replayed or converted (no states); keep the original for that.

Checks before any work (one line, exit code 2): IN is a readable demo file, OUT can be written,
is not IN, and does not exist unless ``--overwrite``. The copy is written to a temporary name
beside OUT and moved into place.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

from hpga_fast.cli import UserError, run_cli

__all__ = ["TrimArgs", "trim", "main"]

log = logging.getLogger(__name__)

DEMO_KEYS = ("actions", "rewards", "dones")
# stored by the generator for robomimic's other learners, never read by ours
UNUSED_OBS = ("robot0_joint_pos", "robot0_joint_vel", "robot0_gripper_qvel",
              "robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_eef_quat_site")  # fmt: skip


@dataclass
class TrimArgs:
    """The flags of ``python -m hpga_fast.data.trim IN OUT``."""

    overwrite: bool = False  # replace an existing OUT


def _copy_attrs(src, dst) -> None:
    for k, v in src.attrs.items():
        dst.attrs[k] = v


def _copy_dataset(src, group, name: str) -> None:
    from hpga_fast.data.hdf5 import put_dataset

    d = put_dataset(group, name, src[()])
    _copy_attrs(src, d)


def trim(src: str | Path, dst: str | Path) -> dict:
    """Write the trimmed copy of ``src`` to ``dst`` (atomically); returns both sizes in bytes
    and the number of demos."""
    import h5py

    from hpga_fast.atomic import atomic_path
    from hpga_fast.data.hdf5 import LIBVER

    src, dst = Path(src), Path(dst)
    n = 0
    with h5py.File(src, "r") as f, atomic_path(dst) as tmp, h5py.File(tmp, "w", libver=LIBVER) as g:
        _copy_attrs(f, g)
        if "mask" in f:
            f.copy(f["mask"], g, name="mask")
        data = g.create_group("data")
        _copy_attrs(f["data"], data)
        for name, demo in f["data"].items():
            if not isinstance(demo, h5py.Group):
                continue
            out = data.create_group(name)
            _copy_attrs(demo, out)
            for k in DEMO_KEYS:
                if k in demo:
                    _copy_dataset(demo[k], out, k)
            if "obs" in demo:
                og = out.create_group("obs")
                for k, v in demo["obs"].items():
                    if k not in UNUSED_OBS:
                        _copy_dataset(v, og, k)
            n += 1
    return {"demos": n, "in_bytes": src.stat().st_size, "out_bytes": dst.stat().st_size}


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run_cli(lambda: _main(argv), log)


def _main(argv) -> int:
    from hpga_fast.flags import parse_in_out

    argv = sys.argv[1:] if argv is None else argv
    got = parse_in_out(argv, TrimArgs, "python -m hpga_fast.data.trim", __doc__)
    if got is None:
        return 0
    _, inp, out = got
    if not inp.is_file():
        raise UserError(f"IN {str(inp)!r} is not a file")
    try:
        import h5py

        with h5py.File(inp, "r") as f:
            if "data" not in f:
                raise UserError(f"IN {str(inp)!r} has no 'data' group: not a robomimic demo file")
    except OSError as e:
        raise UserError(f"IN {str(inp)!r} is not a readable hdf5 file ({e})") from None
    res = trim(inp, out)
    log.info("%s: %d demos, %.1f MiB (from %.1f MiB)", out, res["demos"],
             res["out_bytes"] / 2**20, res["in_bytes"] / 2**20)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
