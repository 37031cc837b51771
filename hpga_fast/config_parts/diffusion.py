"""The ``diffusion`` section of :class:`hpga_fast.config.Config`."""

from __future__ import annotations

from dataclasses import dataclass, fields

from hpga_fast.config_parts.common import _check


@dataclass
class DiffusionConfig:
    """DDPM (K_max = 100, squaredcos_cap_v2, ε prediction, clip_sample) and the η decoder mask."""

    num_train_steps: int = 100  # K_max: diffusion steps in training
    beta_schedule: str = "squaredcos_cap_v2"  # noise schedule: squaredcos_cap_v2 or linear
    clip_sample: bool = True  # clamp the predicted x_0 to the clip range when sampling
    clip_sample_range: float = 1.0  # the clamp bound
    # CPU default: strided DDPM with 20 steps (measured ~2x lower action error than DDIM-10 on
    # Lift after a few epochs); paper presets use DDPM with all 100 steps.
    sampler: str = "ddpm"
    num_inference_steps: int = 20  # denoising steps when sampling
    # Timesteps of a chain shorter than K_max: "leading" (t = i·⌊K_max/n⌋, Chi et al.'s default)
    # or "trailing" (starts at K_max − 1; see NoiseSchedule.inference_timesteps).
    timestep_spacing: str = "leading"
    eta: float = 0.25  # η: decoder MSE only on the last η fraction of the denoising steps
    # Which end of the chain "k ≥ K_thresh" refers to. "denoised" (default): k counts reverse
    # (inference) steps, k = K_max − 1 − t, so the mask keeps the ⌊η·K_max⌋ least-noisy
    # timesteps t ≤ ⌊η·K_max⌋ − 1 — the paper's stated intent ("well-denoised action latents").
    # "timestep": k is the forward-noise index t itself (the formula read literally).
    eta_mask: str = "denoised"
    detach_decoder_input: bool = False  # no decoder-loss gradient into the denoiser
    # Multivector networks: diffuse only the components that vary between actions (point
    # e021/e013/e032, rotor scalar + bivectors, gripper scalar: 8 of the 48), keeping the constant
    # ones (zeros, e123 = 1) pinned; the ε-MSE averages over the diffused components. False:
    # noise on all 48 (the DESIGN.md reading).
    active_blades_only: bool = True
    # hPGA-U/T with active_blades_only: the channels the denoiser reads and predicts per step.
    # "diffused": only the 8 diffused components, as the flat baselines' 8-D action (the pinned
    # 40 are constants: as extra input channels they only shrank the default init of the weights
    # on the 8 that carry data, ≈ 2.4x in the U-Net's first convolution). "all": all 16·K_a.
    denoiser_channels: str = "diffused"
    # Clamp ẑ_a,0 to the clip range before decoding in training, as the sampler's final x_0 is
    # clamped at inference; without it the unmasked ablations see ẑ_a,0 blown up by 1/√ᾱ_k.
    clip_decoder_input: bool = True
    # Run the decoder only on the batch rows inside the η mask (same loss and gradients, ~1/η
    # cheaper decoder). Off gives fixed shapes (CUDA graphs / torch.compile without recompiles).
    decode_masked_only: bool = True
    # With decode_masked_only=false (fixed shapes), decode only ⌈B·p + σ·√(B·p(1−p))⌉ rows, the
    # masked ones first (p = the mask's share of timesteps; the masked count is Binomial(B, p)):
    # the same loss whenever the mask has no more rows than that, which at σ = 6 fails for about
    # 3 batches in 10⁹ (B = 256, η = 0.25: 106 of 256 rows). Masked rows left out are counted as
    # the loss term dec_overflow and warned about. null: decode every row with a 0/1 weight.
    decode_cap_sigma: float | None = 6.0
    # hPGA-U/T: diffuse the action latent scaled per component (token slot × blade) to [−1, 1]
    # (policy.normalizer.LatentScaler), as Chi et al. scale every action dimension; the encoder
    # and decoder keep geometric units. False: diffuse the embedded actions as they are.
    latent_norm: bool = True
    # Components the decoder MSE averages over: "diffused", the same ones as the ε-MSE (the
    # paper's two terms with equal weights); "all", every value of the (H_p, K_a, 16) grid,
    # constant blades included (which weighs the decoder term ~1/6 of the ε term).
    decoder_loss_over: str = "diffused"

    @staticmethod
    def upgrade_legacy(data: dict) -> dict:
        """A section saved before 2026-12-24 (every other key, no ``denoiser_channels``) comes
        from a run whose denoiser saw all 16·K_a channels: it keeps them, so its weights load."""
        old = {f.name for f in fields(DiffusionConfig)} - {"denoiser_channels"}
        if "denoiser_channels" in data or not old <= set(data):
            return data
        return dict(data, denoiser_channels="all")

    def validate(self, p: str) -> None:
        _check(
            self.denoiser_channels in ("diffused", "all"),
            f"{p}.denoiser_channels",
            self.denoiser_channels,
            "'diffused' or 'all'",
        )
        _check(self.num_train_steps >= 2, f"{p}.num_train_steps", self.num_train_steps, ">= 2")
        _check(
            self.beta_schedule in ("squaredcos_cap_v2", "linear"),
            f"{p}.beta_schedule",
            self.beta_schedule,
            "'squaredcos_cap_v2' or 'linear'",
        )
        _check(self.sampler in ("ddpm", "ddim"), f"{p}.sampler", self.sampler, "'ddpm' or 'ddim'")
        _check(
            1 <= self.num_inference_steps <= self.num_train_steps,
            f"{p}.num_inference_steps",
            self.num_inference_steps,
            f"in [1, num_train_steps={self.num_train_steps}]",
        )
        _check(
            self.timestep_spacing in ("leading", "trailing"),
            f"{p}.timestep_spacing",
            self.timestep_spacing,
            "'leading' or 'trailing'",
        )
        _check(0.0 <= self.eta <= 1.0, f"{p}.eta", self.eta, "in [0, 1]")
        _check(
            self.decode_cap_sigma is None or 0.0 <= self.decode_cap_sigma < float("inf"),
            f"{p}.decode_cap_sigma",
            self.decode_cap_sigma,
            "a finite float >= 0 or null",
        )
        _check(
            self.eta_mask in ("denoised", "timestep"),
            f"{p}.eta_mask",
            self.eta_mask,
            "'denoised' or 'timestep'",
        )
        _check(self.clip_sample_range > 0, f"{p}.clip_sample_range", self.clip_sample_range, "> 0")
        _check(
            self.decoder_loss_over in ("diffused", "all"),
            f"{p}.decoder_loss_over",
            self.decoder_loss_over,
            "'diffused' or 'all'",
        )
