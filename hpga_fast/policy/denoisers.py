"""Diffusion denoisers: a 1-D temporal U-Net with FiLM and a causal Transformer.

Both follow the *design* of Chi et al.'s Diffusion Policy networks (a conv U-Net over the
action-time axis conditioned by FiLM on ``[step embedding, global observation vector]``; a
decoder-only Transformer over action tokens that cross-attends to a step token plus one token
per observation step). The code is this project's own.

Shapes: sample ``(B, T, D)`` (T = prediction horizon, D = action features), timesteps ``(B,)``,
condition ``(B, C)`` (U-Net, global) or ``(B, T_o, C)`` (Transformer, per observation step).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["SinusoidalEmbedding", "ConditionalUnet1D", "TransformerForDiffusion"]


class SinusoidalEmbedding(nn.Module):
    """Transformer-style sinusoidal features of a (diffusion step) scalar.

    ``(B,) -> (B, dim)``: ``[sin(t·ω_i), cos(t·ω_i)]`` with ``ω_i = 10000^(−i/(dim/2−1))``.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"SinusoidalEmbedding dim must be even and >= 2, got {dim}")
        half = dim // 2
        scale = math.log(10000.0) / max(half - 1, 1)
        self.register_buffer(
            "freqs", torch.exp(-scale * torch.arange(half, dtype=torch.float32)), persistent=False
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def _step_encoder(dim: int) -> nn.Sequential:
    # sinusoid -> 4x wide MLP -> dim, as in DDPM-style step embeddings
    return nn.Sequential(
        SinusoidalEmbedding(dim), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim)
    )


