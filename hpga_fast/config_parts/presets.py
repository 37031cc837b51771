"""The paper-setting and tiny presets as plain mappings (``configs/{task}_{network}.yaml`` and
``configs/tiny.yaml`` hold the same; tests/test_policy.py checks that they agree)."""

from __future__ import annotations

from typing import Any

from hpga_fast.config_parts.common import NETWORKS, PAPER_EPOCHS, TASKS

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
