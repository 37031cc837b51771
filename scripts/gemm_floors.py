"""Multiply-adds of the GEMMs in one training step of each network, and the time they need at a
given tensor-core rate: the arithmetic floor under the model profile's step times.

Counts, on the CPU, what one forward of ``policy.compute_loss`` (paper preset, the task's data)
sends through the P-GATr layers, as the triton backend runs them:

- equi-linear layers: the folded GEMM ``rows × (16·in_mv + in_s) × (16·out_mv + out_s)``;
- the bilinear's projection: the same with its 4h projection channels (gp and join epilogues
  are not GEMMs and are not counted);
- attention: ``QKᵀ`` and ``AV`` per head, ``items² × head width`` each (head width: 16 per
  multivector channel + scalars; the distance-aware features are not counted);

and everything else (U-Net convolutions, Transformer, MLPs) through torch's FlopCounterMode.
The backward of a GEMM costs two GEMMs of the same size, so fwd+bwd = 3 × forward. Diagnostic
only: it counts, it times nothing.

    python scripts/gemm_floors.py --networks unet,hpga_u,pgatr --tflops 495
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys

os.environ.setdefault("HPGA_BACKEND", "reference")

import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from hpga_fast.nn.layers import EquiLinear, GeometricAttention, GeometricBilinear, PGATr  # noqa: E402


def _rows(x: torch.Tensor, trailing: int) -> int:
    n = 1
    for d in x.shape[:-trailing]:
        n *= d
    return n


def _linear_macs(rows: int, in_mv: int, in_s: int, out_mv: int, out_s: int) -> int:
    return rows * (16 * in_mv + in_s) * (16 * out_mv + out_s)


def count_step(policy: torch.nn.Module, batch: dict, generator=None) -> dict:
    """Forward multiply-adds of one ``compute_loss``: P-GATr GEMMs by kind, and the rest."""
    macs: collections.Counter[str] = collections.Counter()
    hooks = []

    def lin_hook(mod: EquiLinear, args, _out):
        mv = args[0]
        macs["equi_linear"] += _linear_macs(
            _rows(mv, 2), mod.in_mv_channels, mod.in_s_channels or 0,
            mod.out_mv_channels, mod.out_s_channels or 0,
        )  # fmt: skip

    def bil_hook(mod: GeometricBilinear, args, _out):
        p = mod.proj
        mv = args[0]
        macs["bilinear_proj"] += _linear_macs(
            _rows(mv, 2), p.in_mv_channels, p.in_s_channels or 0, p.out_mv_channels, 0
        )

    def attn_hook(mod: GeometricAttention, args, _out):
        mv = args[0]  # (..., N, C, 16)
        n = mv.shape[-3]
        seqs = _rows(mv, 3)
        width = 16 * mod.hmv + (mod.hs or 0)  # per head
        macs["attention"] += 2 * seqs * mod.num_heads * n * n * width

    for m in policy.modules():
        if isinstance(m, EquiLinear):
            hooks.append(m.register_forward_hook(lin_hook))
        elif isinstance(m, GeometricBilinear):
            hooks.append(m.register_forward_hook(bil_hook))
        elif isinstance(m, GeometricAttention):
            hooks.append(m.register_forward_hook(attn_hook))
    # (the bilinear's projection is not called through its EquiLinear.forward: one fused op)
    flops = FlopCounterMode(display=False)
    # FlopCounterMode's counts inside the P-GATr modules are the reference ops' einsums, not the
    # triton GEMMs the hooks above count: what it sees inside the outermost of them is taken out
    depth, before = [0], [0]

    def pre(_m, _a):
        if depth[0] == 0:
            before[0] = flops.get_total_flops()
        depth[0] += 1

    def post(_m, _a, _o):
        depth[0] -= 1
        if depth[0] == 0:
            macs["_pgatr_counted_by_torch"] += (flops.get_total_flops() - before[0]) // 2

    for m in policy.modules():
        if isinstance(m, (PGATr, EquiLinear, GeometricBilinear, GeometricAttention)):
            hooks.append(m.register_forward_pre_hook(pre))
            hooks.append(m.register_forward_hook(post))
    try:
        with torch.no_grad(), flops:
            policy.compute_loss(batch, generator=generator)
    finally:
        for h in hooks:
            h.remove()
    total_torch = flops.get_total_flops() // 2
    out = {k: int(v) for k, v in macs.items() if not k.startswith("_")}
    out["other"] = int(total_torch - macs["_pgatr_counted_by_torch"])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="stack")
    p.add_argument("--networks", default="unet,hpga_u,pgatr")
    p.add_argument("--data-path", default=None, help="default: the preset's data.path")
    p.add_argument("--tflops", type=float, default=495.0,
                   help="tensor-core rate for the floor (H100 SXM dense TF32: 495)")
    p.add_argument("--out", default=None, help="also write the counts as JSON here")
    a = p.parse_args(argv)
    from hpga_fast.profile.model import _make_trainer, build_config
    from hpga_fast.profile.steps import ModelOptions, _gather
    from hpga_fast.train import load_training_tensors

    over = (f"--data.path={a.data_path}",) if a.data_path else ()
    opts = ModelOptions(task=a.task, overrides=over)
    nets = [n for n in a.networks.split(",") if n]
    data, layout = load_training_tensors(build_config(opts, nets[0]))
    result = {"task": a.task, "tflops": a.tflops, "networks": {}}
    import tempfile

    for net in nets:
        cfg = build_config(opts, net)
        cfg.train.device = "cpu"
        with tempfile.TemporaryDirectory() as tmp:
            tr = _make_trainer(cfg, data, layout, tmp)
            idx = torch.arange(min(tr.batch_size, tr.n))
            tr.policy.train()
            counts = count_step(tr.policy, _gather(tr, idx), tr.gen)
        fwd = sum(counts.values())
        floor_ms = 3 * 2 * fwd / (a.tflops * 1e12) * 1e3
        result["networks"][net] = {
            "batch": int(idx.numel()), "forward_macs": counts, "fwd_bwd_gmac": 3 * fwd / 1e9,
            "floor_ms": floor_ms,
        }  # fmt: skip
        parts = ", ".join(f"{k} {3 * v / 1e9:.1f}" for k, v in sorted(counts.items()))
        print(f"{net}: batch {idx.numel()}, fwd+bwd GEMM {3 * fwd / 1e9:.1f} GMAC ({parts}); "
              f"floor at {a.tflops:g} TFLOP/s: {floor_ms:.2f} ms")  # fmt: skip
    if a.out:
        import pathlib

        from hpga_fast.atomic import atomic_write

        atomic_write(pathlib.Path(a.out), json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
