"""Open-loop fit: sampled action chunks against the demos' own, no simulator.

``python -m hpga_fast.eval --checkpoint=DIR --open-loop [--frames=96] [--steps=20]
[--data=FILE.hdf5] [--device=cuda] [--out=FILE.json]``

For a fixed random set of training frames (``--frames``, drawn with ``--seed0``) and a fixed
sampler seed, the policy samples one chunk per frame; over the executed slice of the chunk
(``[H_o - 1, H_o - 1 + H_a)``) the result holds the mean position error (env units, m), gripper
error and rotation angle (degrees) against the demonstrated actions. It separates "the model
predicts the demonstrated actions less precisely" from closed-loop effects when two networks
score differently in rollouts. A policy with a P-GATr action decoder is also read without it
(``no_decoder``: the denoiser's final latent taken directly as action tokens).

The demos are the run's own (``data.path`` of the export's config, or synthetic data where the
run trained on it) unless ``--data`` names another file; the experiment runner records the
result as the ``open_loop`` column of every cell.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import torch

__all__ = ["OPEN_LOOP_FRAMES", "OPEN_LOOP_STEPS", "chunk_errors", "open_loop_fit"]

log = logging.getLogger("hpga_fast.openloop")

OPEN_LOOP_FRAMES = 96  # training frames scored (the fixed set of earlier comparisons)
OPEN_LOOP_STEPS = 20  # DDPM steps (strided): the ranking of 100 steps at a fifth of the cost


def chunk_errors(out: dict, batch: dict) -> dict[str, float]:
    """Mean per-step errors over the executed slice ``[out["start"], out["end"])``.

    Parameters
    ----------
    out : dict
        ``predict_action``'s result: ``action_pos (B, H_p, 3)``, ``action_grip (B, H_p, 1)``,
        ``action_quat (B, H_p, 4)`` (unit, xyzw) and the slice bounds ``start``/``end``.
    batch : dict
        The demonstrated actions, same keys and shapes.

    Returns
    -------
    dict
        ``action_pos`` (mean L2, m), ``action_grip`` (mean abs), ``rot_deg`` (mean angle).
    """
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


def _export_dir(path: str | Path) -> Path:
    """``path`` when it is an export folder, else a run folder's ``export/`` when it has one
    (as eval's ``--checkpoint``; this module does not import eval, which imports it)."""
    from hpga_fast.policy.export import is_export_dir

    p = Path(path)
    return p / "export" if not is_export_dir(p) and is_export_dir(p / "export") else p


def _frames(cfg, data_path: str | None, frames: int, seed: int, device: str) -> dict:
    from hpga_fast.cli import UserError
    from hpga_fast.config import from_dict
    from hpga_fast.train.data import load_training_tensors

    if data_path is not None:
        cfg = from_dict({"data": {"path": data_path, "synthetic": False}}, base=copy.deepcopy(cfg))
    if not cfg.data.synthetic and not cfg.resolved_data_path().is_file():
        # never generate demos here: the fit scores the run against the demos it trained on
        raise UserError(
            f"open-loop fit: demo file {str(cfg.resolved_data_path())!r} not found (--data=FILE)"
        )
    data, _ = load_training_tensors(cfg)
    g = torch.Generator().manual_seed(seed)  # indices on the CPU, where the tensors are
    idx = torch.randperm(data["eef_pos"].shape[0], generator=g)[:frames]
    return {k: v[idx].to(device) for k, v in data.items()}


def open_loop_fit(
    export_dir: str | Path,
    data_path: str | None = None,
    frames: int = OPEN_LOOP_FRAMES,
    sampler: str = "ddpm",
    steps: int = OPEN_LOOP_STEPS,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, Any]:
    """Score an export's sampled chunks against its demos (see the module docstring).

    Returns
    -------
    dict
        ``action_pos``, ``action_grip``, ``rot_deg`` (:func:`chunk_errors`), ``frames`` scored,
        ``sampler``, ``steps``, ``seed``, ``data`` and, for a policy with an action decoder,
        ``no_decoder`` (the same three errors without it).
    """
    from hpga_fast import ops
    from hpga_fast.policy.policy import load_policy

    export_dir = _export_dir(export_dir)
    policy = load_policy(export_dir, device)
    batch = _frames(policy.cfg, data_path, frames, seed, device)
    res: dict[str, Any] = {
        "export_dir": str(export_dir),
        "data": data_path or ("synthetic" if policy.cfg.data.synthetic else policy.cfg.data.path),
        "frames": int(batch["eef_pos"].shape[0]),
        "sampler": sampler,
        "steps": steps,
        "seed": seed,
        "device": device,
    }
    decoder = policy.decoder
    for tag, dec in (("", decoder), ("no_decoder", None)):
        if tag and decoder is None:
            continue
        policy.decoder = dec
        with torch.no_grad(), ops.fused_blocks(policy.cfg.train.fused_blocks):
            out = policy.predict_action(
                # the generator lives where the policy samples (a CPU one fails on CUDA:
                # "Expected a 'cuda' device type for generator")
                batch,
                generator=torch.Generator(device).manual_seed(seed + 1),
                sampler=sampler,
                num_inference_steps=steps,
            )
        err = chunk_errors(out, batch)
        if tag:
            res[tag] = err
        else:
            res.update(err)
        log.info(
            "%s%s: position %.4f m, gripper %.4f, rotation %.2f deg (%d frames, %s-%d)",
            export_dir, f" ({tag})" if tag else "", err["action_pos"], err["action_grip"],
            err["rot_deg"], res["frames"], sampler.upper(), steps,
        )  # fmt: skip
    policy.decoder = decoder
    return res


# eval.py's flags that open-loop mode reads; any other one given with --open-loop is refused
_OPEN_LOOP_FLAGS = {"checkpoint", "out", "open_loop", "frames", "data", "sampler", "steps",
                    "seed0", "device"}  # fmt: skip


def run_from_eval_flags(args: dict[str, Any]) -> dict[str, Any]:
    """``python -m hpga_fast.eval --open-loop``: check the flags (one-line errors), then fit.

    ``args`` are eval's given flags; ``--seed0`` picks the frames (default 0), ``--steps`` and
    ``--sampler`` the chain (default DDPM-20), ``--frames`` how many (default 96).
    """
    from hpga_fast.cli import UserError, check_writable_file
    from hpga_fast.policy.export import read_config, read_meta

    extra = sorted(k for k in args if k not in _OPEN_LOOP_FLAGS)
    if extra:
        raise UserError(f"--{extra[0]} does not apply to --open-loop (no rollouts run)")
    try:
        export_dir = _export_dir(args["checkpoint"])
        cfg = read_config(export_dir, read_meta(export_dir))
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from None
    for key, lo, hi in (("frames", 1, None), ("steps", 1, cfg.diffusion.num_train_steps),
                        ("seed0", 0, None)):  # fmt: skip
        v = args.get(key)
        ok = v is None or (isinstance(v, int) and not isinstance(v, bool) and v >= lo
                           and (hi is None or v <= hi))  # fmt: skip
        if not ok:
            want = f"an int >= {lo}" + (f" and <= {hi} (num_train_steps)" if hi else "")
            raise UserError(f"invalid value {v!r} for --{key}: expected {want}")
    if args.get("sampler") not in (None, "ddpm", "ddim"):
        raise UserError(f"invalid value {args['sampler']!r} for --sampler: expected ddpm or ddim")
    device = args.get("device", "cpu")
    if device not in ("cpu", "cuda"):
        raise UserError(f"invalid value {device!r} for --device: expected cpu or cuda")
    data = args.get("data")
    if data is not None and not Path(data).is_file():
        raise UserError(f"--data {data!r}: no such file")
    if "out" in args:
        check_writable_file(args["out"], "--out")
    return open_loop_fit(
        export_dir,
        data_path=data,
        frames=args.get("frames", OPEN_LOOP_FRAMES),
        sampler=args.get("sampler", "ddpm"),
        steps=args.get("steps", OPEN_LOOP_STEPS),
        seed=args.get("seed0", 0),
        device=device,
    )
