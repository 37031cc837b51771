"""Copy a demo file keeping only what the trainer reads, so that it travels to a GPU host.

A GPU call carries at most 64 MiB; a 200-demo Stack file is ~25 MB, most of it simulator states
and joint / object-state vectors the policies never see. The copy keeps every attribute, the
actions, rewards, dones, the ``mask/`` filter keys and the observation keys the trainer reads
(``hpga_fast.data.hdf5``: end-effector pose, gripper, object poses); ``train`` on the copy loads
the same tensors as on the original (``tests/test_scripts.py`` checks it).

    python scripts/trim_demos.py data/stack.hdf5 data/stack-min.hdf5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import h5py

from hpga_fast.atomic import atomic_path

# per-demo datasets the trainer never reads (robomimic keeps them for replay and other learners)
DROP = {"states"}
DROP_OBS = ("object", "robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin",
            "robot0_joint_vel", "robot0_eef_quat_site")  # fmt: skip


def _copy(src: h5py.Group, dst: h5py.Group, in_obs: bool) -> None:
    for k, v in src.attrs.items():
        dst.attrs[k] = v
    for name, item in src.items():
        if name in DROP or (in_obs and name in DROP_OBS):
            continue
        if isinstance(item, h5py.Dataset):
            d = dst.create_dataset(name, data=item[()])
            for k, v in item.attrs.items():
                d.attrs[k] = v
        else:
            _copy(item, dst.create_group(name), name in ("obs", "next_obs"))


def trim(src: Path, dst: Path) -> None:
    with h5py.File(src, "r") as f, atomic_path(dst) as tmp, h5py.File(tmp, "w") as g:
        _copy(f, g, False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    if not a.src.is_file():
        ap.error(f"no such file: {str(a.src)!r}")
    if a.dst.exists() and not a.overwrite:
        ap.error(f"{str(a.dst)!r} exists; pass --overwrite to replace it")
    trim(a.src, a.dst)
    sys.stdout.write(f"{a.dst}: {a.dst.stat().st_size / 2**20:.1f} MiB "
                     f"(from {a.src.stat().st_size / 2**20:.1f} MiB)\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
