"""Rough GPU and CPU time of a cell, for ``--dry-run`` planning. Estimates, not measurements.

GPU: epochs × s/epoch. Where ``profiling/README.md`` ("Paper-size training runs", H100 80GB
HBM3, 2026-12-15: captured step ``train.cuda_graph=true``, TF32, paper presets, 200 demos) has
the measured MET of a (task, network), that is used (mean over the run's epochs, first epoch's
JIT and capture included). Otherwise: steps per epoch of the task × the network's captured step
on Stack (same README, "Training step and MET per network": H100, 2026-12-15, tree 6d1571e,
``profiling/results/model-h100.json``), with tasks
whose steps per epoch were never measured assumed at Stack's 80 (Mug's 300 demos: 120) and the
ablation codecs assumed at their denoiser's step.

CPU: rollouts × core-seconds per rollout (policy + simulation, summed over episodes, divided by
the rollout count) of the 50-rollout DDPM-100 evaluations of those runs (2-core CPU host,
``profiling/results/runs/h100-*-graph/eval.json``), the policy part scaled by the inference
steps used / 100. Networks or tasks without a measurement take the mean of the measured ones of
the task (or of Stack). Only paper presets are estimated; others return None.
"""

from __future__ import annotations

__all__ = ["estimate_cell", "ESTIMATE_BASIS"]

# s/epoch measured: profiling/README.md "Paper-size training runs" (H100, captured, TF32).
MEASURED_MET_S = {
    ("lift", "unet"): 0.259,
    ("lift", "hpga_u"): 0.520,
    ("stack", "unet"): 0.629,
    ("stack", "hpga_u"): 2.273,
}
# Measured optimizer steps per epoch (batch 256): results/runs/h100-*-unet-graph/summary.json.
STEPS_PER_EPOCH = {"lift": 34, "stack": 80}
ASSUMED_STEPS_PER_EPOCH = {"can": 80, "square": 80, "mug": 120}
# Captured training step on Stack, ms (H100, 2026-12-15, profiling/results/model-h100.json).
STEP_MS = {"unet": 7.51, "hpga_u": 13.46, "transformer": 15.53, "hpga_t": 21.80, "pgatr": 92.30}
_DENOISER = {"mlp_u": "unet", "trans_u": "unet", "mlp_t": "transformer", "trans_t": "transformer"}
# CPU core-seconds per rollout at DDPM-100: (policy, simulation), from the eval.json files.
EVAL_CORE_S = {
    ("lift", "unet"): (11.31, 0.79),
    ("lift", "hpga_u"): (18.72, 1.30),
    ("stack", "unet"): (25.86, 2.11),
    ("stack", "hpga_u"): (30.21, 2.82),
}
ESTIMATE_BASIS = (
    "estimates, not measurements: GPU from the H100 MET and captured-step tables in "
    "profiling/README.md (train.cuda_graph=true, TF32); CPU = rollout core-seconds from the "
    "2-core host's DDPM-100 evaluations (divide by the rollout workers for wall time)"
)


def _epoch_s(task: str, network: str) -> float:
    if (task, network) in MEASURED_MET_S:
        return MEASURED_MET_S[(task, network)]
    steps = STEPS_PER_EPOCH.get(task) or ASSUMED_STEPS_PER_EPOCH[task]
    ms = STEP_MS[_DENOISER.get(network, network)]
    return steps * ms / 1000.0


def _rollout_core_s(task: str, network: str, inference_steps: int) -> float:
    if (task, network) in EVAL_CORE_S:
        pol, sim = EVAL_CORE_S[(task, network)]
    else:
        same = [v for (t, _), v in EVAL_CORE_S.items() if t == task] or [
            v for (t, _), v in EVAL_CORE_S.items() if t == "stack"
        ]
        pol = sum(v[0] for v in same) / len(same)
        sim = sum(v[1] for v in same) / len(same)
    return pol * inference_steps / 100.0 + sim


def estimate_cell(
    task: str,
    network: str,
    epochs: int,
    epochs_done: int,
    evals: list[tuple[int, int]],
    paper_preset: bool,
) -> tuple[float, float] | None:
    """(GPU seconds, CPU core-seconds) still to spend on a cell, or None (not a paper preset).

    ``evals`` lists (rollouts, inference steps) of each evaluation still to run.
    """
    if not paper_preset:
        return None
    gpu = max(0, epochs - epochs_done) * _epoch_s(task, network)
    cpu = sum(n * _rollout_core_s(task, network, k) for n, k in evals)
    return gpu, cpu
