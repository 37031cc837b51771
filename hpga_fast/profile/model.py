"""Training-step timing: ``python -m hpga_fast.profile model ...``.

Times real training steps of each network (paper presets, the task's real data, batch 256)
and splits every step into encoder / denoiser / decoder forward and backward, the glue in
between (normalisation, noising, loss: ``other_fwd`` / ``other_bwd``) and the optimizer
(grad-norm clip + AdamW + lr schedule)::

    python -m hpga_fast.profile model --task=stack \\
        --networks=unet,transformer,pgatr,hpga_u,hpga_t --backends=reference,compile,triton \\
        [--epochs=1] [--graph] [--compile-step] [--data.path=...] --out=JSON [--readme=FILE]

Timing: CUDA events on GPU, ``perf_counter`` on CPU. Forward regions come from module
forward pre/post hooks, backward regions from ``register_full_backward_pre_hook`` /
``register_full_backward_hook`` on ``policy.encoder``, ``policy.denoiser``,
``policy.decoder``. Each interval between two consecutive marks of a step is charged to the
region opened by the first of them, so the regions sum exactly to the step total. A module
whose inputs need no gradient (the encoder; the baselines' denoiser) gets its full backward
hook called before its backward runs; its backward region then lasts until the next mark.

MET (the paper's definition): per-epoch sum of forward + backward + optimizer time, no
batch gathering, EMA or evaluation; ``met_s`` is the mean over ``--epochs`` full epochs
(``--max-steps`` truncates an epoch for smoke tests; ``met_s`` is then extrapolated from the
mean step and ``met_extrapolated`` is true). A few warm-up steps run first, untimed.

Modes, the same for every network (equal treatment):

``eager`` (always, unless ``--modes`` says otherwise): the trainer's own step, with the split.
``graph`` (``--graph``): the whole step (forward, backward, clip, AdamW) captured as one CUDA
    graph with :class:`hpga_fast.train.captured.CapturedStep` (the trainer's
    ``--train.cuda_graph`` path) and replayed on static batch buffers; the tensor lr of each
    group is refilled from the trainer's schedule before every replay.
    ``diffusion.decode_masked_only`` is switched off (its ``nonzero()`` syncs with the host;
    a fixed number of rows is decoded instead, masked first, the others weighted by zero:
    same loss value; ``decoder_rows`` records how many, see ``diffusion.decode_cap_sigma``).
    The last warm-up step runs under ``torch.cuda.set_sync_debug_mode("error")``; if the step
    still syncs, the run is retried with ``diffusion.active_blades_only=false`` (same work,
    noise on all 48 components) and the entry's ``graph_overrides`` says so. Only the step
    total is timed (no split).
``compile_step`` (``--compile-step``): ``torch.compile(compute_loss, mode="reduce-overhead")``
    with the same loss settings as ``graph``; backward and optimizer stay eager.
``trace`` (``--modes ...,trace``): five eager steps under ``torch.profiler``: kernel launches
    per step, summed kernel time, and the heaviest kernels (torch ops on a CPU). No MET.

Backends change only the P-GATr parts (``pgatr``, ``hpga_u``, ``hpga_t``); ``triton-per-op`` is
the triton backend with the per-op kernels in place of the fused P-GATr blocks (which triton
uses by default where a block fits, ``hpga_kernels.pgatr_block``); every other network
runs once per mode with ``backend: "none"``. Result keys: ``"<network>@<backend>"`` for eager
and ``"<network>@<backend>+<mode>"`` otherwise (``"unet@none"``, ``"hpga_u@triton+graph"``),
all in the one JSON file ``--out`` names (required; ``--merge`` adds to an existing file).
The markdown table is logged, and written into ``--readme FILE`` (block ``model-<card>``)
only when that is given.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from collections.abc import Callable
from typing import Any

import torch

from hpga_fast.profile.common import card_name
from hpga_fast.profile.model_report import entry_key, ratio_rows
from hpga_fast.profile.steps import (
    ModelOptions,
    capture_shims,
    run_compile_step,
    run_eager,
    run_graph,
    run_trace,
)

__all__ = ["MODES", "PGA_NETWORKS", "build_config", "profile_one", "run_model"]

log = logging.getLogger(__name__)

PGA_NETWORKS = ("pgatr", "hpga_u", "hpga_t")
MODES = ("eager", "graph", "compile_step", "trace")


def build_config(opts: ModelOptions, network: str, extra: dict | None = None):
    """The run's Config: the task's paper preset (or ``--preset``) plus the overrides."""
    from hpga_fast.config import load_config

    preset = opts.preset or f"{opts.task}_{network}"
    argv = [f"--preset={preset}", f"--task={opts.task}", f"--network={network}"]
    argv += list(opts.overrides)
    cfg = load_config(argv, overrides=extra)
    cfg.train.progress = False
    cfg.train.tensorboard = False
    return cfg


def _make_trainer(cfg, data, layout, out_dir: str):
    from hpga_fast.train import Trainer

    cfg.out_dir = out_dir
    return Trainer(cfg, data, layout)


# The triton backend with the per-op kernels instead of the fused P-GATr blocks (the fused
# kernels are triton's default path; this backend name times the other one beside it).
PER_OP = "triton-per-op"


@contextlib.contextmanager
def _backend_ctx(backend: str):
    if backend == "none":
        yield
        return
    import hpga_fast

    with hpga_fast.backend("triton" if backend == PER_OP else backend), hpga_fast.ops.fused_blocks(
        backend != PER_OP
    ):
        yield


def _mode_overrides(mode: str) -> dict:
    """Config changes that make the loss capture-safe (fixed shapes, no host sync)."""
    if mode in ("eager", "trace"):
        return {}
    return {"diffusion": {"decode_masked_only": False}}


def profile_one(network: str, backend: str, mode: str, opts: ModelOptions, data, layout) -> dict:
    """Build, warm up and time one network × backend × mode; returns its result entry."""
    runner = {
        "eager": run_eager,
        "graph": run_graph,
        "compile_step": run_compile_step,
        "trace": run_trace,
    }[mode]
    attempts = [_mode_overrides(mode)]
    if mode == "graph":
        fallback = json.loads(json.dumps(attempts[0]))
        fallback["diffusion"]["active_blades_only"] = False
        attempts.append(fallback)
    errors = []
    for i, extra in enumerate(attempts):
        entry: dict[str, Any] = {"network": network, "backend": backend, "mode": mode}
        tmp = tempfile.mkdtemp(prefix="hpga-profile-")
        tr = None
        try:
            cfg = build_config(opts, network, extra)
            with _backend_ctx(backend):
                tr = _make_trainer(cfg, data, layout, tmp)
                entry["parameters"] = tr.param_counts
                entry["device"] = str(tr.device)
                entry["amp"] = cfg.train.amp
                if extra:
                    entry["graph_overrides" if mode != "eager" else "overrides"] = extra
                if mode not in ("eager", "trace"):
                    if tr.policy.decoder is not None:
                        entry["decoder_rows"] = tr.policy.decoder_rows(tr.batch_size)
                    shims = capture_shims(tr.policy)
                    if shims:
                        entry["shims"] = shims
                desc = entry_key(network, backend, mode)
                entry.update(runner(tr, opts, desc))
            if errors:
                entry["graph_errors"] = errors
            return entry
        except Exception as exc:  # record and go on: one failure must not hide the rest
            msg = f"{type(exc).__name__}: {exc}"[:600]
            retry = mode == "graph" and i + 1 < len(attempts) and "cannot be captured" in msg
            log.log(
                logging.WARNING if retry else logging.ERROR,
                "%s failed%s: %s",
                entry_key(network, backend, mode),
                " (retrying with active_blades_only=false)" if retry else "",
                msg,
            )
            errors.append({"overrides": extra, "error": msg})
            if not retry:
                entry["error"] = msg
                if len(errors) > 1:
                    entry["graph_errors"] = errors
                return entry
        finally:
            del tr
            if torch.cuda.is_available():
                torch.cuda.synchronize()
                torch.cuda.empty_cache()
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    raise AssertionError("unreachable")  # pragma: no cover


def run_model(
    opts: ModelOptions, command: str, on_entry: Callable[[dict], None] | None = None
) -> dict:
    """Profile every requested network × backend × mode; returns the result document.

    ``on_entry`` receives the partial document (``"partial": true``) after every entry, so a
    run cut short by a time limit still leaves its finished entries behind.
    """
    from hpga_fast.config import NETWORKS

    for n in opts.networks:
        if n not in NETWORKS:
            raise ValueError(f"unknown network {n!r} in --networks; choose from {list(NETWORKS)}")
    import hpga_fast.ops as ops

    for b in opts.backends:
        if b not in (*ops.BACKENDS, PER_OP):
            raise ValueError(f"unknown backend {b!r} in --backends; choose from "
                             f"{(*ops.BACKENDS, PER_OP)}")  # fmt: skip
    for m in opts.modes:
        if m not in MODES:
            raise ValueError(f"unknown mode {m!r}; choose from {list(MODES)}")
    ops.set_fp32_precision(opts.precision)
    from hpga_fast.train import load_training_tensors

    data, layout = load_training_tensors(build_config(opts, opts.networks[0]))
    n_samples = int(next(iter(data.values())).shape[0])
    networks: dict[str, dict] = {}
    plan = []
    for mode in opts.modes:
        for net in opts.networks:
            if net in PGA_NETWORKS:
                plan += [(net, b, mode) for b in opts.backends]
            else:
                plan.append((net, "none", mode))
    skipped = [n for n in opts.networks if n not in PGA_NETWORKS]
    if skipped and len(opts.backends) > 1:
        log.info(
            "%s have no P-GATr parts: run once per mode (backend 'none'), not per backend",
            ", ".join(skipped),
        )
    for net, backend, mode in plan:
        key = entry_key(net, backend, mode)
        log.info("profiling %s (%d samples of %s)", key, n_samples, opts.task)
        networks[key] = profile_one(net, backend, mode, opts, data, layout)
        e = networks[key]
        if "error" not in e and mode == "trace":
            log.info(
                "%s: %.0f %s per step, %.2f ms busy per step; top: %s",
                key,
                e["launches_per_step"],
                e["timeline"],
                e["busy_ms_per_step"],
                "; ".join(f"{r['name'][:40]} {r['ms']:.2f} ms" for r in e["top"][:3]),
            )
        elif "error" not in e:
            log.info(
                "%s: %.2f ms/step, MET %.2f s, %.0f samples/s, peak %s MB",
                key,
                e["ms_per_step"],
                e["met_s"],
                e["samples_per_s"],
                "–" if e["peak_mem_mb"] is None else f"{e['peak_mem_mb']:.0f}",
            )
        if on_entry is not None:
            on_entry(_model_doc(opts, command, n_samples, networks, partial=True))
    return _model_doc(opts, command, n_samples, networks, partial=False)


_ENV_KEYS = ("HPGA_AUTOTUNE", "HPGA_BACKEND")


def _model_doc(
    opts: ModelOptions, command: str, n_samples: int, networks: dict, partial: bool
) -> dict:
    eager_unet = networks.get(entry_key("unet", "none", "eager"))
    if eager_unet is not None and "error" in eager_unet:
        eager_unet = None
    cuda = torch.cuda.is_available()
    doc = {
        "card": card_name(),
        "device_name": torch.cuda.get_device_name() if cuda else "cpu",
        "torch": torch.__version__,
        "triton": _triton_version(),
        "command": command,
        "task": opts.task,
        "samples": n_samples,
        "epochs": opts.epochs,
        "modes": list(opts.modes),
        "precision": opts.precision,
        "tf32": torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32,
        "key_format": "<network>@<backend>[+<mode>]; backend 'none' = no P-GATr parts",
        # settings that change what the numbers mean (autotuning, the fold cache, the backend)
        "env": {k: os.environ[k] for k in _ENV_KEYS if k in os.environ},
        "networks": dict(networks),
        "ratios": ratio_rows(networks, eager_unet),
    }
    if partial:
        doc["partial"] = True
    return doc


def _triton_version() -> str | None:
    try:
        import triton
    except Exception:  # noqa: BLE001 - optional dependency
        return None
    return getattr(triton, "__version__", None)
