"""Open-loop fit of exported policies: sampled action chunks against the demos' own, no simulator.

For the frames the chunk is executed on (``[H_o - 1, H_o - 1 + H_a)``) it prints the mean position
error (env units, m), gripper error and rotation angle (degrees) between the sampled actions and
the demonstrated ones, for a fixed random set of training frames and a fixed sampler seed. It
separates "the model predicts the demonstrated actions less precisely" from closed-loop effects
when two networks score differently in rollouts. ``--no-decoder`` also reads an hPGA-DP
denoiser's final latent directly as action tokens (skipping the P-GATr action decoder).

    python scripts/open_loop_fit.py --data data/stack.hdf5 EXPORT_DIR... [--frames 96] [--out F]

``--out F`` also writes the errors as JSON (one entry per export and variant).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import sys

import torch

from hpga_fast.atomic import atomic_write
from hpga_fast.config import from_dict
from hpga_fast.policy.policy import load_policy
from hpga_fast.train import load_training_tensors

log = logging.getLogger("open_loop_fit")


def chunk_errors(out: dict, batch: dict) -> dict[str, float]:
    """Mean per-step errors over the executed slice of the chunk."""
    s, e = out["start"], out["end"]
    res = {
        k: (out[k][:, s:e] - batch[k][:, s:e]).norm(dim=-1).mean().item()
        for k in ("action_pos", "action_grip")
    }
    q, r = out["action_quat"][:, s:e], batch["action_quat"][:, s:e]
    r = r * torch.where((q * r).sum(-1, keepdim=True) < 0, -1.0, 1.0)  # q and -q: one rotation
    # rotation angle = 2 x the 4-D angle between the unit quaternions; atan2 stays exact near 0
    ang = 4 * torch.atan2((q - r).norm(dim=-1), (q + r).norm(dim=-1))
    res["rot_deg"] = torch.rad2deg(ang).mean().item()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("exports", nargs="+", metavar="EXPORT_DIR")
    ap.add_argument("--data", required=True, help="the task's hdf5 (the training demos)")
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--steps", type=int, default=20, help="DDPM steps (strided)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-decoder", action="store_true")
    ap.add_argument("--out", help="also write the errors here as JSON")
    ap.add_argument("--device", default="cpu", help="where the policy samples (cpu, cuda)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if a.frames < 1:
        raise SystemExit(f"--frames must be >= 1, got {a.frames}")
    batch = None
    rows = []
    for ex in a.exports:
        policy = load_policy(ex, a.device)
        if batch is None:  # the frames come from the first export's task and horizons
            cfg = from_dict({"data": {"path": a.data}}, base=copy.deepcopy(policy.cfg))
            data, _ = load_training_tensors(cfg)
            g = torch.Generator().manual_seed(a.seed)
            idx = torch.randperm(data["eef_pos"].shape[0], generator=g)[: a.frames]
            batch = {k: v[idx].to(a.device) for k, v in data.items()}
        variants = [("", policy.decoder)]
        if a.no_decoder and policy.decoder is not None:
            variants.append((" (no decoder)", None))
        for tag, dec in variants:
            policy.decoder = dec
            with torch.no_grad():
                out = policy.predict_action(
                    # the sampling generator lives where the policy samples (a CPU one fails
                    # on CUDA: "Expected a 'cuda' device type for generator")
                    batch, generator=torch.Generator(a.device).manual_seed(a.seed + 1),
                    sampler="ddpm",
                    num_inference_steps=a.steps,
                )  # fmt: skip
            err = chunk_errors(out, batch)
            rows.append({"export": ex, "decoder": dec is not None, "frames": len(idx),
                         "ddpm_steps": a.steps, **err})  # fmt: skip
            log.info(
                "%s%s: position %.4f m, gripper %.4f, rotation %.2f deg (%d frames, DDPM-%d)",
                ex, tag, err["action_pos"], err["action_grip"], err["rot_deg"], len(idx), a.steps,
            )  # fmt: skip
    if a.out:
        atomic_write(a.out, json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
