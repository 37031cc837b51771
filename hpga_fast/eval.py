"""Evaluate an exported policy in simulation.

``python -m hpga_fast.eval --checkpoint=DIR --rollouts=50 --out=FILE.json``

``DIR`` is an export folder (``config.json`` + ``model.safetensors``, or the older
``config.yaml`` + ``policy.json`` + shards) or a run folder holding ``export/``. Other flags:
``--workers=N`` (rollout processes), ``--seed0=S`` (first rollout seed offset; rollout seeds
are disjoint from demo seeds), ``--max_steps=T`` (default: the task's), ``--sampler=ddim|ddpm``,
``--steps=K`` (inference steps),
``--spacing=leading|trailing`` (timesteps of a short chain), ``--batch=K`` (episodes a worker
runs side by side with one batched policy call; default ``eval.batch``), ``--task=NAME``
(override), ``--device=cpu|cuda`` (where each worker runs the policy; default cpu),
``--video=N`` (film the first N rollouts: MP4 files ``seed<S>_<success|failure>.mp4`` in
``<out stem>_videos/`` beside ``--out``, see :mod:`hpga_fast.envs.video`; needs ``--out``).
Without ``--video`` nothing needs OpenGL; with it, rendering uses EGL on a GPU host and OSMesa
on a CPU (``MUJOCO_GL`` chooses otherwise), and a missing library is one line naming what to
install, before any rollout.
``--open-loop`` scores sampled chunks against the demos instead, no simulator
(:mod:`hpga_fast.openloop`: ``--frames``, ``--data``, ``--steps``, ``--sampler``, ``--seed0``).

The JSON holds ``success_rate``, per-seed ``outcomes``, episode ``lengths`` and timing, as
returned by :func:`hpga_fast.envs.rollout.evaluate`, plus the policy's provenance.

Every flag, the export (loaded once) and that ``--out`` can be written are checked before the
simulator starts; a mistake is one line and exit code 2. A rollout worker that dies while
working (killed, out of memory, a crash in the simulator) ends the evaluation with one line
naming it and how it ended, exit code 1. A run without an export (killed before it) can be
exported with ``python -m hpga_fast.export --checkpoint=RUN/checkpoint.pt``.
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

from hpga_fast.atomic import atomic_write
from hpga_fast.cli import UserError, check_writable_file, exit_on_sigterm, run_cli

__all__ = ["PolicyFactory", "RolloutPolicy", "run_rollouts", "resolve_export_dir", "main",
           "video_dir_for", "pick_videos"]

log = logging.getLogger("hpga_fast.eval")
_OBS_KEYS = ("eef_pos", "eef_quat", "gripper", "obj_pos", "obj_quat", "scalars")


def resolve_export_dir(path: str | Path) -> Path:
    """``path`` itself when it is an export folder (either layout), else its ``export/``."""
    from hpga_fast.policy.export import is_export_dir

    p = Path(path)
    if is_export_dir(p):
        return p
    if is_export_dir(p / "export"):
        return p / "export"
    ckpt = p if p.suffix == ".pt" else p / "checkpoint.pt"
    hint = ""
    if ckpt.is_file():
        hint = f"; export its checkpoint with: python -m hpga_fast.export --checkpoint={ckpt}"
    raise FileNotFoundError(f"no exported policy (config.json) in {str(p)!r} or its export/{hint}")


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
        from hpga_fast.policy.policy import load_policy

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
        from hpga_fast import ops
        from hpga_fast.envs.geometry import pose_to_action

        stacks = [self._stack(h) for h in histories]
        obs = {k: torch.cat([st[k] for st in stacks]) for k in _OBS_KEYS}
        # the P-GATr kernels the policy was trained with (train.fused_blocks of its config)
        with ops.fused_blocks(self.policy.cfg.train.fused_blocks):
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
    video: int = 0,
    video_dir: str | Path | None = None,
) -> dict:
    """Roll the exported policy out; returns the evaluate() result plus provenance and timing.

    ``video=N`` films the first N rollouts into ``video_dir`` (required then); the result's
    ``video_dir`` names it and each filmed outcome its file (``outcomes[i]["video"]``).

    ``device="cuda"`` runs each worker's policy on the GPU (workers are spawned, each with its
    own CUDA context), which on a GPU host takes the denoising loop off the CPU cores that step
    the simulators; without an explicit ``batch`` a worker then runs its whole share of the
    episodes side by side (at least ``eval.batch``). Under ``data.condition=6d`` the rollouts see
    estimated object poses (:class:`hpga_fast.envs.noise.PoseNoise`, seeded per episode), as the
    policy did in training.
    """
    from hpga_fast.envs.noise import PoseNoiseConfig
    from hpga_fast.envs.rollout import evaluate
    from hpga_fast.policy.export import read_config, read_meta
    from hpga_fast.policy.schedule import check_spacing

    export_dir = resolve_export_dir(export_dir)
    meta = read_meta(export_dir)
    if cfg is None:
        cfg = read_config(export_dir, meta)
    ev = cfg.eval
    n = rollouts or ev.rollouts
    if spacing is not None:
        check_spacing(spacing)  # before the workers start, not inside each of them
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    nw = workers or ev.workers
    if batch is None and device == "cuda":
        # one group per worker: a denoising call on the GPU costs about the same at batch 13 as
        # at 8, and the workers' CUDA contexts time-slice the one card, so fewer, larger calls
        batch = max(ev.batch, -(-n // nw))
    factory = PolicyFactory(str(export_dir), device, sampler, steps, spacing=spacing)
    condition = cfg.data.condition
    obs_wrapper = PoseNoiseConfig() if condition == "6d" else None
    spec = None
    if video:
        from hpga_fast.envs.video import VideoSpec

        if video_dir is None:
            raise ValueError("video needs a video_dir")
        spec = VideoSpec(int(video), str(video_dir))
    t0 = time.perf_counter()
    log.info("evaluating %s: %d rollouts on %s", export_dir, n, task or cfg.task)
    res = evaluate(
        task or cfg.task,
        factory,
        n_rollouts=n,
        seed0=ev.seed0 if seed0 is None else seed0,
        workers=nw,
        max_steps=max_steps if max_steps is not None else ev.max_steps,
        batch=batch or ev.batch,
        obs_wrapper=obs_wrapper,
        **({"video": spec} if spec is not None else {}),
    )
    res = dict(res)
    if spec is not None:
        res["video_dir"] = str(video_dir)
    res.setdefault("wall_s", time.perf_counter() - t0)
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


@dataclass
class EvalArgs:
    """The flags of ``python -m hpga_fast.eval`` (None: the export's ``eval.*`` config)."""

    checkpoint: str | None = None  # required: an export folder, or a run folder with export/
    rollouts: int | None = None  # episodes to roll out; None: eval.rollouts
    out: str | None = None  # JSON result file; None: printed to stdout
    workers: int | None = None  # rollout processes; None: eval.workers
    seed0: int | None = None  # first rollout seed offset (rollout seeds are disjoint from demos)
    max_steps: int | None = None  # steps per episode; None: the task's
    sampler: str | None = None  # ddpm or ddim; None: the policy's
    steps: int | None = None  # inference steps; None: the policy's
    task: str | None = None  # roll out on another task with the same observation layout
    spacing: str | None = None  # timesteps of a short chain: leading or trailing
    # episodes a worker runs side by side with one batched policy call; None: eval.batch
    batch: int | None = None
    device: str = "cpu"  # where each worker runs the policy: cpu or cuda
    video: int | None = None  # film the first N rollouts (MP4s beside --out); None: none
    # sampled chunks against the demos, no simulator (hpga_fast.openloop; DDPM-20 by default)
    open_loop: bool = False
    frames: int | None = None  # --open-loop: training frames scored; None: 96
    data: str | None = None  # --open-loop: the demo file; None: the run's data.path


def video_dir_for(out: str | Path) -> Path:
    """Where the videos of the eval JSON ``out`` go: ``<out stem>_videos/`` beside it."""
    out = Path(out)
    return out.with_name(f"{out.stem}_videos")


def pick_videos(result: str | Path | dict) -> dict[str, Path | None]:
    """One success and one failure video of an evaluation (the lowest seed of each), for a
    report that keeps two videos per cell: ``{"success": path or None, "failure": ...}``.

    ``result``: the JSON file ``eval --out`` or ``train`` wrote (a relative ``video_dir`` is
    relative to it), or a :func:`run_rollouts` result (``video_dir`` as passed to it). Uses
    its ``video_dir`` and the filmed outcomes' ``video`` names; files that are gone count as
    missing.
    """
    if isinstance(result, dict):
        res, base = result, Path(".")
    else:
        res, base = json.loads(Path(result).read_text()), Path(result).parent
    picked: dict[str, Path | None] = {"success": None, "failure": None}
    vdir = res.get("video_dir")
    if vdir is None:
        return picked
    vdir = Path(vdir)
    if not vdir.is_absolute():
        vdir = base / vdir
    for o in sorted(res.get("outcomes", []), key=lambda o: o["seed"]):
        key = "success" if o.get("success") else "failure"
        path = vdir / o["video"] if o.get("video") else None
        if picked[key] is None and path is not None and path.is_file():
            picked[key] = path
    return picked


def _parse(argv: list[str]) -> dict[str, Any]:
    from hpga_fast.flags import parse

    args, _ = parse(argv, EvalArgs)
    given = {k: v for k, v in vars(args).items() if v is not None}
    if "checkpoint" not in given:
        raise UserError("--checkpoint=DIR is required (an export folder or a run folder)")
    return given


def _int_arg(args: dict, key: str, lo: int, hi: int | None = None, why: str = "") -> None:
    v = args.get(key)
    if v is None:
        return
    ok = isinstance(v, int) and not isinstance(v, bool) and v >= lo and (hi is None or v <= hi)
    if not ok:
        want = f"an int >= {lo}" if hi is None else f"an int in [{lo}, {hi}]{why}"
        raise UserError(f"invalid value {v!r} for --{key}: expected {want}")


def _check_args(args: dict[str, Any]):
    """Refuse what would fail later, before any simulator starts; returns (export dir, cfg)."""
    import importlib.util

    from hpga_fast.config import TASKS
    from hpga_fast.policy.policy import load_policy
    from hpga_fast.policy.schedule import SPACINGS
    from hpga_fast.policy.tokens import TokenLayout

    try:
        export_dir = resolve_export_dir(args["checkpoint"])
        policy = load_policy(export_dir)  # small; names a truncated or missing file
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from None
    cfg = policy.cfg
    for key in ("rollouts", "workers", "batch", "max_steps"):
        _int_arg(args, key, 1)
    _int_arg(args, "seed0", 0)
    k_max = cfg.diffusion.num_train_steps
    _int_arg(args, "steps", 1, k_max, f" (the policy's num_train_steps is {k_max})")
    if args.get("sampler") not in (None, "ddpm", "ddim"):
        raise UserError(f"invalid value {args['sampler']!r} for --sampler: expected ddpm or ddim")
    if args.get("device") not in (None, "cpu", "cuda"):
        raise UserError(f"invalid value {args['device']!r} for --device: expected cpu or cuda")
    if args.get("spacing") not in (None, *SPACINGS):
        raise UserError(
            f"invalid value {args['spacing']!r} for --spacing: expected one of {list(SPACINGS)}"
        )
    task = args.get("task")
    if task is not None:
        from hpga_fast.envs.registry import get_task

        if task not in TASKS:
            raise UserError(f"invalid value {task!r} for --task: expected one of {list(TASKS)}")
        spec = get_task(task)
        want = TokenLayout(n_obj=len(spec.objects), n_scalars=len(spec.extra_scalars))
        have = policy.layout
        if (want.n_obj, want.n_scalars) != (have.n_obj, have.n_scalars):
            raise UserError(
                f"--task={task} observes {want.n_obj} object(s) and {want.n_scalars} extra "
                f"scalar(s), but the policy in {str(export_dir)!r} (trained on {cfg.task!r}) "
                f"takes {have.n_obj} and {have.n_scalars}"
            )
    if "out" in args:
        check_writable_file(args["out"], "--out")
    _int_arg(args, "video", 0)
    if args.get("video"):
        if "out" not in args:
            raise UserError("--video needs --out=FILE.json (the videos go beside it)")
        vdir = video_dir_for(args["out"])
        if vdir.exists() and (not vdir.is_dir() or any(vdir.iterdir())):
            raise UserError(f"--video: {str(vdir)!r} exists and is not empty; move it away or "
                            "choose another --out")
    if importlib.util.find_spec("robosuite") is None:
        raise UserError("rollouts need robosuite (pip install -e '.[sim]')")
    return export_dir, cfg


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        from hpga_fast.flags import help_text

        sys.stdout.write(help_text(EvalArgs, __doc__))
        return 0
    exit_on_sigterm()  # rollout workers are ended, as for Ctrl-C
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    from hpga_fast.envs.gl import NO_GL, use_backend

    use_backend(NO_GL)  # before any check imports robosuite; filming workers set their own
    args = _parse(argv)
    if args.pop("open_loop", False):
        from hpga_fast.openloop import run_from_eval_flags

        if args.get("video"):
            raise UserError("--video films rollouts; --open-loop runs none")
        return _write_result(args, run_from_eval_flags(args))
    for k in ("frames", "data"):
        if k in args:
            raise UserError(f"--{k} applies to --open-loop only")
    export_dir, cfg = _check_args(args)
    res = run_rollouts(
        export_dir,
        cfg,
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
        video=args.get("video", 0),
        video_dir=video_dir_for(args["out"]) if args.get("video") else None,
    )
    if args.get("video"):
        res["video_dir"] = video_dir_for(args["out"]).name  # beside the JSON: relative to it
    return _write_result(args, res)


def _write_result(args: dict[str, Any], res: dict) -> int:
    text = json.dumps(res, indent=2)
    if "out" in args:
        out = Path(args["out"])
        atomic_write(out, text)
        log.info("wrote %s", out)
    else:
        sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
