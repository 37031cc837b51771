"""One diffusion policy class for every network of the paper's comparison.

Networks (``cfg.network``):

``unet`` / ``transformer``
    Chi et al.'s baselines on flat state vectors: per-dimension normalised observation vector
    (global condition for the U-Net, one condition token per step for the Transformer); the
    diffusion runs on the 8-D flat action (position, quaternion, gripper). Loss: ε-MSE.
``pgatr``
    P-GATr as the denoiser on the embedded action multivectors, the observation multivectors
    as extra tokens. Loss: ε-MSE.
``hpga_u`` / ``hpga_t``
    hPGA-DP (paper §IV): P-GATr state encoder ``z_o = E(x_o)``; the clean latent ``z_a,0`` is
    the embedded action ``x_a``, scaled per component to [−1, 1] for the diffusion process
    (``diffusion.latent_norm``); U-Net (over time, 16·K_a channels) or Transformer (H_p tokens)
    predicts ε from ``(z_a,k, z_o, k)``; the P-GATr decoder (starting as the identity) maps
    ``ẑ_a,0 = (z_a,k − √(1−ᾱ_k) ε̂)/√ᾱ_k``, back in geometric units, to ``x̂_a``. Loss: ε-MSE +
    decoder MSE masked to ``k ≥ K_thresh = K_max − ⌊η·K_max⌋``, both averaged over the
    diffused components.
``mlp_u`` / ``mlp_t`` / ``trans_u`` / ``trans_t``
    The same layout with MLP or Transformer encoder/decoder on the flat, per-dimension scaled
    state and action vectors (the paper's codecs "do not operate on multivectors and thus do not
    require loss masking or η"): plain ε-MSE + decoder MSE at every step.

Batches are dicts of float tensors in the SequenceDataset format (un-normalised, env units):
``eef_pos (B, H_o, 3), eef_quat (B, H_o, 4), gripper (B, H_o, g), obj_pos (B, H_o, n, 3),
obj_quat (B, H_o, n, 4), scalars (B, H_o, m), action_pos (B, H_p, 3), action_quat (B, H_p, 4),
action_grip (B, H_p, 1)``.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from hpga_fast import ops
from hpga_fast.config import Config
from hpga_fast.policy import tokens as tk
from hpga_fast.policy.denoisers import ConditionalUnet1D, TransformerForDiffusion
from hpga_fast.policy.encoders import MLPCodec, PGATrCodec, PGATrDenoiser, TransformerCodec
from hpga_fast.policy.export import load_pretrained, save_pretrained
from hpga_fast.policy.normalizer import ACTION_KEYS, OBS_KEYS, LatentScaler, Normalizer
from hpga_fast.policy.schedule import NoiseSchedule

__all__ = ["DiffusionPolicy", "load_policy", "eta_mask", "count_parameters"]

log = logging.getLogger(__name__)

FLAT = ("unet", "transformer")
FLAT_CODEC = ("mlp_u", "mlp_t", "trans_u", "trans_t")  # codecs on flat vectors (ablations)
FLAT_SPACE = FLAT + FLAT_CODEC  # networks whose diffusion runs on the flat 8-D action
UNET_DENOISER = ("unet", "hpga_u", "mlp_u", "trans_u")
STAGED = ("hpga_u", "hpga_t")  # P-GATr codecs, decoder loss under the η mask


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (works on the meta device)."""
    return sum(p.numel() for p in module.parameters())


def eta_mask(t: torch.Tensor, num_train_steps: int, eta: float, mode: str = "denoised"):
    """Decoder-loss indicator ``1{k ≥ K_thresh}``, ``K_thresh = K_max − ⌊η·K_max⌋``.

    Parameters
    ----------
    t : LongTensor (B,)
        Forward-process timesteps in ``[0, K_max)`` (larger = noisier).
    mode : {"denoised", "timestep"}
        ``"denoised"``: ``k = K_max − 1 − t`` is the index of the reverse (inference) step, so
        the mask keeps the last ``⌊η·K_max⌋`` denoising steps, i.e. ``t < ⌊η·K_max⌋``.
        ``"timestep"``: ``k = t``.

    Returns
    -------
    BoolTensor (B,)
    """
    k_max = num_train_steps
    k_thresh = k_max - int(eta * k_max)  # floor for eta >= 0
    k = (k_max - 1 - t) if mode == "denoised" else t
    return k >= k_thresh


