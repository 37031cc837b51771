"""Validated configuration dataclasses for training and evaluation.

A configuration is built in layers, later ones winning: the dataclass defaults (the no-argument
CPU default: Lift, a small hPGA-U), a preset ``configs/NAME.yaml`` (``--preset=NAME``), a YAML file
(``--config=PATH``), then dotted command-line flags (``--train.epochs=30`` or ``--train.epochs
30``, :mod:`hpga_fast.flags`). Every layer goes
through :func:`from_dict`, which rejects unknown keys (naming them) and bad values (quoting them)
with ``ValueError``. Presets are plain data: no ``_target_``, no code, no ``eval``.

Flag values are parsed with ``yaml.safe_load`` (``--unet.down_dims=[128,256,512]``,
``--train.amp=bf16``, ``--data.path=null``). A field's ``#`` comment is its ``--help`` line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hpga_fast.flags import build as _build
from hpga_fast.flags import parse_tree
from hpga_fast.ops import FP32_PRECISIONS

__all__ = [
    "CONDITIONS",
    "NETWORKS",
    "TASKS",
    "Config",
    "DataConfig",
    "DiffusionConfig",
    "EvalConfig",
    "ModelConfig",
    "TrainConfig",
    "from_dict",
    "given_keys",
    "load_config",
    "parse_cli",
    "paper_preset",
    "tiny_preset",
    "PRESET_DIR",
]

NETWORKS = (
    "unet",
    "transformer",
    "pgatr",
    "hpga_u",
    "hpga_t",
    "mlp_u",
    "mlp_t",
    "trans_u",
    "trans_t",
)
TASKS = ("lift", "can", "stack", "square", "mug")
# Object-pose conditions (paper §V): exact state, or estimated 6D poses.
CONDITIONS = ("state", "6d")
# Paper §V: epochs per task.
PAPER_EPOCHS = {"lift": 80, "can": 90, "stack": 30, "square": 120, "mug": 100}


def _preset_dir() -> Path:
    # A plain `pip install .` ships configs/ as the package data hpga_fast/presets; a source
    # checkout (or an editable install) reads configs/ beside the package.
    here = Path(__file__).resolve().parent
    return here / "presets" if (here / "presets").is_dir() else here.parent / "configs"


PRESET_DIR = _preset_dir()


def _check(cond: bool, key: str, value: Any, expect: str) -> None:
    if not cond:
        raise ValueError(f"invalid value {value!r} for '{key}': expected {expect}")


# --------------------------------------------------------------------------- sections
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

    def validate(self, p: str) -> None:
        for k in ("unet", "transformer", "encoder", "decoder", "pgatr_denoiser", "codec"):
            getattr(self, k).validate(f"{p}.{k}")
        _check(
            self.flat_normalizer in ("minmax", "gaussian"),
            f"{p}.flat_normalizer",
            self.flat_normalizer,
            "'minmax' or 'gaussian'",
        )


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
    # ones (zeros, e123 = 1) pinned. The denoiser still sees all 16·K_a channels; the ε-MSE
    # averages over the diffused components. False: noise on all 48 (the DESIGN.md reading).
    active_blades_only: bool = True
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

    def validate(self, p: str) -> None:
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


@dataclass
class TrainConfig:
    """Optimisation (AdamW, cosine with warm-up, EMA), logging, checkpoints, in-training eval."""

    # Defaults = the no-argument CPU run (small batches and a higher LR for few epochs); the
    # paper presets set batch 256, lr 1e-4, warm-up 500.
    epochs: int = 10
    batch_size: int = 64  # samples per optimisation step
    lr: float = 3e-4  # AdamW peak learning rate
    weight_decay: float = 1e-6  # AdamW weight decay
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])  # AdamW betas
    warmup_steps: int = 50  # linear lr warm-up steps
    lr_schedule: str = "cosine"  # after warm-up: cosine or constant
    grad_clip_norm: float = 0.0  # 0: off (the norm is still computed and logged)
    ema: bool = True  # keep an EMA of the weights (exported and evaluated)
    ema_power: float = 0.75  # EMA warm-up power (decay 1 - (1 + step)^-power)
    ema_max: float = 0.9999  # largest EMA decay
    amp: str = "none"  # "bf16": autocast forward/backward in bfloat16 (CUDA)
    compile: bool = False  # torch.compile the loss function
    # Replay the whole step (fwd, bwd, clip, AdamW) as one CUDA graph after 3 eager steps
    # (hpga_fast.train.captured): ~2.8x faster hPGA-U steps on an H100. Needs CUDA, no compile, one
    # process; sets diffusion.decode_masked_only=false (same loss, fixed shapes). null (the
    # default): on where it can run (one CUDA device, no compile), falling back to eager steps
    # if the step cannot be captured; false: eager steps; true: captured or an error.
    cuda_graph: bool | None = None
    # fp32 math of matmuls, convolutions and the Triton GEMMs (hpga_fast.ops.set_fp32_precision):
    # "torch" keeps torch's defaults (cuDNN convs in TF32, matmuls exact), "tf32" or "ieee" the
    # same for all of them (fair timings across networks).
    fp32_precision: str = "torch"
    # P-GATr blocks that fit (hpga_kernels.pgatr_block.fits) run as the fused block kernels on
    # the triton backend; false: the per-op kernels (to compare the two, or to skip the fused
    # kernels' compile time, ≈ 40 s per block shape on a first run)
    fused_blocks: bool = True
    log_every: int = 50  # optimisation steps between log lines
    checkpoint_every: int = 1  # epochs; the last epoch is always saved
    eval_every: int = 0  # epochs; 0: evaluate only after training (see eval.after_training)
    # epochs; also write export_epoch{E}/ every N epochs (evaluate later, e.g. on another host,
    # for success-vs-epoch curves); 0: only the final export/
    export_every: int = 0
    max_steps_per_epoch: int = 0  # 0: a full pass over the data
    progress: bool = True  # tqdm bars
    tensorboard: bool = True  # used when the package is importable
    export_shard_mib: float = 16.0  # largest model.safetensors shard of an export
    export_dtype: str = "float32"  # dtype of exported weights: float32 or bfloat16

    def validate(self, p: str) -> None:
        _check(self.epochs >= 1, f"{p}.epochs", self.epochs, ">= 1")
        _check(self.batch_size >= 1, f"{p}.batch_size", self.batch_size, ">= 1")
        _check(self.lr > 0, f"{p}.lr", self.lr, "> 0")
        _check(self.weight_decay >= 0, f"{p}.weight_decay", self.weight_decay, ">= 0")
        _check(
            len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
            f"{p}.betas",
            self.betas,
            "two floats in [0, 1)",
        )
        _check(self.warmup_steps >= 0, f"{p}.warmup_steps", self.warmup_steps, ">= 0")
        _check(
            self.lr_schedule in ("cosine", "constant"),
            f"{p}.lr_schedule",
            self.lr_schedule,
            "'cosine' or 'constant'",
        )
        _check(self.grad_clip_norm >= 0, f"{p}.grad_clip_norm", self.grad_clip_norm, ">= 0")
        _check(0 < self.ema_power, f"{p}.ema_power", self.ema_power, "> 0")
        _check(0 < self.ema_max < 1, f"{p}.ema_max", self.ema_max, "in (0, 1)")
        _check(self.amp in ("none", "bf16"), f"{p}.amp", self.amp, "'none' or 'bf16'")
        _check(
            not (self.cuda_graph and self.compile),
            f"{p}.cuda_graph",
            self.cuda_graph,
            f"false when {p}.compile is true (choose one)",
        )
        _check(
            self.fp32_precision in FP32_PRECISIONS,
            f"{p}.fp32_precision",
            self.fp32_precision,
            "one of " + ", ".join(map(repr, FP32_PRECISIONS)),
        )
        _check(self.log_every >= 1, f"{p}.log_every", self.log_every, ">= 1")
        _check(self.checkpoint_every >= 1, f"{p}.checkpoint_every", self.checkpoint_every, ">= 1")
        _check(self.eval_every >= 0, f"{p}.eval_every", self.eval_every, ">= 0")
        _check(self.export_every >= 0, f"{p}.export_every", self.export_every, ">= 0")
        _check(
            self.max_steps_per_epoch >= 0,
            f"{p}.max_steps_per_epoch",
            self.max_steps_per_epoch,
            ">= 0",
        )
        _check(self.export_shard_mib > 0, f"{p}.export_shard_mib", self.export_shard_mib, "> 0")
        _check(
            self.export_dtype in ("float32", "bfloat16"),
            f"{p}.export_dtype",
            self.export_dtype,
            "'float32' or 'bfloat16'",
        )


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

    def validate(self, p: str) -> None:
        _check(self.rollouts >= 1, f"{p}.rollouts", self.rollouts, ">= 1")
        _check(self.workers >= 1, f"{p}.workers", self.workers, ">= 1")
        _check(self.batch >= 1, f"{p}.batch", self.batch, ">= 1")
        _check(self.seed0 >= 0, f"{p}.seed0", self.seed0, ">= 0")
        _check(
            self.max_steps is None or self.max_steps >= 1, f"{p}.max_steps", self.max_steps, ">= 1"
        )


@dataclass
class Config:
    """Everything a training run needs. Defaults = the no-argument CPU run."""

    task: str = "lift"  # lift, can, stack, square or mug (the robosuite task)
    # denoiser family: unet, transformer, pgatr, hpga_u, hpga_t, mlp_u/t, trans_u/t
    network: str = "hpga_u"
    seed: int = 0  # seeds torch, numpy and the synthetic data
    device: str = "auto"  # auto: cuda if available else cpu
    backend: str = "auto"  # hpga_fast.backend name; auto: dense on CPU, triton on CUDA
    out_dir: str | None = None  # None: runs/{task}_{network}_s{seed}
    # torch intra-op threads on CPU; 0: torch's default. 1 by default: on small 2-core hosts
    # two threads contend with the demo/rollout processes and each other (measured much slower).
    cpu_threads: int = 1
    resume: bool = False  # continue the run in out_dir from its checkpoint.pt
    overwrite: bool = False  # start a new run in a non-empty out_dir, replacing the old run
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(self.task in TASKS, "task", self.task, f"one of {list(TASKS)}")
        _check(self.network in NETWORKS, "network", self.network, f"one of {list(NETWORKS)}")
        _check(
            self.backend in ("auto", "reference", "dense", "compile", "triton"),
            "backend",
            self.backend,
            "'auto', 'reference', 'dense', 'compile' or 'triton'",
        )
        _check(
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
            "device",
            self.device,
            "'auto', 'cpu' or 'cuda[:N]'",
        )
        _check(self.cpu_threads >= 0, "cpu_threads", self.cpu_threads, ">= 0")
        _check(
            not (self.resume and self.overwrite),
            "overwrite",
            self.overwrite,
            "false with resume=true (continue the run or replace it, not both)",
        )
        _check(
            not (self.train.cuda_graph and self.device == "cpu"),
            "train.cuda_graph",
            self.train.cuda_graph,
            "false with device 'cpu' (CUDA graphs need a CUDA device)",
        )
        for k in ("data", "model", "diffusion", "train", "eval"):
            getattr(self, k).validate(k)

    # ----------------------------------------------------------------- helpers
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def resolved_out_dir(self) -> Path:
        if self.out_dir:
            return Path(self.out_dir)
        return Path("runs") / f"{self.task}_{self.network}_s{self.seed}"

    def default_data_path(self) -> Path:
        return Path("data") / f"{self.task}.hdf5"

    def resolved_data_path(self) -> Path:
        return Path(self.data.path) if self.data.path else self.default_data_path()


# --------------------------------------------------------------------------- (de)serialisation
def from_dict(data: dict, base: Config | None = None) -> Config:
    """Overlay the nested mapping ``data`` on ``base`` (default: the defaults) and validate.

    Raises
    ------
    ValueError
        On an unknown key (named) or a bad value (quoted).
    """
    cfg = _build(Config, data, "", base if base is not None else Config())
    cfg.validate()
    return cfg


def _read_yaml(path: Path) -> dict:
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(
            f"config file {str(path)!r} must hold a mapping, got {type(data).__name__}"
        )
    return data


def preset_path(name: str) -> Path:
    """``configs/NAME.yaml``; ``name`` may also be a path to a YAML file."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    q = PRESET_DIR / f"{name}.yaml"
    if not q.exists():
        avail = sorted(x.stem for x in PRESET_DIR.glob("*.yaml")) if PRESET_DIR.exists() else []
        raise ValueError(f"unknown preset {name!r} (available: {avail})")
    return q


