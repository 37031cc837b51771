"""The paper's numbers (hPGA-DP, paper §V, Figs. 3 and 4): the one place that holds them.

Used by ``python -m hpga_fast.profile model`` (MET ratios), ``... convergence`` (success table)
and the experiment report (6D rows, layout ablation). The η sweep and the success-vs-epoch curve
are plots in the paper, without numbers: only its text is quoted.
"""

from __future__ import annotations

from hpga_fast.config import NETWORKS, TASKS

__all__ = [
    "CODEC_NETWORKS",
    "CONDITION_LABEL",
    "NETWORK_LABEL",
    "NETWORK_ORDER",
    "PAPER_ABLATION",
    "PAPER_CURVE_TEXT",
    "PAPER_ETA_TEXT",
    "PAPER_LABEL",
    "PAPER_MET",
    "PAPER_SUCCESS",
    "RATIOS",
    "TASK_ORDER",
    "VS_EAGER_UNET_TARGET",
    "ordered",
    "paper_met",
    "paper_success",
]

# (numerator, denominator): paper ratio of MET (RTX 4090) and this project's target (issue 6).
RATIOS = {
    ("hpga_u", "unet"): (4.35 / 3.12, 1.10),
    ("hpga_t", "transformer"): (4.61 / 3.46, 1.10),
    ("pgatr", "unet"): (23.49 / 3.12, 2.0),
}
PAPER_LABEL = {
    ("hpga_u", "unet"): "1.39",
    ("hpga_t", "transformer"): "1.33",
    ("pgatr", "unet"): "7.5",
}
# Issue 6: our hPGA-U step should take at most half of Chi et al.'s eager U-Net step.
VS_EAGER_UNET_TARGET = 0.5
# Paper (state-based) success rates and MET in s/epoch (RTX 4090).
PAPER_SUCCESS = {
    "unet": {"lift": 0.54, "can": 0.48, "stack": 0.22, "square": 0.50, "mug": 0.48},
    "transformer": {"lift": 0.18, "can": 0.42, "stack": 0.62, "square": 0.56, "mug": 0.32},
    "pgatr": {"lift": 0.0, "can": 0.0, "stack": 0.0, "square": 0.0, "mug": 0.0},
    "hpga_u": {"lift": 0.98, "can": 0.96, "stack": 0.98, "square": 0.84, "mug": 0.72},
    "hpga_t": {"lift": 1.00, "can": 0.98, "stack": 0.82, "square": 0.70, "mug": 0.62},
}
PAPER_MET = {"unet": 3.12, "transformer": 3.46, "pgatr": 23.49, "hpga_u": 4.35, "hpga_t": 4.61}
# Table order: the config's (the paper's) order of networks and tasks.
NETWORK_ORDER = NETWORKS
TASK_ORDER = TASKS
# Fig. 3 table, 6D rows (poses from PRISM-DP with FoundationPose).
PAPER_SUCCESS_6D = {
    "unet": {"lift": 0.48, "can": 0.42, "stack": 0.20, "square": 0.46, "mug": 0.42},
    "transformer": {"lift": 0.12, "can": 0.44, "stack": 0.60, "square": 0.54, "mug": 0.30},
    "pgatr": {"lift": 0.0, "can": 0.0, "stack": 0.0, "square": 0.0, "mug": 0.0},
    "hpga_u": {"lift": 0.96, "can": 0.90, "stack": 0.96, "square": 0.78, "mug": 0.68},
    "hpga_t": {"lift": 0.98, "can": 0.92, "stack": 0.84, "square": 0.68, "mug": 0.60},
}
PAPER_MET_6D = {"unet": 3.08, "transformer": 3.49, "pgatr": 23.75, "hpga_u": 4.42, "hpga_t": 4.66}
# Fig. 4 table, Stack, mean ± std over 5 trials of 50 rollouts: (codec, denoiser) -> (mean, std).
PAPER_ABLATION = {
    ("mlp", "unet"): (0.24, 0.06),
    ("trans", "unet"): (0.26, 0.04),
    ("pgatr", "unet"): (0.96, 0.02),
    ("mlp", "transformer"): (0.58, 0.04),
    ("trans", "transformer"): (0.62, 0.04),
    ("pgatr", "transformer"): (0.88, 0.05),
}
# (codec, denoiser) of each ablation network; the P-GATr codec is hPGA-DP itself.
CODEC_NETWORKS = {
    ("mlp", "unet"): "mlp_u",
    ("trans", "unet"): "trans_u",
    ("pgatr", "unet"): "hpga_u",
    ("mlp", "transformer"): "mlp_t",
    ("trans", "transformer"): "trans_t",
    ("pgatr", "transformer"): "hpga_t",
}
NETWORK_LABEL = {
    "unet": "U-Net",
    "transformer": "Trans.",
    "pgatr": "P-GATr",
    "hpga_u": "hPGA-U",
    "hpga_t": "hPGA-T",
    "mlp_u": "MLP / U-Net",
    "mlp_t": "MLP / Trans.",
    "trans_u": "Trans. / U-Net",
    "trans_t": "Trans. / Trans.",
}
CONDITION_LABEL = {"state": "State", "6d": "6D"}
PAPER_ETA_TEXT = (
    "Paper (Fig. 4, a plot without numbers): 12 values of η per model, 5 trials each; hPGA-U "
    "performs well for η ∈ [0.05, 0.75], hPGA-T for η ∈ [0.05, 0.95]."
)
PAPER_CURVE_TEXT = (
    "Paper (Fig. 3, a plot without numbers): on Stack, hPGA-U and hPGA-T reach high success "
    "within about 30 epochs; the U-Net and Transformer baselines need roughly three times as many."
)


def paper_success(network: str, condition: str, task: str) -> float | None:
    table = PAPER_SUCCESS if condition == "state" else PAPER_SUCCESS_6D
    return table.get(network, {}).get(task)


def paper_met(network: str, condition: str) -> float | None:
    return (PAPER_MET if condition == "state" else PAPER_MET_6D).get(network)


def ordered(items, order) -> list:
    """``items`` without repeats, sorted by their place in ``order`` (``NETWORK_ORDER``,
    ``TASK_ORDER``, ...); items not in it come last, by name."""
    vals = list(dict.fromkeys(items))
    return sorted(vals, key=lambda v: (order.index(v) if v in order else len(order), str(v)))
