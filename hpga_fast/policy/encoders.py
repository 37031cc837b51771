"""State encoders, action decoders and the P-GATr-only denoiser.

Every codec maps a token grid ``(B, H, K, 16)`` to a grid of the same shape (the paper keeps the
latent the size of the multivector stack). Variants:

- :class:`PGATrCodec` — P-GATr over the ``H·K`` tokens (hPGA-U / hPGA-T encoder and decoder).
  Attention is permutation-equivariant over tokens, so each token also carries invariant scalar
  channels: a one-hot of its slot ``k`` (which link / object / scalar it is) and of its time
  step ``h``.
- :class:`MLPCodec` — the flattened ``(B, H, D)`` sequence of flat state or action vectors
  through an MLP (ablations ``mlp_u`` / ``mlp_t``; the paper's MLP codecs "do not operate on
  multivectors").
- :class:`TransformerCodec` — a plain Transformer encoder over the H per-step flat vectors with
  learned step embeddings (ablations ``trans_u`` / ``trans_t``).
- :class:`PGATrDenoiser` — P-GATr as the ε network itself (baseline ``pgatr``).

``residual=True`` returns ``x + f(x)`` (used for decoders, whose input is already an estimate of
the action). :meth:`zero_output` zeroes the last layer, so that a residual decoder starts as the
identity on its input.
"""

from __future__ import annotations

import torch
from torch import nn

from hpga_fast.policy.denoisers import SinusoidalEmbedding

__all__ = ["PGATrCodec", "MLPCodec", "TransformerCodec", "PGATrDenoiser", "slot_step_scalars"]


def slot_step_scalars(horizon: int, k: int) -> torch.Tensor:
    """One-hot slot and time-step features of the ``horizon·k`` tokens: (horizon·k, k + horizon)."""
    slot = torch.eye(k).repeat(horizon, 1)
    step = torch.eye(horizon).repeat_interleave(k, dim=0)
    return torch.cat([slot, step], dim=-1)


def _pgatr(in_s: int, out_s: int | None, cfg) -> nn.Module:
    from hpga_fast.nn import PGATr  # imported here: hpga_fast.nn sits below policy

    return PGATr(
        in_mv_channels=1,
        out_mv_channels=1,
        hidden_mv_channels=cfg.hidden_mv_channels,
        num_blocks=cfg.num_blocks,
        in_s_channels=in_s,
        out_s_channels=out_s,
        hidden_s_channels=max(cfg.hidden_s_channels, 1),
        num_heads=cfg.num_heads,
        multi_query=cfg.multi_query,
        distance_aware=cfg.distance_aware,
    )


