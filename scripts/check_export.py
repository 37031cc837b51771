"""Loss of an exported policy on a data batch under each backend (same batch, same noise).

    python3 scripts/check_export.py EXPORT_DIR DATA.hdf5 [--backends reference,triton] [--n 256]

A model trained under one backend must score the same under the others; a gap means a kernel
(or a cache of derived weights) differs from the reference. Exits 1 when the losses differ by
more than --rtol (default 2 %, loose enough for TF32/bf16 weights).
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import torch

import hpga_fast
from hpga_fast.cli import UserError
from hpga_fast.config import from_dict
from hpga_fast.policy.policy import load_policy
from hpga_fast.train import load_training_tensors


def _fail(msg: str) -> None:
    sys.stderr.write(f"check_export: {msg}\n")
    raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("export", help="an export folder (config.json + weights)")
    p.add_argument("data", help="the task's demo file (hdf5)")
    p.add_argument("--backends", default="reference,triton", help="comma list, >= 2")
    p.add_argument("--n", type=int, default=256, help="samples in the batch")
    p.add_argument("--rtol", type=float, default=0.02, help="largest relative loss gap")
    a = p.parse_args(argv)
    backends = [b for b in a.backends.split(",") if b]
    from hpga_fast.ops import BACKENDS

    for b in backends:
        if b not in BACKENDS:
            _fail(f"unknown backend {b!r} in --backends (one of {', '.join(BACKENDS)})")
    if len(backends) < 2:
        _fail(f"--backends needs at least two to compare, got {a.backends!r}")
    if a.n < 1 or not a.rtol >= 0:
        _fail(f"--n must be >= 1 and --rtol >= 0, got {a.n} and {a.rtol}")
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    if not Path(a.data).is_file():
        _fail(f"data file {a.data!r} not found")
    try:
        pol = load_policy(a.export, dev)
        cfg = from_dict({"data": {"path": a.data, "synthetic": False}},
                        base=copy.deepcopy(pol.cfg))  # fmt: skip
        data, _ = load_training_tensors(cfg)
    except (FileNotFoundError, ValueError, UserError) as e:  # names the file
        _fail(" ".join(str(e).split()))
    idx = torch.randint(
        0, data["eef_pos"].shape[0], (a.n,), generator=torch.Generator().manual_seed(0)
    )
    batch = {k: v[idx].to(dev) for k, v in data.items()}
    losses = {}
    for b in backends:
        g = torch.Generator(device=dev).manual_seed(1)
        with hpga_fast.backend(b), torch.no_grad():
            _, terms = pol.compute_loss(batch, generator=g, return_terms=True)
        losses[b] = {k: round(float(v), 6) for k, v in terms.items()}
        print(f"check_export {cfg.task} {cfg.network} backend={b}: {losses[b]}")
    vals = [v["loss"] for v in losses.values()]
    gap = (max(vals) - min(vals)) / max(min(vals), 1e-12)
    print(f"check_export relative loss gap {gap:.3g} ({'ok' if gap <= a.rtol else 'MISMATCH'})")
    return 0 if gap <= a.rtol else 1


if __name__ == "__main__":
    sys.exit(main())
