"""The training set as stacked tensors: demos read from hdf5 (generated first where allowed),
or synthetic samples for tests and robosuite-free runs."""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hpga_fast.cli import UserError, run_child
from hpga_fast.config import Config
from hpga_fast.policy.normalizer import ACTION_KEYS, OBS_KEYS
from hpga_fast.policy.tokens import TokenLayout

__all__ = [
    "DATA_KEYS",
    "load_training_tensors",
    "load_validation_tensors",
    "robosuite_available",
    "synthetic_tensors",
]

log = logging.getLogger("hpga_fast.train")
DATA_KEYS = OBS_KEYS + ACTION_KEYS


def robosuite_available() -> bool:
    return importlib.util.find_spec("robosuite") is not None


def synthetic_tensors(
    layout: TokenLayout, n: int, obs_horizon: int, pred_horizon: int, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Random but smooth samples in the SequenceDataset format (tests, robosuite-free runs).

    Returns dict of float32 tensors with leading dim ``n``: observation keys ``(n, H_o, ...)``
    and action keys ``(n, H_p, ...)``. Actions continue the end-effector position, so there is a
    learnable relation between observation and action.
    """
    g = torch.Generator().manual_seed(seed)
    T = obs_horizon + pred_horizon
    start = torch.rand(n, 1, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.0, 0.8])
    vel = (torch.rand(n, 1, 3, generator=g) - 0.5) * 0.02
    traj = start + vel * torch.arange(T).view(1, T, 1)
    q = torch.nn.functional.normalize(
        torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.1 * torch.randn(n, 1, 4, generator=g), dim=-1
    ).expand(n, T, 4)
    grip = torch.sign(vel[..., :1]).expand(n, T, 1)
    obj = start[:, :, None, :] + 0.05 * torch.randn(n, 1, layout.n_obj, 3, generator=g)
    oq = torch.nn.functional.normalize(torch.randn(n, 1, layout.n_obj, 4, generator=g), dim=-1)
    ho = obs_horizon
    return {
        "eef_pos": traj[:, :ho].contiguous(),
        "eef_quat": q[:, :ho].contiguous(),
        "gripper": torch.cat([grip, -grip], -1)[:, :ho].mul(0.04).contiguous(),
        "obj_pos": obj.expand(n, ho, layout.n_obj, 3).contiguous(),
        "obj_quat": oq.expand(n, ho, layout.n_obj, 4).contiguous(),
        "scalars": torch.rand(n, 1, layout.n_scalars, generator=g).expand(n, ho, -1).contiguous(),
        "action_pos": traj[:, ho - 1 : ho - 1 + pred_horizon].contiguous(),
        "action_quat": q[:, :pred_horizon].contiguous(),
        "action_grip": grip[:, :pred_horizon].contiguous(),
    }


def _generate_demos(cfg: Config, path: Path) -> None:
    """Run the demo generator (``python -m hpga_fast.data.generate``) as a child process.

    It writes to a temp name and renames when done, so an interrupted generation leaves no file
    at ``path``; Ctrl-C or SIGTERM to this process terminates the generator, which terminates
    its workers.
    """
    from hpga_fast.data.generate import default_recipe

    if not robosuite_available():
        raise UserError(
            f"dataset {str(path)!r} not found, and generating it needs robosuite (pip install "
            "-e '.[sim]'); or train on --data.synthetic=true"
        )
    # the generator's own default (count, style, source); only the count is passed on
    episodes = cfg.data.episodes or default_recipe(cfg.task).episodes
    cmd = [
        sys.executable,
        "-m",
        "hpga_fast.data.generate",
        f"--task={cfg.task}",
        f"--episodes={episodes}",
        f"--seed={cfg.seed}",
        f"--out={path}",
        f"--workers={cfg.data.generate_workers}",
    ]
    log.info("demos not found at %s: generating %d with %s", path, episodes, " ".join(cmd[1:]))
    t0 = time.perf_counter()
    rc = run_child(cmd)
    if rc == 2:  # the generator refused its arguments (logged above)
        raise UserError(f"demo generation for {str(path)!r} refused its arguments (see above)")
    if rc != 0:
        raise RuntimeError(f"demo generation for {str(path)!r} failed with exit code {rc}")
    log.info("generated demos in %.1f s", time.perf_counter() - t0)


def _data_path(cfg: Config) -> Path:
    """The demo file to train on, generated first where that is allowed (``data.generate``)."""
    path = cfg.resolved_data_path()
    if path.exists():
        return path
    gen = cfg.data.generate
    at_default = path == cfg.default_data_path()
    if gen or (gen is None and at_default):
        _generate_demos(cfg, path)
        return path
    if gen is False:
        raise UserError(f"dataset {str(path)!r} not found and data.generate is false")
    raise UserError(
        f"dataset {str(path)!r} (--data.path) not found; demos are generated only at the "
        f"task's default path {str(cfg.default_data_path())!r} or with --data.generate=true"
    )


def load_training_tensors(cfg: Config) -> tuple[dict[str, torch.Tensor], TokenLayout]:
    """The whole training set as stacked CPU tensors, plus the task's token layout.

    Real data: read the hdf5 (generated first if missing and allowed: only at the task's default
    path unless ``data.generate=true``), check it against the task, build the SequenceDataset
    and stack every sample once — 200 demos × ~150 steps fit in memory many times over, and
    indexing preloaded device tensors is much faster than a multi-worker DataLoader.
    """
    if cfg.data.synthetic:
        from hpga_fast.envs import TASKS

        spec = TASKS[cfg.task]
        layout = TokenLayout(n_obj=len(spec.objects), n_scalars=len(spec.extra_scalars))
        n = cfg.data.synthetic_episodes * 100
        data = synthetic_tensors(
            layout, n, cfg.data.obs_horizon, cfg.data.pred_horizon, seed=cfg.seed
        )
        return data, layout
    path = _data_path(cfg)
    data, layout, n_demos, n = _demo_tensors(cfg, path, cfg.data.split)
    log.info("loaded %d demos from %s: %d training samples", n_demos, path, n)
    return data, layout


def load_validation_tensors(cfg: Config, layout: TokenLayout) -> dict[str, torch.Tensor] | None:
    """The held-out demos of ``data.val_path`` as stacked CPU tensors (None when unset).

    Every window of every demo (no split); the file must exist (it is never generated) and fit
    the training data's token layout.

    Raises
    ------
    UserError
        The file is missing, is not a demo file of the task, or has another token layout.
    """
    if cfg.data.val_path is None:
        return None
    if cfg.data.synthetic:
        raise UserError("data.val_path needs real demos; got data.synthetic=true")
    path = Path(cfg.data.val_path)
    if not path.is_file():
        raise UserError(f"validation demos {str(path)!r} (--data.val_path) not found")
    if path.resolve() == cfg.resolved_data_path().resolve():
        raise UserError(
            f"--data.val_path={str(path)!r} is the training file itself; validation needs "
            "held-out demos (e.g. generated with another --seed)"
        )
    data, val_layout, n_demos, n = _demo_tensors(cfg, path, None)
    if val_layout != layout:
        raise UserError(
            f"validation demos {str(path)!r} have token layout {val_layout}, the training "
            f"data {layout}"
        )
    log.info("validation: %d held-out demos from %s (%d windows)", n_demos, path, n)
    return data


def _demo_tensors(
    cfg: Config, path: Path, split: str | None
) -> tuple[dict[str, torch.Tensor], TokenLayout, int, int]:
    """(tensors, layout, demos, samples) of one demo file, checked against the task."""
    from hpga_fast.data.checks import check_demo_file
    from hpga_fast.data.dataset import SequenceDataset
    from hpga_fast.data.hdf5 import read_demos

    try:
        check_demo_file(path, cfg.task)  # task, keys, object vector, action convention
        demos = read_demos(path, task=cfg.task)
    except ValueError as e:  # each names the file (and demo and key)
        raise UserError(str(e)) from None
    if cfg.data.condition == "6d":
        demos = _estimated_pose_demos(demos)
    ds = SequenceDataset(
        demos,
        obs_horizon=cfg.data.obs_horizon,
        pred_horizon=cfg.data.pred_horizon,
        action_horizon=cfg.data.action_horizon,
        split=split,
    )
    data = _stack_dataset(ds)
    layout = TokenLayout(
        n_obj=int(data["obj_pos"].shape[2]),
        n_grip=int(data["gripper"].shape[-1]),
        n_scalars=int(data["scalars"].shape[-1]),
    )
    return data, layout, len(demos), len(ds)


def _estimated_pose_demos(demos: list) -> list:
    """The "6d" condition: each demo's object poses as the pose-noise model estimates them
    (demo ``i`` seeded ``DEMO_NOISE_SEED_OFFSET + i``: the same errors in every run)."""
    from hpga_fast.envs.noise import DEMO_NOISE_SEED_OFFSET, estimate_demo_poses

    out = [
        dataclasses.replace(d, obs=estimate_demo_poses(d.obs, DEMO_NOISE_SEED_OFFSET + i))
        for i, d in enumerate(demos)
    ]
    log.info("data.condition=6d: object poses of %d demos replaced by estimates", len(out))
    return out


def _stack_dataset(ds) -> dict[str, torch.Tensor]:
    """All samples of a SequenceDataset as stacked tensors ``(N, horizon, ...)``."""
    if hasattr(ds, "arrays") and hasattr(ds, "indices"):
        # Vectorised: gather every window from the concatenated arrays in one indexing op.
        idx = np.stack([ds.indices(i) for i in range(len(ds))])  # (N, H_p)
        ho = ds.obs_horizon
        out = {}
        for k in DATA_KEYS:
            rows = idx[:, :ho] if k in OBS_KEYS else idx
            out[k] = torch.from_numpy(np.ascontiguousarray(ds.arrays[k][rows], dtype=np.float32))
        return out
    items = [ds[i] for i in range(len(ds))]
    return {
        k: torch.stack([torch.as_tensor(it[k], dtype=torch.float32) for it in items])
        for k in DATA_KEYS
    }