def fixed_decode_rows(batch: int, share: float, sigma: float | None) -> int:
    """Rows a fixed-shape decoder loss decodes: ``⌈B·p + σ·√(B·p(1−p))⌉``, clipped to [0, B].

    The number of batch rows inside the η mask is Binomial(B, p), p = ``share`` (the mask's share
    of the timesteps), so the bound leaves masked rows out with probability about the normal tail
    at σ (B = 256, p = 0.25, σ = 6: 106 rows, P ≈ 3·10⁻⁹). ``sigma=None`` or p = 1: every row.
    """
    if sigma is None or share >= 1.0:
        return batch
    share = max(share, 0.0)
    n = math.ceil(batch * share + sigma * math.sqrt(batch * share * (1.0 - share)))
    return max(0, min(batch, n))


def _masked_first(mask: torch.Tensor) -> torch.Tensor:
    """Row order (B,) with the masked rows first, each group in batch order.

    cumsum and scatter only: no sort, no host sync, so a CUDA graph can capture it.
    """
    m = mask.to(torch.int64)
    pos = torch.where(mask, m.cumsum(0) - 1, m.sum() + (1 - m).cumsum(0) - 1)
    rows = torch.arange(mask.shape[0], device=mask.device)
    return torch.empty_like(rows).scatter_(0, pos, rows)


