"""Evaluate an exported policy in simulation.

``python -m hpga_fast.eval --checkpoint=DIR --rollouts=50 --out=FILE.json``

``DIR`` is an export folder (``config.yaml``, ``policy.json``, safetensors shards) or a run folder
holding ``export/``. Other flags: ``--workers=N`` (rollout processes), ``--seed0=S`` (first
rollout seed offset; rollout seeds are disjoint from demo seeds), ``--max_steps=T`` (default: the
task's), ``--sampler=ddim|ddpm``, ``--steps=K`` (inference steps),
``--spacing=leading|trailing`` (timesteps of a short chain), ``--batch=K`` (episodes a worker
runs side by side with one batched policy call; default ``eval.batch``), ``--task=NAME``
(override), ``--device=cpu|cuda`` (where each worker runs the policy; default cpu).

The JSON holds ``success_rate``, per-seed ``outcomes``, episode ``lengths`` and timing, as
returned by :func:`hpga_fast.envs.rollout.evaluate`, plus the policy's provenance.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["PolicyFactory", "RolloutPolicy", "run_rollouts", "resolve_export_dir", "main"]

log = logging.getLogger("hpga_fast.eval")
_OBS_KEYS = ("eef_pos", "eef_quat", "gripper", "obj_pos", "obj_quat", "scalars")


def resolve_export_dir(path: str | Path) -> Path:
    p = Path(path)
    if (p / "policy.json").exists():
        return p
    if (p / "export" / "policy.json").exists():
        return p / "export"
    raise FileNotFoundError(f"no exported policy (policy.json) in {str(p)!r} or its export/")


class RolloutPolicy:
    """Receding-horizon controller around a :class:`DiffusionPolicy` (batch of one env).

    ``act(obs_history)`` takes the per-step observation dicts of the episode so far (the
    :func:`hpga_fast.envs.extract_obs` format), stacks the last H_o (repeating the first while
    the episode is shorter), samples a chunk and returns its executable part — H_a absolute
    OSC_POSE actions ``(H_a, 7)``.
    """

    def __init__(
        self,
        export_dir: str | Path,
        device: str = "cpu",
        sampler: str | None = None,
        steps: int | None = None,
        threads: int | None = 1,
        seed: int = 0,
        spacing: str | None = None,
    ) -> None:
        from hpga_fast.policy.export import load_policy

        if threads:
            # rollout workers share the machine's cores: one thread each avoids oversubscription
            torch.set_num_threads(threads)
        self.policy = load_policy(export_dir, device)
        self.device = torch.device(device)
        self.sampler, self.steps, self.spacing = sampler, steps, spacing
        self.h_o = self.policy.h_o
        self.seed = seed
        self.gen = torch.Generator(device=self.device).manual_seed(seed)

    def reset(self) -> None:
        pass

    def _stack(self, obs_history: list[dict]) -> dict[str, torch.Tensor]:
        hist = list(obs_history[-self.h_o :])
        while len(hist) < self.h_o:
            hist.insert(0, hist[0])
        return {
            k: torch.as_tensor(
                np.stack([np.asarray(o[k], dtype=np.float32) for o in hist]), device=self.device
            ).unsqueeze(0)
            for k in _OBS_KEYS
        }

    def act(self, obs_history: list[dict]) -> np.ndarray:
        return self.act_batch([obs_history])[0]

    @torch.no_grad()
    def act_batch(self, histories: list[list[dict]]) -> list[np.ndarray]:
        """One denoising run for several episodes: their executable chunks ``(H_a, 7)`` each."""
        from hpga_fast.envs.geometry import pose_to_action

        stacks = [self._stack(h) for h in histories]
        obs = {k: torch.cat([st[k] for st in stacks]) for k in _OBS_KEYS}
        out = self.policy.predict_action(
            obs,
            generator=self.gen,
            sampler=self.sampler,
            num_inference_steps=self.steps,
            spacing=self.spacing,
        )
        s, e = out["start"], out["end"]
        pos = out["action_pos"][:, s:e].double().cpu().numpy()
        quat = out["action_quat"][:, s:e].double().cpu().numpy()
        grip = np.clip(out["action_grip"][:, s:e].double().cpu().numpy(), -1.0, 1.0)
        return [pose_to_action(pos[i], quat[i], grip[i]) for i in range(len(histories))]


@dataclass(frozen=True)
class PolicyFactory:
    """Picklable zero-argument factory of :class:`RolloutPolicy` for rollout worker processes."""

    export_dir: str
    device: str = "cpu"
    sampler: str | None = None
    steps: int | None = None
    threads: int | None = 1
    spacing: str | None = None

    def __call__(self) -> RolloutPolicy:
        return RolloutPolicy(
            self.export_dir,
            self.device,
            self.sampler,
            self.steps,
            self.threads,
            spacing=self.spacing,
        )


def run_rollouts(
    export_dir: str | Path,
    cfg: Any = None,
    rollouts: int | None = None,
    workers: int | None = None,
    seed0: int | None = None,
    max_steps: int | None = None,
    sampler: str | None = None,
    steps: int | None = None,
    task: str | None = None,
    spacing: str | None = None,
    batch: int | None = None,
    device: str = "cpu",
) -> dict:
    """Roll the exported policy out; returns the evaluate() result plus provenance and timing.

    ``device="cuda"`` runs each worker's policy on the GPU (workers are spawned, each with its
    own CUDA context), which on a GPU host takes the denoising loop off the CPU cores that step
    the simulators. Under ``data.condition=6d`` the rollouts see estimated object poses
    (:class:`hpga_fast.envs.noise.PoseNoise`, seeded per episode), as the policy did in training.
    """
    import yaml

    from hpga_fast.config import from_dict
    from hpga_fast.envs.noise import PoseNoiseConfig
    from hpga_fast.envs.rollout import evaluate
    from hpga_fast.policy.schedule import check_spacing

    export_dir = resolve_export_dir(export_dir)
    if cfg is None:
        cfg = from_dict(yaml.safe_load((export_dir / "config.yaml").read_text()))
    ev = cfg.eval
    n = rollouts or ev.rollouts
    if spacing is not None:
        check_spacing(spacing)  # before the workers start, not inside each of them
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    factory = PolicyFactory(str(export_dir), device, sampler, steps, spacing=spacing)
    condition = cfg.data.condition
    obs_wrapper = PoseNoiseConfig() if condition == "6d" else None
    t0 = time.perf_counter()
    log.info("evaluating %s: %d rollouts on %s", export_dir, n, task or cfg.task)
    res = evaluate(
        task or cfg.task,
        factory,
        n_rollouts=n,
        seed0=ev.seed0 if seed0 is None else seed0,
        workers=workers or ev.workers,
        max_steps=max_steps if max_steps is not None else ev.max_steps,
        batch=batch or ev.batch,
        obs_wrapper=obs_wrapper,
    )
    res = dict(res)
    res.setdefault("wall_s", time.perf_counter() - t0)
    meta = json.loads((export_dir / "policy.json").read_text())
    res["policy"] = {
        "export_dir": str(export_dir),
        "network": cfg.network,
        "task": task or cfg.task,
        "epoch": meta.get("epoch"),
        "sampler": sampler or cfg.diffusion.sampler,
        "inference_steps": steps or cfg.diffusion.num_inference_steps,
        "timestep_spacing": spacing or cfg.diffusion.timestep_spacing,
        "condition": condition,
        "device": device,
    }
    log.info("success rate %.3f over %d rollouts (%.1f s)", res["success_rate"], n, res["wall_s"])
    return _jsonable(res)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    import yaml

    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        sys.stdout.write(__doc__)
        return 0
    known = {
        "checkpoint",
        "rollouts",
        "out",
        "workers",
        "seed0",
        "max_steps",
        "sampler",
        "steps",
        "task",
        "spacing",
        "batch",
        "device",
    }
    args: dict[str, Any] = {}
    for a in argv:
        key, sep, val = a.lstrip("-").partition("=")
        if not a.startswith("--") or not sep:
            log.error("arguments look like --key=value, got %r", a)
            return 2
        if key not in known:
            log.error("unknown flag %r (valid: %s)", key, sorted(known))
            return 2
        args[key] = yaml.safe_load(val) if key not in ("checkpoint", "out", "device") else val
    if "checkpoint" not in args:
        log.error("--checkpoint=DIR is required")
        return 2
    res = run_rollouts(
        args["checkpoint"],
        rollouts=args.get("rollouts"),
        workers=args.get("workers"),
        seed0=args.get("seed0"),
        max_steps=args.get("max_steps"),
        sampler=args.get("sampler"),
        steps=args.get("steps"),
        task=args.get("task"),
        spacing=args.get("spacing"),
        batch=args.get("batch"),
        device=args.get("device", "cpu"),
    )
    text = json.dumps(res, indent=2)
    if "out" in args:
        out = Path(args["out"])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        log.info("wrote %s", out)
    else:
        sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
