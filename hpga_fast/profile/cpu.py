"""CPU benchmark of a P-GATr against GATr: ``python -m hpga_fast.profile cpu --out=JSON``.

The model: 4 pre-norm blocks, 16 multivector and 32 scalar channels (in, hidden and out), 4
heads, distance-aware attention, on a batch of 32 sequences of 16 tokens; one timed call is
the forward and the backward of ``Σ mv_out² + Σ s_out²`` (fresh gradients each call). Each of
our backends (``--backends``, default ``reference,dense,native``) runs the same
``hpga_fast.nn.PGATr`` weights; GATr (``gatr``, v1.4.x, imported from wherever Python finds
it: it is not a dependency) runs ``gatr.GATr`` at the same sizes:
``SelfAttentionConfig(num_heads=4, multi_query=False, increase_hidden_channels=1)`` (4 mv and
8 scalar channels per head, as ours), its default MLP (C -> 2C -> C, as ours). GATr imports
xformers at module level; where xformers is missing a stub module stands in for it (GATr then
runs torch's ``scaled_dot_product_attention``, its own path for a dense mask), and the result
says so.

Timing: every implementation is warmed up, then ``--repeats`` rounds, each timing ``--iters``
calls of every implementation in turn (interleaved, so a change in the machine's load hits all
alike); the result is the median over rounds of each round's mean. ``os.getloadavg()`` is
recorded before and after, since a shared CPU's load moves the absolute numbers.
"""

from __future__ import annotations

import logging
import os
import platform
import statistics
import sys
import time
import types
from dataclasses import dataclass

import torch

from hpga_fast.cli import UserError

__all__ = ["CpuArgs", "run_cpu", "markdown"]

log = logging.getLogger(__name__)

SIZES = {"blocks": 4, "mv": 16, "s": 32, "heads": 4}


@dataclass
class CpuArgs:
    """``profile cpu``: the 4-block P-GATr fwd+bwd per backend against GATr, on the CPU."""

    backends: str = "reference,dense,native"  # comma list of our backends to time
    gatr: bool = True  # also time GATr (must be importable: python -c 'import gatr')
    batch: int = 32  # sequences per call
    tokens: int = 16  # tokens per sequence
    repeats: int = 7  # interleaved rounds (the median is reported)
    iters: int = 3  # timed calls per implementation and round
    threads: int = 0  # torch intra-op threads; 0: torch's default (the core count)
    out: str | None = None  # required: the result file (JSON)
    # also write the table into FILE's <!-- cpu-pgatr:start/end --> block
    readme: str | None = None

    def validate(self) -> None:
        if self.out is None:
            raise ValueError("--out is required (see --help)")
        for k in ("batch", "tokens", "repeats", "iters"):
            if getattr(self, k) < 1:
                raise ValueError(f"invalid value {getattr(self, k)!r} for --{k}: expected >= 1")
        if self.threads < 0:
            raise ValueError(f"invalid value {self.threads!r} for --threads: expected >= 0")


def _import_gatr():
    """``gatr.GATr`` and the config classes, plus a note on xformers (stubbed where missing)."""
    note = "installed"
    try:
        import xformers.ops  # noqa: F401
    except Exception:  # noqa: BLE001 - any failure: GATr cannot import it either
        # GATr only isinstance-checks masks against AttentionBias and calls xformers for such a
        # mask; with none given it runs torch's SDPA, so a stub with a fresh class suffices.
        stub = types.ModuleType("xformers.ops")
        stub.AttentionBias = type("AttentionBias", (), {})

        def _refuse(*_a, **_k):
            raise RuntimeError("xformers is not installed (stub for the benchmark)")

        stub.memory_efficient_attention = _refuse
        pkg = types.ModuleType("xformers")
        pkg.ops = stub
        sys.modules.setdefault("xformers", pkg)
        sys.modules.setdefault("xformers.ops", stub)
        note = "not installed: a stub module (GATr runs torch SDPA without an xformers mask)"
    try:
        import gatr
        from gatr import MLPConfig, SelfAttentionConfig
    except Exception as exc:  # noqa: BLE001
        raise UserError(
            f"--gatr=true but gatr is not importable ({type(exc).__name__}: {exc}); put a GATr "
            "checkout on PYTHONPATH (it needs einops and opt_einsum) or pass --gatr=false"
        ) from None
    version = getattr(gatr, "__version__", None)
    return gatr.GATr, SelfAttentionConfig, MLPConfig, note, version