class DiffusionPolicy(nn.Module):
    """Diffusion policy over action chunks; see the module docstring for the networks.

    Parameters
    ----------
    cfg : Config
    layout : TokenLayout
        Object / gripper / scalar counts of the task.
    """

    def __init__(self, cfg: Config, layout: tk.TokenLayout) -> None:
        super().__init__()
        self.cfg = cfg
        self.network = cfg.network
        self.layout = layout
        d, m = cfg.data, cfg.model
        self.h_o, self.h_p, self.h_a = d.obs_horizon, d.pred_horizon, d.action_horizon
        k_o, k_a = layout.k_obs, layout.k_act
        self.schedule = NoiseSchedule(
            cfg.diffusion.num_train_steps,
            cfg.diffusion.beta_schedule,
            cfg.diffusion.clip_sample,
            cfg.diffusion.clip_sample_range,
        )
        # share of the timesteps inside the η mask (sizes the fixed-shape decode, `decoder_rows`)
        k_all = torch.arange(self.schedule.num_train_steps, device="cpu")  # also under a meta ctx
        dc = cfg.diffusion
        self._mask_share = float(
            eta_mask(k_all, self.schedule.num_train_steps, dc.eta, dc.eta_mask).float().mean()
        )
        mode = m.flat_normalizer if self.network in FLAT_SPACE else "multivector"
        self.normalizer = Normalizer(mode, layout.feature_shapes())
        # the diffused latent's own per-component scale (hPGA-U/T); None: diffuse x_a as it is
        self.latent: LatentScaler | None = None
        if self.network in STAGED and cfg.diffusion.latent_norm:
            self.latent = LatentScaler((k_a, 16))

        if self.network in FLAT_SPACE:
            sample_dim, cond_step_dim = tk.ACTION_DIM, layout.flat_obs_dim
        else:
            sample_dim, cond_step_dim = 16 * k_a, 16 * k_o
        # the flattened (K_a·16) indices the denoiser reads and predicts; None: all of them
        dc = cfg.diffusion
        idx = None
        if self.network in STAGED and dc.active_blades_only and dc.denoiser_channels == "diffused":
            idx = tk.action_blade_mask().flatten().nonzero().squeeze(-1)
            sample_dim = int(idx.numel())
        self.register_buffer("_denoised_idx", idx, persistent=False)

        self.encoder: nn.Module | None = None
        self.decoder: nn.Module | None = None
        res = m.decoder_residual
        if self.network in STAGED:
            self.encoder = PGATrCodec(self.h_o, k_o, m.encoder)
            self.decoder = PGATrCodec(self.h_p, k_a, m.decoder, residual=res)
        elif self.network in ("mlp_u", "mlp_t"):
            c = m.codec
            self.encoder = MLPCodec(self.h_o, cond_step_dim, c.hidden_dim, c.num_layers)
            self.decoder = MLPCodec(self.h_p, sample_dim, c.hidden_dim, c.num_layers, residual=res)
        elif self.network in ("trans_u", "trans_t"):
            c = m.codec
            self.encoder = TransformerCodec(
                self.h_o, cond_step_dim, c.hidden_dim, c.num_layers, c.num_heads
            )
            self.decoder = TransformerCodec(
                self.h_p, sample_dim, c.hidden_dim, c.num_layers, c.num_heads, residual=res
            )
        if self.decoder is not None and res and m.decoder_identity_init:
            self.decoder.zero_output()

        if self.network == "pgatr":
            self.denoiser: nn.Module = PGATrDenoiser(self.h_p, k_a, self.h_o, k_o, m.pgatr_denoiser)
        elif self.network in UNET_DENOISER:
            u = m.unet
            self.denoiser = ConditionalUnet1D(
                sample_dim,
                self.h_o * cond_step_dim,
                u.down_dims,
                u.kernel_size,
                u.n_groups,
                u.step_embed_dim,
                u.cond_predict_scale,
            )
        else:
            t = m.transformer
            self.denoiser = TransformerForDiffusion(
                sample_dim,
                cond_step_dim,
                self.h_p,
                self.h_o,
                t.n_layer,
                t.n_head,
                t.n_emb,
                t.p_drop_emb,
                t.p_drop_attn,
                t.causal_attn,
                t.n_cond_layers,
            )

    # ------------------------------------------------------------------ export
    def save_pretrained(self, save_directory: str | os.PathLike, **kw: Any) -> Path:
        """Write ``config.json`` + ``model.safetensors`` (or standard shards and their index);
        keywords ``shard_mib``, ``dtype``, ``extra``, ``overwrite`` as in
        :func:`hpga_fast.policy.export.save_pretrained`."""
        return save_pretrained(self, save_directory, **kw)

    @classmethod
    def from_pretrained(
        cls, export_dir: str | os.PathLike, device: str | torch.device = "cpu"
    ) -> DiffusionPolicy:
        """The policy of an export folder (this layout or the older one), in eval mode."""
        return load_pretrained(cls, export_dir, device)

    # ------------------------------------------------------------------ info
    def parameter_counts(self) -> dict[str, int]:
        out = {"denoiser": count_parameters(self.denoiser)}
        if self.encoder is not None:
            out["encoder"] = count_parameters(self.encoder)
        if self.decoder is not None:
            out["decoder"] = count_parameters(self.decoder)
        out["total"] = sum(out.values())
        return out

    def fit_normalizer(self, data: dict[str, torch.Tensor]) -> None:
        """Fit the normalizer (and the latent scale) on the whole training set (tensors
        ``(N, horizon, ...)``)."""
        self.normalizer.fit(data)
        if self.latent is not None:
            nb = self.normalizer.normalize_dict({k: data[k] for k in ACTION_KEYS})
            self.latent.fit(self._action_tokens(nb))

    # -------------------------------------------------------------- internals
    def _denoise(self, sample: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """ε̂ for ``sample`` (B, H_p, D) given the condition ``cond`` (B, H_o, C).

        With ``diffusion.denoiser_channels="diffused"`` the denoiser sees the diffused
        components only; ε̂ is 0 on the pinned ones (which every caller masks or re-pins).
        """
        idx = self._denoised_idx
        x = sample if idx is None else sample.index_select(-1, idx)
        if isinstance(self.denoiser, ConditionalUnet1D):
            eps = self.denoiser(x, t, cond.flatten(1))
        else:
            eps = self.denoiser(x, t, cond.reshape(cond.shape[0], cond.shape[1], -1))
        if idx is None:
            return eps
        # index_copy, not boolean indexing: no host sync, so the step stays capturable
        return sample.new_zeros(sample.shape).index_copy(-1, idx, eps.to(sample.dtype))

    def _encode_obs(self, nobs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised obs -> condition: flat (B, H_o, D_o) or latent tokens (B, H_o, K_o, 16)."""
        if self.network in FLAT_SPACE:
            x_o = tk.flat_obs(nobs)
        else:
            x_o = tk.obs_to_tokens(nobs, self.layout)
        if self.encoder is not None:
            return self.encoder(x_o)
        return x_o

    def _pinned(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(mask (K_a, 16), constants (K_a, 16) in the diffusion space) when only the active
        blades are diffused."""
        if self.network in FLAT_SPACE or not self.cfg.diffusion.active_blades_only:
            return None
        dev = self.normalizer.fitted.device
        const = tk.action_constants(dev)
        if self.latent is not None:
            const = self.latent.normalize(const)
        return tk.action_blade_mask(dev), const

    @staticmethod
    def _action_tokens(nb: dict[str, torch.Tensor]) -> torch.Tensor:
        return tk.action_to_tokens(nb["action_pos"], nb["action_quat"], nb["action_grip"])

    def _target(self, nb: dict[str, torch.Tensor]) -> torch.Tensor:
        """What the decoder reconstructs: flat (B, H_p, 8) or tokens (B, H_p, K_a, 16) in
        geometric units."""
        if self.network in FLAT_SPACE:
            return tk.flat_action(nb["action_pos"], nb["action_quat"], nb["action_grip"])
        return self._action_tokens(nb)

    def _to_latent(self, x_a: torch.Tensor) -> torch.Tensor:
        return x_a if self.latent is None else self.latent.normalize(x_a)

    def _from_latent(self, z: torch.Tensor) -> torch.Tensor:
        return z if self.latent is None else self.latent.unnormalize(z)

    def _repin(self, x_a: torch.Tensor) -> torch.Tensor:
        """Decoded action tokens with their constant blades set exactly (geometric units)."""
        if self.network not in STAGED or not self.cfg.model.decoder_identity_init:
            return x_a
        dev = x_a.device
        mask = tk.action_blade_mask(dev)
        return torch.where(mask, x_a, tk.action_constants(dev, x_a.dtype))

    def _loss_components(self) -> torch.Tensor | None:
        """(K_a, 16) bool of the diffused components when only some are (else None: all)."""
        pin = self._pinned()
        return None if pin is None else pin[0]

    # ------------------------------------------------------------------ train
    def compute_loss(
        self,
        batch: dict[str, torch.Tensor],
        generator: torch.Generator | None = None,
        return_terms: bool = False,
        draw_batch: int | None = None,
        draw_offset: int = 0,
    ) -> torch.Tensor | tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss on one batch.

        Parameters
        ----------
        batch : dict of tensors (see module docstring), un-normalised.
        generator : torch.Generator, optional
            Source of the timesteps and noise (the trainer passes its own so that a resumed
            run draws the same numbers).
        return_terms : bool
            Also return a dict of detached loss terms (``loss_eps``, ``loss_dec``,
            ``dec_frac`` = fraction of the batch inside the η mask; with a capped fixed-shape
            decode (`decoder_rows`), ``dec_overflow`` = masked rows left out of the decoder loss).
        draw_batch, draw_offset : int, optional
            Data-parallel training (:mod:`hpga_fast.train.distributed`): draw the timesteps and
            noise for a global batch of ``draw_batch`` rows, exactly as a single process would,
            and use rows ``[draw_offset, draw_offset + B)``. Every rank then trains on its slice
            of the very same draw, whatever the world size. Default: the batch's own size.

        Returns
        -------
        Tensor () — total loss; or (total, terms) with ``return_terms``.
        """
        nb = self.normalizer.normalize_dict(batch)
        cond = self._encode_obs(nb)
        x_a = self._target(nb)
        x0 = self._to_latent(x_a)
        B = x0.shape[0]
        dev = x0.device
        n_draw = B if draw_batch is None else int(draw_batch)
        if not 0 <= draw_offset <= n_draw - B:
            raise ValueError(
                f"draw_offset={draw_offset} with a batch of {B} exceeds draw_batch={n_draw}"
            )
        t = torch.randint(
            0, self.schedule.num_train_steps, (n_draw,), device=dev, generator=generator
        )
        noise = torch.randn(
            (n_draw, *x0.shape[1:]), device=dev, dtype=x0.dtype, generator=generator
        )
        if n_draw != B:
            t, noise = t[draw_offset : draw_offset + B], noise[draw_offset : draw_offset + B]
        x_t = self.schedule.add_noise(x0, noise, t)
        pin = self._pinned()
        if pin is not None:  # constant components stay exact; no noise to predict there
            mask, _ = pin
            x_t = torch.where(mask, x_t, x0)
        terms: dict[str, torch.Tensor] = {}
        if self.network == "pgatr":
            eps = self.denoiser(x_t, t, cond)
        else:
            shp = x_t.shape
            eps = self._denoise(x_t.reshape(B, self.h_p, -1), t, cond).reshape(shp)
        if pin is not None:
            # Mean over the diffused components only, without boolean indexing (a nonzero()
            # host sync that would also break CUDA-graph capture).
            mask = pin[0].expand(x0.shape)
            sq = (eps.float() - noise.float()).pow(2)
            loss_eps = (sq * mask).sum() / mask.sum()
        else:
            loss_eps = F.mse_loss(eps.float(), noise.float())
        loss = loss_eps
        terms["loss_eps"] = loss_eps.detach()
        if self.decoder is not None:
            if self.network in STAGED:
                mask = eta_mask(
                    t,
                    self.schedule.num_train_steps,
                    self.cfg.diffusion.eta,
                    self.cfg.diffusion.eta_mask,
                )
            else:  # ablations: plain MSE over all steps
                mask = torch.ones_like(t, dtype=torch.bool)
            z0_hat = self.schedule.predict_x0(x_t, eps, t)
            if pin is not None:
                z0_hat = torch.where(pin[0], z0_hat, x0)
            target = x_a
            if self.cfg.diffusion.decode_masked_only:
                # Rows outside the mask add exactly zero to the loss: skip decoding them.
                # (index_select keeps the graph; an empty selection yields a zero loss.)
                rows = mask.nonzero().squeeze(-1)
                z0_hat, target = z0_hat.index_select(0, rows), x_a.index_select(0, rows)
                weight = torch.ones(rows.shape[0], device=dev, dtype=torch.float32)
            else:
                weight = mask.float()
                cap = self.decoder_rows(B)
                if cap < B:
                    # fixed shapes (CUDA graphs): the masked rows first, then unmasked ones at
                    # weight 0; masked rows beyond `cap` are dropped and counted
                    rows = _masked_first(mask)[:cap]
                    z0_hat, target = z0_hat.index_select(0, rows), x_a.index_select(0, rows)
                    weight = weight.index_select(0, rows)
                    terms["dec_overflow"] = (mask.sum() - weight.sum()).detach()
            if self.cfg.diffusion.detach_decoder_input:
                z0_hat = z0_hat.detach()
            if self.cfg.diffusion.clip_decoder_input and self.schedule.clip_sample:
                r = self.schedule.clip_sample_range
                z0_hat = z0_hat.clamp(-r, r)
            if z0_hat.shape[0] > 0:
                # the clip above acts in the diffusion space; the decoder sees geometric units
                x_hat = self.decoder(self._from_latent(z0_hat))
                sq = (x_hat.float() - target.float()).pow(2)
                comp = self._loss_components()
                if comp is not None and self.cfg.diffusion.decoder_loss_over == "diffused":
                    # the ε-MSE's components, so that the two terms carry equal weight
                    comp = comp.expand(sq.shape[1:])
                    per_sample = (sq * comp).flatten(1).sum(1) / comp.sum()
                else:
                    per_sample = sq.flatten(1).mean(1)
                # E_k[1{k ≥ K_thresh}·‖D(ẑ) − x‖²]: averaged over the whole batch, zeros included.
                loss_dec = (weight * per_sample).sum() / B
            else:
                loss_dec = eps.sum() * 0.0  # keeps a graph, so backward() still works
            loss = loss + loss_dec
            terms["loss_dec"] = loss_dec.detach()
            terms["dec_frac"] = mask.float().mean().detach()
        terms["loss"] = loss.detach()
        if return_terms:
            return loss, terms
        return loss

    def decoder_rows(self, batch: int) -> int:
        """Batch rows the decoder loss decodes with ``decode_masked_only=false`` (fixed shapes)."""
        if self.decoder is None:
            return 0
        if self.network not in STAGED:
            return batch  # the ablations decode every row
        return fixed_decode_rows(batch, self._mask_share, self.cfg.diffusion.decode_cap_sigma)

    # -------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action(
        self,
        obs: dict[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        spacing: str | None = None,
    ) -> dict[str, torch.Tensor]:
        """Sample an action chunk.

        Parameters
        ----------
        obs : dict ``eef_pos (B, H_o, 3), eef_quat (B, H_o, 4), gripper (B, H_o, g),
            obj_pos (B, H_o, n, 3), obj_quat (B, H_o, n, 4), scalars (B, H_o, m)`` (env units).
        sampler, num_inference_steps, spacing : optional overrides of ``cfg.diffusion``
            (``spacing`` overrides ``timestep_spacing``).

        Returns
        -------
        dict
            ``action_pos (B, H_p, 3)``, ``action_quat (B, H_p, 4)`` (unit, xyzw),
            ``action_grip (B, H_p, 1)`` in env units, and ``start``/``end`` (ints): the slice
            ``[H_o − 1, H_o − 1 + H_a)`` of the chunk meant for execution.
        """
        dcfg = self.cfg.diffusion
        method = sampler or dcfg.sampler
        steps = num_inference_steps or dcfg.num_inference_steps
        spacing = spacing or dcfg.timestep_spacing
        nobs = {k: obs[k] for k in OBS_KEYS}
        nobs = self.normalizer.normalize_dict(nobs)
        cond = self._encode_obs(nobs)
        B = cond.shape[0]
        dev, dt = cond.device, cond.dtype
        if self.network in FLAT_SPACE:
            shape: tuple[int, ...] = (B, self.h_p, tk.ACTION_DIM)
        else:
            shape = (B, self.h_p, self.layout.k_act, 16)

        def eps_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if self.network == "pgatr":
                return self.denoiser(x_t, t, cond)
            return self._denoise(x_t.reshape(B, self.h_p, -1), t, cond).reshape(x_t.shape)

        pin = self._pinned()
        project = None
        if pin is not None:
            mask, const = pin[0], pin[1].to(dt)

            def project(x: torch.Tensor) -> torch.Tensor:
                return torch.where(mask, x, const)

        with ops.frozen_weights():  # the same weights serve every denoising step
            x0 = self.schedule.sample(
                eps_fn, shape, dev, dt, method, steps, generator, project, spacing
            )
        x_a = self._from_latent(x0)
        if self.decoder is not None:
            x_a = self.decoder(x_a)
        if self.network in FLAT_SPACE:
            out = tk.unflat_action(x_a)
            out = {k: self.normalizer.unnormalize(k, v) for k, v in out.items()}
            out["action_quat"] = F.normalize(out["action_quat"], dim=-1, eps=1e-8)
        else:
            out = tk.tokens_to_action(self._repin(x_a))
            # positions / gripper back to env units (quaternions are not rescaled)
            out["action_pos"] = self.normalizer.unnormalize("action_pos", out["action_pos"])
            out["action_grip"] = self.normalizer.unnormalize("action_grip", out["action_grip"])
        start = self.h_o - 1
        out_any: dict[str, Any] = dict(out)
        out_any["start"], out_any["end"] = start, start + self.h_a
        return out_any


def load_policy(
    export_dir: str | os.PathLike, device: str | torch.device = "cpu"
) -> DiffusionPolicy:
    """``DiffusionPolicy.from_pretrained(export_dir, device)``."""
    return DiffusionPolicy.from_pretrained(export_dir, device)
