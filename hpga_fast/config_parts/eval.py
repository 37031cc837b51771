"""The ``eval`` section of :class:`hpga_fast.config.Config`."""

from __future__ import annotations

from dataclasses import dataclass

from hpga_fast.config_parts.common import _check


@dataclass
class EvalConfig:
    """Rollout evaluation (during training and ``python -m hpga_fast.eval``)."""

    rollouts: int = 20  # episodes to roll out
    workers: int = 2  # rollout processes
    # episodes a worker runs side by side, with one batched policy call for all of them (the
    # denoising loop dominates CPU rollouts; a batch of 8 costs ~3x one episode's call)
    batch: int = 8
    seed0: int = 0  # rollout seeds: envs.rollout.EVAL_SEED_OFFSET + seed0 + i (disjoint from demos)
    max_steps: int | None = None  # None: the task's max_steps
    after_training: bool = True  # one evaluation when training ends (skipped without robosuite)
    # film the first N rollouts of each evaluation: MP4s in the run folder, GIFs in TensorBoard
    video: int = 0

    def validate(self, p: str) -> None:
        _check(self.rollouts >= 1, f"{p}.rollouts", self.rollouts, ">= 1")
        _check(self.video >= 0, f"{p}.video", self.video, ">= 0")
        _check(self.workers >= 1, f"{p}.workers", self.workers, ">= 1")
        _check(self.batch >= 1, f"{p}.batch", self.batch, ">= 1")
        _check(self.seed0 >= 0, f"{p}.seed0", self.seed0, ">= 0")
        _check(
            self.max_steps is None or self.max_steps >= 1, f"{p}.max_steps", self.max_steps, ">= 1"
        )
