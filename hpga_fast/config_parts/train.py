"""The ``train`` section of :class:`hpga_fast.config.Config`."""

from __future__ import annotations

from dataclasses import dataclass, field

from hpga_fast.config_parts.common import _check
from hpga_fast.ops import FP32_PRECISIONS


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
    # P-GATr blocks that fit (hpga_kernels.pgatr_block.fits) as the fused block kernels on the
    # triton backend: true / false as given; the default (None) fuses them in eager steps and not
    # in captured ones, where each path measured faster (hPGA-U Stack step on an H200, TF32,
    # 2026-12-21: captured 9.76 ms per-op vs 13.08 fused; eager 31.88 fused vs 47.21 per-op).
    # Fused costs ≈ 40 s compile per block shape at start.
    fused_blocks: bool | None = None
    log_every: int = 50  # optimisation steps between log lines
    # windows of data.val_path scored each epoch (evenly spaced over its samples; all of them
    # when it has fewer), with the EMA weights and the same noise and timesteps every epoch
    val_samples: int = 2048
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
        _check(self.val_samples >= 1, f"{p}.val_samples", self.val_samples, ">= 1")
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
