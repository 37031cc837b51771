"""The names every section checks against (networks, tasks, object-pose conditions, the
paper's epochs per task) and the one-line value check of every ``validate``.
"""

from __future__ import annotations

from typing import Any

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


def _check(cond: bool, key: str, value: Any, expect: str) -> None:
    if not cond:
        raise ValueError(f"invalid value {value!r} for '{key}': expected {expect}")
