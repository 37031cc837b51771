"""End to end: a model trained with the triton backend and fused AdamW must score the same loss
under the reference ops. (Fused AdamW writes parameters without bumping ``_version``; a global
fold cache once served the initial folded weights to every later step on the GPU, and the
exported model then failed under the reference ops.)"""

from __future__ import annotations

from pathlib import Path

import torch

import hpga_fast
from hpga_fast.config import load_config
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import synthetic_tensors, train

LAYOUT = TokenLayout(n_obj=1)


def _loss(policy, batch, backend):
    # the per-op kernels, whose folded-weight cache this is about (the fused block kernels read
    # the coefficients directly; tests/kernels/test_pgatr_block.py checks them, and 8 sequences
    # through them take minutes in the interpreter)
    # compute_loss takes the batch and the generator on the model's device, as the trainer
    # gives them (a CPU batch fails in the normalizer, a CPU generator in torch.randint)
    dev = next(policy.parameters()).device
    batch = {k: v.to(dev) for k, v in batch.items()}
    with hpga_fast.backend(backend), hpga_fast.ops.fused_blocks(False), torch.no_grad():
        g = torch.Generator(device=dev).manual_seed(5)
        return float(policy.compute_loss(batch, generator=g))


def test_triton_trained_model_matches_reference(tmp_path: Path, monkeypatch):
    cfg = load_config(
        [
            "--preset=tiny",
            "--network=hpga_u",
            "--backend=triton",
            f"--out_dir={tmp_path}",
            "--train.epochs=2",
            "--train.batch_size=8",
            "--train.max_steps_per_epoch=2",
            "--train.lr=3e-3",
            "--train.warmup_steps=0",
            "--train.progress=false",
            "--train.tensorboard=false",
            "--eval.after_training=false",
            "--train.fused_blocks=false",  # trained on the per-op kernels too (see _loss)
        ]
    )
    real_adamw = torch.optim.AdamW

    def fused_adamw(*args, **kwargs):  # what the trainer uses on CUDA
        kwargs["fused"] = True
        return real_adamw(*args, **kwargs)

    monkeypatch.setattr(torch.optim, "AdamW", fused_adamw)
    # two optimizer steps of 8 samples (small for the interpreter): the weights change twice
    data = synthetic_tensors(LAYOUT, 48, 2, 16, seed=2)
    part = train(cfg, data, LAYOUT, stop_after_epochs=1)
    tr = part["trainer"]
    assert all(g.get("fused") for g in tr.optimizer.param_groups)
    batch = {k: v[:8] for k, v in data.items()}
    for model in (tr.policy, tr.eval_model()):
        ref, tri = _loss(model, batch, "reference"), _loss(model, batch, "triton")
        # fp32 kernels vs fp32 reference: equal to ~1e-6; the stale-cache bug gave 7e-4 here
        assert abs(ref - tri) <= 2e-5 * max(1.0, abs(ref)), (ref, tri)
