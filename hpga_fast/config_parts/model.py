"""The ``model`` section of :class:`hpga_fast.config.Config` and its sub-sections (U-Net,
Transformer, P-GATr, codec).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hpga_fast.config_parts.common import _check


@dataclass
class UnetConfig:
    """ConditionalUnet1D (FiLM, kernel 5). Paper size: down_dims [128, 256, 512], 512 step emb."""

    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])  # channels per U-Net level
    kernel_size: int = 5  # 1D convolution width (odd)
    n_groups: int = 8  # GroupNorm groups (divides every down_dims entry)
    step_embed_dim: int = 128  # diffusion-step embedding width (even)
    cond_predict_scale: bool = True  # FiLM predicts scale and bias (false: bias only)

    def validate(self, p: str) -> None:
        _check(
            len(self.down_dims) >= 1 and all(d >= 1 for d in self.down_dims),
            f"{p}.down_dims",
            self.down_dims,
            "a non-empty list of positive ints",
        )
        _check(
            all(d % self.n_groups == 0 for d in self.down_dims),
            f"{p}.down_dims",
            self.down_dims,
            f"multiples of n_groups={self.n_groups}",
        )
        _check(
            self.kernel_size >= 1 and self.kernel_size % 2 == 1,
            f"{p}.kernel_size",
            self.kernel_size,
            "an odd positive int",
        )
        _check(self.n_groups >= 1, f"{p}.n_groups", self.n_groups, ">= 1")
        _check(
            self.step_embed_dim >= 2 and self.step_embed_dim % 2 == 0,
            f"{p}.step_embed_dim",
            self.step_embed_dim,
            "an even int >= 2",
        )


@dataclass
class TransformerConfig:
    """TransformerForDiffusion (causal; observations as condition tokens)."""

    n_layer: int = 4  # decoder layers
    n_head: int = 4  # attention heads
    n_emb: int = 128  # embedding width (a multiple of n_head)
    p_drop_emb: float = 0.0  # dropout on the token embeddings
    p_drop_attn: float = 0.3  # dropout in attention
    causal_attn: bool = True  # action tokens attend only to earlier ones
    n_cond_layers: int = 0  # 0: an MLP embeds condition tokens; >0: a Transformer encoder

    def validate(self, p: str) -> None:
        _check(self.n_layer >= 1, f"{p}.n_layer", self.n_layer, ">= 1")
        _check(self.n_head >= 1, f"{p}.n_head", self.n_head, ">= 1")
        _check(
            self.n_emb >= 1 and self.n_emb % self.n_head == 0,
            f"{p}.n_emb",
            self.n_emb,
            f"a positive multiple of n_head={self.n_head}",
        )
        for k in ("p_drop_emb", "p_drop_attn"):
            v = getattr(self, k)
            _check(0.0 <= v < 1.0, f"{p}.{k}", v, "in [0, 1)")
        _check(self.n_cond_layers >= 0, f"{p}.n_cond_layers", self.n_cond_layers, ">= 0")


@dataclass
class PGATrConfig:
    """A P-GATr stack (state encoder, action decoder, or the P-GATr-only denoiser)."""

    hidden_mv_channels: int = 4  # multivector channels per token
    hidden_s_channels: int = 8  # auxiliary scalar channels per token
    num_blocks: int = 1  # P-GATr blocks
    num_heads: int = 2  # attention heads
    multi_query: bool = False  # one key/value head shared by all query heads
    # GATr's attention always adds the distance features; without them the inner product of
    # two embedded points is a constant and attention cannot tell positions apart.
    distance_aware: bool = True

    def validate(self, p: str) -> None:
        for k in ("hidden_mv_channels", "num_blocks", "num_heads"):
            v = getattr(self, k)
            _check(isinstance(v, int) and v >= 1, f"{p}.{k}", v, "an int >= 1")
        _check(
            self.hidden_s_channels >= 0, f"{p}.hidden_s_channels", self.hidden_s_channels, ">= 0"
        )


@dataclass
class CodecConfig:
    """MLP / Transformer encoder-decoder for the ablations (mlp_*, trans_*)."""

    hidden_dim: int = 256  # MLP width, or Transformer embedding width
    num_layers: int = 2  # MLP layers, or Transformer layers
    num_heads: int = 4  # Transformer codecs only

    def validate(self, p: str) -> None:
        _check(self.hidden_dim >= 1, f"{p}.hidden_dim", self.hidden_dim, ">= 1")
        _check(self.num_layers >= 1, f"{p}.num_layers", self.num_layers, ">= 1")
        _check(
            self.num_heads >= 1 and self.hidden_dim % self.num_heads == 0,
            f"{p}.num_heads",
            self.num_heads,
            f"a divisor of hidden_dim={self.hidden_dim}",
        )


@dataclass
class ModelConfig:
    """Network sizes; which parts are used depends on ``Config.network``."""

    unet: UnetConfig = field(default_factory=UnetConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    encoder: PGATrConfig = field(default_factory=PGATrConfig)
    decoder: PGATrConfig = field(default_factory=PGATrConfig)
    pgatr_denoiser: PGATrConfig = field(
        default_factory=lambda: PGATrConfig(
            hidden_mv_channels=16, hidden_s_channels=64, num_blocks=4, num_heads=4
        )
    )
    codec: CodecConfig = field(default_factory=CodecConfig)
    # The decoder refines the denoised latent: x̂_a = ẑ_a,0 + D(ẑ_a,0). The latent is the
    # embedded action, so identity is the right starting point.
    decoder_residual: bool = True
    # Start the residual decoder as the identity (its output layer zeroed), and re-pin the
    # decoded action tokens' constant blades (e123 = 1, zeros) at inference as the denoised
    # input already is. False: a randomly initialised output layer, no re-pinning.
    decoder_identity_init: bool = True
    # Flat baselines: per-dimension "minmax" (to [-1, 1], Chi et al.) or "gaussian".
    flat_normalizer: str = "minmax"

    @staticmethod
    def upgrade_legacy(data: dict) -> dict:
        """``obs_scaling`` (2026-12-24, 09485ba..): a control measured and removed.
        ``"geometric"`` is how observations are scaled today, so such a config loads as it is;
        ``"per_dim"`` scaled them in a way this tree no longer has."""
        if "obs_scaling" not in data:
            return data
        if data["obs_scaling"] != "geometric":
            raise ValueError(
                f"model.obs_scaling={data['obs_scaling']!r}: the per-dimension observation "
                "scaling was a temporary control, measured and removed on 2026-12-24 "
                "(docs/fidelity.md); this tree cannot load a run that used it"
            )
        return {k: v for k, v in data.items() if k != "obs_scaling"}

    def validate(self, p: str) -> None:
        for k in ("unet", "transformer", "encoder", "decoder", "pgatr_denoiser", "codec"):
            getattr(self, k).validate(f"{p}.{k}")
        _check(
            self.flat_normalizer in ("minmax", "gaussian"),
            f"{p}.flat_normalizer",
            self.flat_normalizer,
            "'minmax' or 'gaussian'",
        )