def _ours(backend: str, x, s):
    import hpga_fast
    from hpga_fast.nn import PGATr

    torch.manual_seed(0)
    c, cs = SIZES["mv"], SIZES["s"]
    net = PGATr(c, c, c, SIZES["blocks"], cs, cs, cs, num_heads=SIZES["heads"],
                distance_aware=True)  # fmt: skip
    params = list(net.parameters())

    def call():
        for p in params:
            p.grad = None
        with hpga_fast.backend(backend):
            mv, so = net(x, s)
            (mv.square().sum() + so.square().sum()).backward()

    return call, sum(p.numel() for p in params)


def _gatr(x, s):
    GATr, Attn, MLP, note, version = _import_gatr()
    torch.manual_seed(0)
    c, cs = SIZES["mv"], SIZES["s"]
    net = GATr(c, c, c, cs, cs, cs, num_blocks=SIZES["blocks"],
               attention=Attn(num_heads=SIZES["heads"], multi_query=False,
                              increase_hidden_channels=1),
               mlp=MLP())  # fmt: skip
    params = list(net.parameters())

    def call():
        for p in params:
            p.grad = None
        mv, so = net(x, scalars=s)
        (mv.square().sum() + so.square().sum()).backward()

    return call, sum(p.numel() for p in params), note, version


def _cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_cpu(args: CpuArgs, command: str) -> dict:
    """Time every implementation interleaved; returns the result document."""
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(args.batch, args.tokens, SIZES["mv"], 16, generator=g)
    s = torch.randn(args.batch, args.tokens, SIZES["s"], generator=g)
    impls, meta = {}, {}
    for b in [b for b in args.backends.split(",") if b]:
        impls[b], n = _ours(b, x, s)
        meta[b] = {"parameters": n}
    if args.gatr:
        impls["gatr"], n, note, version = _gatr(x, s)
        meta["gatr"] = {"parameters": n, "xformers": note, "version": version}
    load0 = os.getloadavg()
    for call in impls.values():  # warm-up (allocator, first-call caches)
        call()
        call()
    times: dict[str, list[float]] = {k: [] for k in impls}
    for _ in range(args.repeats):
        for k, call in impls.items():
            t0 = time.perf_counter()
            for _ in range(args.iters):
                call()
            times[k].append((time.perf_counter() - t0) / args.iters * 1e3)
    rows = {k: {**meta[k], "ms": statistics.median(v), "ms_rounds": v} for k, v in times.items()}
    if "gatr" in rows:
        for r in rows.values():
            r["gatr_over_this"] = rows["gatr"]["ms"] / r["ms"]
    return {
        "what": "P-GATr fwd+bwd of sum(out^2)",
        "sizes": {**SIZES, "batch": args.batch, "tokens": args.tokens},
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "loadavg_before": load0,
        "loadavg_after": os.getloadavg(),
        "repeats": args.repeats,
        "iters": args.iters,
        "command": command,
        "rows": rows,
    }


def markdown(result: dict) -> str:
    """The result as a markdown table (ms per fwd+bwd; GATr's time over each row's)."""
    lines = ["| implementation | ms (median) | GATr ms / this |", "|---|---|---|"]
    for k, r in result["rows"].items():
        ratio = f"{r['gatr_over_this']:.2f}×" if "gatr_over_this" in r else ""
        name = f"GATr {r.get('version') or ''}".strip() if k == "gatr" else f"ours, `{k}`"
        lines.append(f"| {name} | {r['ms']:.1f} | {ratio} |")
    la, lb = result["loadavg_before"], result["loadavg_after"]
    lines.append("")
    lines.append(f"{result['threads']} torch thread(s) on {result['cpu']}, load average "
                 f"{la[0]:.1f} before and {lb[0]:.1f} after; `{result['command']}`")  # fmt: skip
    return "\n".join(lines) + "\n"