class PGATrCodec(nn.Module):
    """P-GATr over a ``(B, H, K, 16)`` token grid, one multivector channel per token.

    Parameters
    ----------
    horizon, k : int
        Grid size (time steps, tokens per step).
    cfg : PGATrConfig-like (hidden_mv_channels, hidden_s_channels, num_blocks, num_heads,
        multi_query, distance_aware)
    residual : bool
    """

    def __init__(self, horizon: int, k: int, cfg, residual: bool = False) -> None:
        super().__init__()
        self.horizon, self.k, self.residual = horizon, k, residual
        self.register_buffer("s_in", slot_step_scalars(horizon, k), persistent=False)
        self.net = _pgatr(self.s_in.shape[-1], None, cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, K, _ = x.shape
        mv = x.reshape(B, H * K, 1, 16)
        s = self.s_in.to(x.dtype).expand(B, -1, -1)
        out, _ = self.net(mv, s)
        out = out.reshape(B, H, K, 16)
        return x + out if self.residual else out

    @torch.no_grad()
    def zero_output(self) -> None:
        """Zero the output projection (multivector and scalar paths): ``f(x) = 0`` at start."""
        for p in self.net.linear_out.parameters():
            p.zero_()


class MLPCodec(nn.Module):
    """``(B, H, D)`` flattened -> MLP -> ``(B, H, D)``; ``num_layers`` hidden layers of width
    ``hidden_dim``."""

    def __init__(
        self, horizon: int, dim: int, hidden_dim: int, num_layers: int, residual: bool = False
    ) -> None:
        super().__init__()
        d = horizon * dim
        layers: list[nn.Module] = []
        c = d
        for _ in range(num_layers):
            layers += [nn.Linear(c, hidden_dim), nn.Mish()]
            c = hidden_dim
        layers.append(nn.Linear(c, d))
        self.net = nn.Sequential(*layers)
        self.residual = residual

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.net(x.flatten(1)).reshape(x.shape)
        return x + out if self.residual else out

    @torch.no_grad()
    def zero_output(self) -> None:
        self.net[-1].weight.zero_()
        self.net[-1].bias.zero_()


class TransformerCodec(nn.Module):
    """Transformer encoder over the H per-step vectors: ``(B, H, D) -> (B, H, D)``."""

    def __init__(
        self,
        horizon: int,
        dim: int,
        hidden_dim: int,
        num_layers: int,
        num_heads: int,
        residual: bool = False,
    ) -> None:
        super().__init__()
        self.inp = nn.Linear(dim, hidden_dim)
        self.step = nn.Parameter(torch.zeros(1, horizon, hidden_dim))
        nn.init.normal_(self.step, std=0.02)
        layer = nn.TransformerEncoderLayer(
            hidden_dim,
            num_heads,
            4 * hidden_dim,
            0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.enc = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(hidden_dim)
        self.out = nn.Linear(hidden_dim, dim)
        self.residual = residual

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.out(self.ln(self.enc(self.inp(x) + self.step)))
        return x + out if self.residual else out

    @torch.no_grad()
    def zero_output(self) -> None:
        self.out.weight.zero_()
        self.out.bias.zero_()


class PGATrDenoiser(nn.Module):
    """P-GATr as the ε-prediction network (the paper's "P-GATr (State)" baseline).

    Tokens: the ``H_p·K_a`` noisy action multivectors and the ``H_o·K_o`` observation
    multivectors, attended jointly. Scalar channels per token: slot one-hot over
    ``K_a + K_o``, step one-hot over ``H_p`` (+ ``H_o``), an is-action flag, and a sinusoidal
    embedding of the diffusion step (the step is a scalar, so equivariance is kept).

    Shapes
    ------
    forward(z_t (B, H_p, K_a, 16), t (B,), x_o (B, H_o, K_o, 16)) -> ε̂ (B, H_p, K_a, 16)
    """

    def __init__(self, h_p: int, k_a: int, h_o: int, k_o: int, cfg, step_dim: int = 16) -> None:
        super().__init__()
        n_a, n_o = h_p * k_a, h_o * k_o
        slot = torch.zeros(n_a + n_o, k_a + k_o)
        slot[:n_a, :k_a] = torch.eye(k_a).repeat(h_p, 1)
        slot[n_a:, k_a:] = torch.eye(k_o).repeat(h_o, 1)
        step = torch.zeros(n_a + n_o, h_p + h_o)
        step[:n_a, :h_p] = torch.eye(h_p).repeat_interleave(k_a, dim=0)
        step[n_a:, h_p:] = torch.eye(h_o).repeat_interleave(k_o, dim=0)
        flag = torch.zeros(n_a + n_o, 1)
        flag[:n_a] = 1.0
        self.register_buffer("s_const", torch.cat([slot, step, flag], -1), persistent=False)
        self.step_emb = SinusoidalEmbedding(step_dim)
        self.n_a = n_a
        self.net = _pgatr(self.s_const.shape[-1] + step_dim, None, cfg)

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, x_o: torch.Tensor) -> torch.Tensor:
        B = z_t.shape[0]
        mv = torch.cat([z_t.reshape(B, -1, 16), x_o.reshape(B, -1, 16)], dim=1).unsqueeze(2)
        n = mv.shape[1]
        s = torch.cat(
            [
                self.s_const.to(z_t.dtype).expand(B, -1, -1),
                self.step_emb(t).to(z_t.dtype)[:, None, :].expand(B, n, -1),
            ],
            dim=-1,
        )
        out, _ = self.net(mv, s)
        return out[:, : self.n_a, 0].reshape(z_t.shape)
