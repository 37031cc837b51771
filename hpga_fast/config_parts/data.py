"""The ``data`` section of :class:`hpga_fast.config.Config`."""

from __future__ import annotations

from dataclasses import dataclass

from hpga_fast.config_parts.common import CONDITIONS, _check


@dataclass
class DataConfig:
    """Dataset location and horizons (H_o / H_a / H_p = 2 / 8 / 16 after Chi et al.)."""

    path: str | None = None  # None: data/{task}.hdf5
    episodes: int | None = None  # demos to generate when missing; None: the task's default
    # Generate missing demos? None: only at the task's default path data/{task}.hdf5 (a
    # mistyped --data.path is an error, not a 30-minute generation at the typo); true: at any
    # missing path; false: never.
    generate: bool | None = None
    generate_workers: int = 2  # processes generating missing demos
    obs_horizon: int = 2  # H_o: observation steps the policy sees
    pred_horizon: int = 16  # H_p: action steps predicted per call
    action_horizon: int = 8  # H_a: predicted steps executed before replanning
    # Demo split to train on ("train" = the file's train mask); None: every demo. Success is
    # measured by rollouts, so by default no demos are held out.
    split: str | None = None
    # Held-out demos of the same task (e.g. made with another generator seed) for the validation
    # ε-loss logged every epoch (train.val_samples windows, fixed noise and timesteps); None: no
    # validation loss. Never generated: a missing file is an error before training starts.
    val_path: str | None = None
    synthetic: bool = False  # random in-memory demos (smoke tests, profiling without robosuite)
    synthetic_episodes: int = 8  # episodes of synthetic data
    # Object poses the policy sees, in the training demos and in the rollouts: "state" (exact)
    # or "6d" (as a pose estimator would give them: hpga_fast.envs.noise, the paper's 6D
    # condition; docs/experiments.md). Synthetic data ignores it.
    condition: str = "state"

    @staticmethod
    def upgrade_legacy(data: dict) -> dict:
        """Configs saved before 2026-12-18 have ``generate_if_missing`` (default true, which
        every saved config holds, so true carries no choice and maps to the default; false
        maps to ``generate: false``)."""
        if "generate_if_missing" not in data:
            return data
        data = dict(data)
        old = data.pop("generate_if_missing")
        if old is False and "generate" not in data:
            data["generate"] = False
        return data

    def validate(self, p: str) -> None:
        _check(
            self.condition in CONDITIONS, f"{p}.condition", self.condition, f"one of {CONDITIONS}"
        )
        _check(self.obs_horizon >= 1, f"{p}.obs_horizon", self.obs_horizon, ">= 1")
        _check(
            self.pred_horizon >= self.obs_horizon - 1 + self.action_horizon,
            f"{p}.pred_horizon",
            self.pred_horizon,
            ">= obs_horizon - 1 + action_horizon",
        )
        _check(self.action_horizon >= 1, f"{p}.action_horizon", self.action_horizon, ">= 1")
        _check(self.episodes is None or self.episodes >= 1, f"{p}.episodes", self.episodes, ">= 1")
        _check(self.generate_workers >= 1, f"{p}.generate_workers", self.generate_workers, ">= 1")
        _check(
            self.synthetic_episodes >= 1,
            f"{p}.synthetic_episodes",
            self.synthetic_episodes,
            ">= 1",
        )
