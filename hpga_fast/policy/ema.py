"""Exponential moving average of model weights with a warm-up decay.

Decay at optimisation step n (after ``update_after_step``):
``decay = 1 − (1 + n / inv_gamma) ^ (−power)``, clamped to ``[min_value, max_value]``.
With power 0.75 the average follows the model closely early in training and reaches
``max_value`` = 0.9999 after ~2e5 steps (the setting Chi et al. use for Diffusion Policy).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["EMA"]


class EMA:
    """Keeps an averaged copy of ``model``.

    Parameters
    ----------
    model : nn.Module
        The trained model; a deep copy becomes the averaged model (``self.model``).
    power, max_value, min_value, inv_gamma, update_after_step : float/int
    """

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        max_value: float = 0.9999,
        min_value: float = 0.0,
        inv_gamma: float = 1.0,
        update_after_step: int = 0,
    ) -> None:
        self.model = copy.deepcopy(model).eval()
        self.model.requires_grad_(False)
        self.power = power
        self.max_value = max_value
        self.min_value = min_value
        self.inv_gamma = inv_gamma
        self.update_after_step = update_after_step
        self.optimization_step = 0
        self.decay = 0.0

    def get_decay(self, step: int) -> float:
        """Decay used for the update at optimisation step ``step`` (0-based)."""
        n = max(0, step - self.update_after_step - 1)
        if n <= 0:
            return 0.0
        value = 1.0 - (1.0 + n / self.inv_gamma) ** (-self.power)
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """Fold the current weights of ``model`` into the average.

        Multi-tensor (``torch._foreach_*``) updates: one launch per group of tensors instead of
        one per parameter (hundreds per step for hPGA-DP, which dominated a CUDA-graph step's
        host time).
        """
        self.decay = self.get_decay(self.optimization_step)
        d = self.decay
        ema_params = dict(self.model.named_parameters())
        lerp_dst, lerp_src, copy_dst, copy_src = [], [], [], []
        for name, p in model.named_parameters():
            e = ema_params[name]
            if d == 0.0 or not p.requires_grad or not p.is_floating_point():
                copy_dst.append(e)
                copy_src.append(p.detach())
            else:
                lerp_dst.append(e)
                lerp_src.append(p.detach().to(e.dtype))
        # Buffers (normalizer statistics) are copied, not averaged.
        ema_bufs = dict(self.model.named_buffers())
        for name, b in model.named_buffers():
            copy_dst.append(ema_bufs[name])
            copy_src.append(b)
        if lerp_dst:
            torch._foreach_lerp_(lerp_dst, lerp_src, 1.0 - d)
        if copy_dst:
            torch._foreach_copy_(copy_dst, copy_src)
        self.optimization_step += 1

    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimization_step": self.optimization_step,
            "decay": self.decay,
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimization_step = int(state["optimization_step"])
        self.decay = float(state["decay"])