def parse_cli(
    argv: list[str], schema: type | None = None
) -> tuple[dict, str | None, str | None]:
    """Split ``--a.b=v`` / ``--a.b v`` flags into a nested dict plus ``--preset`` and ``--config``.

    The one flag style of :mod:`hpga_fast.flags`. With ``schema`` (:class:`Config`) unknown keys
    are refused naming the closest valid ones, and a bare ``--flag`` is ``true`` for boolean
    fields only; without it any key is read (values YAML-parsed).
    """
    p = parse_tree(argv, schema, extras={"preset": str, "config": str}, positional=0)
    return p.tree, p.extras.get("preset"), p.extras.get("config")


def _leaf_keys(tree: dict, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in tree.items():
        key = f"{prefix}{k}"
        out |= _leaf_keys(v, key + ".") if isinstance(v, dict) else {key}
    return out


def given_keys(argv: list[str]) -> set[str]:
    """Dotted keys that ``argv`` sets through flags, ``--preset`` or ``--config`` (what a
    resumed run compares with its checkpoint; the dataclass defaults are not given)."""
    tree, preset, config_file = parse_cli(list(argv), Config)
    keys = _leaf_keys(tree)
    if preset:
        keys |= _leaf_keys(_read_yaml(preset_path(preset)))
    if config_file:
        keys |= _leaf_keys(_read_yaml(Path(config_file)))
    # saved under their new name
    return {k.replace("data.generate_if_missing", "data.generate") for k in keys}


def load_config(argv: list[str] | None = None, overrides: dict | None = None) -> Config:
    """Build a :class:`Config` from CLI-style flags (defaults < preset < config file < flags)."""
    tree, preset, config_file = parse_cli(list(argv or []), Config)
    cfg = Config()
    if preset:
        cfg = from_dict(_read_yaml(preset_path(preset)), cfg)
    if config_file:
        cfg = from_dict(_read_yaml(Path(config_file)), cfg)
    if tree:
        cfg = from_dict(tree, cfg)
    if overrides:
        cfg = from_dict(overrides, cfg)
    return cfg


# --------------------------------------------------------------------------- presets as data
# Paper-size networks (DESIGN.md): U-Net down_dims [128, 256, 512] with a 512 step embedding;
# Transformer 8 layers x 8 heads x 512. The hPGA/ablation variants shrink the denoiser a little
# (step embedding / FFN-free width) so that their totals, encoder and decoder included, stay
# within 5 % of the flat baselines (tests/test_policy.py checks this).
_PAPER_UNET = {
    "down_dims": [128, 256, 512],
    "kernel_size": 5,
    "n_groups": 8,
    "step_embed_dim": 512,
    "cond_predict_scale": True,
}
_PAPER_TRANS = {
    "n_layer": 8,
    "n_head": 8,
    "n_emb": 512,
    "p_drop_emb": 0.0,
    "p_drop_attn": 0.3,
    "causal_attn": True,
    "n_cond_layers": 0,
}
_PAPER_PGATR = {
    "hidden_mv_channels": 16,
    "hidden_s_channels": 32,
    "num_blocks": 2,
    "num_heads": 4,
    "multi_query": False,
    "distance_aware": True,
}
_PAPER_PGATR_DENOISER = {
    "hidden_mv_channels": 64,
    "hidden_s_channels": 128,
    "num_blocks": 8,
    "num_heads": 8,
    "multi_query": False,
    "distance_aware": True,
}
_PAPER_CODEC = {
    "mlp": {"hidden_dim": 256, "num_layers": 2, "num_heads": 4},
    "trans": {"hidden_dim": 128, "num_layers": 2, "num_heads": 4},
}
# Per-network step-embedding / width tweaks for parameter matching (filled from measured counts).
_MATCH_UNET_STEP = {"unet": 576, "hpga_u": 512, "mlp_u": 512, "trans_u": 512}


def paper_preset(task: str, network: str) -> dict:
    """The paper-setting preset for ``task`` × ``network`` as a plain mapping."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}")
    if network not in NETWORKS:
        raise ValueError(f"unknown network {network!r}")
    model: dict[str, Any] = {}
    if network in ("unet", "hpga_u", "mlp_u", "trans_u"):
        model["unet"] = dict(_PAPER_UNET, step_embed_dim=_MATCH_UNET_STEP[network])
    if network in ("transformer", "hpga_t", "mlp_t", "trans_t"):
        model["transformer"] = dict(_PAPER_TRANS)
    if network in ("hpga_u", "hpga_t"):
        model["encoder"] = dict(_PAPER_PGATR)
        model["decoder"] = dict(_PAPER_PGATR)
    if network == "pgatr":
        model["pgatr_denoiser"] = dict(_PAPER_PGATR_DENOISER)
    if network in ("mlp_u", "mlp_t", "trans_u", "trans_t"):
        model["codec"] = dict(_PAPER_CODEC[network.split("_")[0]])
    return {
        "task": task,
        "network": network,
        "data": {"obs_horizon": 2, "pred_horizon": 16, "action_horizon": 8},
        "model": model,
        "diffusion": {
            "num_train_steps": 100,
            "beta_schedule": "squaredcos_cap_v2",
            "clip_sample": True,
            "sampler": "ddpm",
            "num_inference_steps": 100,
            "eta": 0.25,
        },
        "train": {
            "epochs": PAPER_EPOCHS[task],
            "batch_size": 256,
            "lr": 1e-4,
            "weight_decay": 1e-3
            if network in ("transformer", "hpga_t", "mlp_t", "trans_t")
            else 1e-6,
            "warmup_steps": 500,
            "ema": True,
            "eval_every": 0,
        },
        "eval": {"rollouts": 50},
    }


def tiny_preset() -> dict:
    """Smallest sensible sizes: a smoke test that trains in well under a minute on a CPU."""
    return {
        "data": {"synthetic": False},
        "model": {
            "unet": {"down_dims": [16, 32], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 16},
            "transformer": {"n_layer": 1, "n_head": 2, "n_emb": 32, "p_drop_attn": 0.0},
            "encoder": {
                "hidden_mv_channels": 4,
                "hidden_s_channels": 8,
                "num_blocks": 1,
                "num_heads": 2,
            },
            "decoder": {
                "hidden_mv_channels": 4,
                "hidden_s_channels": 8,
                "num_blocks": 1,
                "num_heads": 2,
            },
            "pgatr_denoiser": {
                "hidden_mv_channels": 4,
                "hidden_s_channels": 8,
                "num_blocks": 1,
                "num_heads": 2,
            },
            "codec": {"hidden_dim": 32, "num_layers": 1, "num_heads": 2},
        },
        "diffusion": {"num_inference_steps": 4, "sampler": "ddim"},
        "train": {
            "epochs": 2,
            "batch_size": 32,
            "warmup_steps": 5,
            "log_every": 10,
            "max_steps_per_epoch": 20,
        },
        "eval": {"rollouts": 2, "after_training": False},
    }