# ----------------------------------------------------------------------------- U-Net
class _ConvNormAct(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the condition modulates the first one's output (FiLM).

    With ``predict_scale`` the condition gives a per-channel scale and bias
    (``h·γ + β``), otherwise a bias only.
    """

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool
    ) -> None:
        super().__init__()
        self.block1 = _ConvNormAct(c_in, c_out, kernel, groups)
        self.block2 = _ConvNormAct(c_out, c_out, kernel, groups)
        self.predict_scale = predict_scale
        self.c_out = c_out
        self.film = nn.Sequential(
            nn.Mish(), nn.Linear(cond_dim, c_out * (2 if predict_scale else 1))
        )
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        f = self.film(cond).unsqueeze(-1)
        if self.predict_scale:
            gamma, beta = f[:, : self.c_out], f[:, self.c_out :]
            h = h * gamma + beta
        else:
            h = h + f
        return self.block2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """1-D U-Net over the prediction horizon with FiLM conditioning.

    Parameters
    ----------
    input_dim : int
        Features per time step of the noisy sample (action dim, or 16·K_a for latents).
    global_cond_dim : int
        Size of the flattened observation condition (0: unconditional besides the step).
    down_dims : sequence of int
        Channel widths per resolution; the time axis halves between levels (not after the last).
    kernel_size, n_groups : int
    step_embed_dim : int
        Width of the diffusion-step embedding.
    cond_predict_scale : bool
        FiLM with scale and bias (True) or bias only.

    Shapes
    ------
    forward(sample (B, T, input_dim), timestep (B,), global_cond (B, global_cond_dim))
    -> (B, T, input_dim). T must be divisible by 2^(len(down_dims) − 1).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: list[int] | tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 256,
        cond_predict_scale: bool = True,
    ) -> None:
        super().__init__()
        dims = [input_dim, *down_dims]
        cond_dim = step_embed_dim + global_cond_dim
        self.step_encoder = _step_encoder(step_embed_dim)
        self.n_levels = len(down_dims)

        def block(ci: int, co: int) -> _FiLMResBlock:
            return _FiLMResBlock(ci, co, cond_dim, kernel_size, n_groups, cond_predict_scale)

        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(ci, co),
                        block(co, co),
                        nn.Identity() if last else nn.Conv1d(co, co, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # Up path mirrors the down path (without its outermost level); each level takes the
        # skip connection concatenated on channels.
        rev = list(zip(dims[1:-1], dims[2:]))[::-1]  # (c_small, c_big) pairs, deepest first
        for c_small, c_big in rev:
            self.up.append(
                nn.ModuleList(
                    [
                        block(2 * c_big, c_small),
                        block(c_small, c_small),
                        nn.ConvTranspose1d(c_small, c_small, 4, stride=2, padding=1),
                    ]
                )
            )
        start = down_dims[0]
        self.head = nn.Sequential(
            _ConvNormAct(start, start, kernel_size, n_groups), nn.Conv1d(start, input_dim, 1)
        )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor | None
    ) -> torch.Tensor:
        x = sample.transpose(1, 2)  # (B, D, T): convolve over time
        cond = self.step_encoder(timestep)
        if global_cond is not None:
            cond = torch.cat([cond, global_cond.to(cond.dtype)], dim=-1)
        skips = []
        for b1, b2, down in self.down:
            x = b2(b1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for b in self.mid:
            x = b(x, cond)
        for b1, b2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(b2(b1(x, cond), cond))
        return self.head(x).transpose(1, 2)


# ------------------------------------------------------------------------ Transformer
class TransformerForDiffusion(nn.Module):
    """Decoder-only Transformer over the noisy action sequence, conditioned by cross-attention.

    Memory tokens: ``[step token, one token per observation step]``, each with a learned
    position embedding, passed through an MLP (or a small Transformer encoder). With
    ``causal_attn`` action token ``t`` attends to action tokens ``<= t`` and to the step token
    plus observation tokens ``s <= t`` (observation ``s`` is the state at horizon step ``s``).

    Parameters
    ----------
    input_dim : int
        Features per action step.
    cond_dim : int
        Features per observation step.
    horizon, n_obs_steps : int
        Prediction horizon T and observation horizon T_o.
    n_layer, n_head, n_emb : int
    p_drop_emb, p_drop_attn : float
    causal_attn : bool
    n_cond_layers : int

    Shapes
    ------
    forward(sample (B, T, input_dim), timestep (B,), cond (B, T_o, cond_dim)) -> (B, T, input_dim)
    """

    def __init__(
        self,
        input_dim: int,
        cond_dim: int,
        horizon: int,
        n_obs_steps: int,
        n_layer: int = 8,
        n_head: int = 4,
        n_emb: int = 256,
        p_drop_emb: float = 0.0,
        p_drop_attn: float = 0.3,
        causal_attn: bool = True,
        n_cond_layers: int = 0,
    ) -> None:
        super().__init__()
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.in_proj = nn.Linear(input_dim, n_emb)
        self.pos = nn.Parameter(torch.zeros(1, horizon, n_emb))
        self.step_emb = SinusoidalEmbedding(n_emb)
        self.cond_proj = nn.Linear(cond_dim, n_emb)
        self.cond_pos = nn.Parameter(torch.zeros(1, 1 + n_obs_steps, n_emb))
        self.drop = nn.Dropout(p_drop_emb)
        if n_cond_layers > 0:
            layer = nn.TransformerEncoderLayer(
                n_emb,
                n_head,
                4 * n_emb,
                p_drop_attn,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            self.cond_encoder: nn.Module = nn.TransformerEncoder(layer, n_cond_layers)
        else:
            self.cond_encoder = nn.Sequential(
                nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb)
            )
        dec_layer = nn.TransformerDecoderLayer(
            n_emb,
            n_head,
            4 * n_emb,
            p_drop_attn,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(dec_layer, n_layer)
        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, input_dim)
        if causal_attn:
            t = torch.arange(horizon)
            s = torch.arange(1 + n_obs_steps)
            # -inf where attention is not allowed (float masks add to the logits).
            tgt = torch.zeros(horizon, horizon).masked_fill(t[None, :] > t[:, None], float("-inf"))
            # memory index 0 is the step token (always visible); obs token j sits at index j+1.
            mem = torch.zeros(horizon, 1 + n_obs_steps).masked_fill(
                (s[None, :] - 1) > t[:, None], float("-inf")
            )
            self.register_buffer("tgt_mask", tgt, persistent=False)
            self.register_buffer("mem_mask", mem, persistent=False)
        else:
            self.tgt_mask = None
            self.mem_mask = None
        self._init()

    def _init(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos, std=0.02)
        nn.init.normal_(self.cond_pos, std=0.02)

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor
    ) -> torch.Tensor:
        x = self.drop(self.in_proj(sample) + self.pos[:, : sample.shape[1]])
        step = self.step_emb(timestep).to(x.dtype)[:, None]
        mem = torch.cat([step, self.cond_proj(cond.to(x.dtype))], dim=1)
        mem = self.cond_encoder(self.drop(mem + self.cond_pos[:, : mem.shape[1]]))
        T = sample.shape[1]
        tgt_mask = None if self.tgt_mask is None else self.tgt_mask[:T, :T].to(x.dtype)
        mem_mask = None if self.mem_mask is None else self.mem_mask[:T, : mem.shape[1]].to(x.dtype)
        # tgt_is_causal=False: the mask is passed explicitly; without the flag torch inspects the
        # mask on the host every call (a sync per step that also breaks CUDA-graph capture).
        h = self.decoder(x, mem, tgt_mask=tgt_mask, memory_mask=mem_mask, tgt_is_causal=False)
        return self.head(self.ln_f(h))
