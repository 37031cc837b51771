"""Sequence dataset over demonstrations: observation windows and action chunks.

Windows follow Chi et al.'s SequenceSampler: a window of ``pred_horizon`` steps may start
``pad_before = obs_horizon - 1`` steps before an episode and end ``pad_after =
action_horizon - 1`` steps after it; out-of-episode steps repeat the episode's first/last sample.
Start indices per episode of length L: ``-pad_before .. L - pred_horizon + pad_after``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from hpga_fast.data.hdf5 import Demo
from hpga_fast.envs.geometry import action_to_pose

OBS_KEYS = ("eef_pos", "eef_quat", "gripper", "obj_pos", "obj_quat", "scalars")
ACTION_KEYS = ("action_pos", "action_quat", "action_grip")


class SequenceDataset(Dataset):
    """torch Dataset of (observation window, action chunk) samples.

    Parameters
    ----------
    demos : demonstrations (e.g. from :func:`hpga_fast.data.hdf5.read_demos`).
    obs_horizon, pred_horizon, action_horizon : H_o, H_p, H_a (pad sizes derive from them).
    split : keep demos whose ``splits`` contain this name ("train", "valid"); None keeps all.

    Each item is a dict of float32 tensors: ``eef_pos (H_o, 3)``, ``eef_quat (H_o, 4)``,
    ``gripper (H_o, 2)``, ``obj_pos (H_o, n, 3)``, ``obj_quat (H_o, n, 4)``,
    ``scalars (H_o, m)``, ``action_pos (H_p, 3)``, ``action_quat (H_p, 4)`` (canonical xyzw),
    ``action_grip (H_p, 1)``. Observation windows are the first H_o steps of the window.

    Attributes
    ----------
    arrays : dict of the concatenated float32 arrays over kept demos (keys as the items, time
        first) -- for normaliser statistics.
    episode_ends : (n_demos,) cumulative lengths into ``arrays``.
    """

    def __init__(self, demos: Sequence[Demo], obs_horizon: int = 2, pred_horizon: int = 16,
                 action_horizon: int = 8, split: str | None = "train"):
        if not (1 <= obs_horizon <= pred_horizon):
            raise ValueError(f"need 1 <= obs_horizon <= pred_horizon, got {obs_horizon}, "
                             f"{pred_horizon}")
        if not (1 <= action_horizon <= pred_horizon):
            raise ValueError(f"need 1 <= action_horizon <= pred_horizon, got {action_horizon}, "
                             f"{pred_horizon}")
        kept = [d for d in demos if split is None or split in d.splits]
        if not kept:
            raise ValueError(f"no demos in split {split!r} (of {len(demos)} demos)")
        self.obs_horizon = int(obs_horizon)
        self.pred_horizon = int(pred_horizon)
        self.action_horizon = int(action_horizon)
        self.split = split
        self.demo_names = [d.name for d in kept]
        cols: dict[str, list] = {k: [] for k in OBS_KEYS + ACTION_KEYS}
        for d in kept:
            for k in OBS_KEYS:
                cols[k].append(np.asarray(d.obs[k], dtype=np.float32))
            pos, quat, grip = action_to_pose(d.actions)
            cols["action_pos"].append(pos.astype(np.float32))
            cols["action_quat"].append(quat.astype(np.float32))
            cols["action_grip"].append(grip.astype(np.float32))
        self.arrays = {k: np.concatenate(v, axis=0) for k, v in cols.items()}
        lengths = np.array([len(d.actions) for d in kept])
        self.episode_ends = np.cumsum(lengths)
        pad_before = self.obs_horizon - 1
        pad_after = self.action_horizon - 1
        # One row per sample: (episode start in arrays, episode length, window start in episode)
        rows = []
        for start, L in zip(self.episode_ends - lengths, lengths):
            for s in range(-pad_before, L - self.pred_horizon + pad_after + 1):
                rows.append((start, L, s))
        self._index = np.asarray(rows, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self._index)

    def indices(self, i: int) -> np.ndarray:
        """Row indices into ``arrays`` of sample i's window, (pred_horizon,), edge-padded."""
        start, L, s = self._index[i]
        return start + np.clip(s + np.arange(self.pred_horizon), 0, L - 1)

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} samples")
        t = self.indices(i)
        to = t[: self.obs_horizon]
        out = {k: torch.from_numpy(self.arrays[k][to]) for k in OBS_KEYS}
        out.update({k: torch.from_numpy(self.arrays[k][t]) for k in ACTION_KEYS})
        return out
