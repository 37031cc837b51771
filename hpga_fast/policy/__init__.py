"""Diffusion policies: denoisers, encoders/decoders, noise schedule, EMA, normalizer, tokens.

Main entry: :class:`DiffusionPolicy` (``compute_loss(batch)``, ``predict_action(obs)``) for the
networks ``unet, transformer, pgatr, hpga_u, hpga_t, mlp_u, mlp_t, trans_u, trans_t``.
"""

from hpga_fast.policy.export import load_weights
from hpga_fast.policy.policy import DiffusionPolicy, count_parameters, eta_mask, load_policy
from hpga_fast.policy.schedule import NoiseSchedule

__all__ = [
    "DiffusionPolicy",
    "NoiseSchedule",
    "count_parameters",
    "eta_mask",
    "load_policy",
    "load_weights",
]
