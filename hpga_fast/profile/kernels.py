"""``python -m hpga_fast.profile kernels`` and ``variants``: per-op kernel benchmarks.

``kernels``: every PGA op, forward and forward+backward, at hPGA-DP and large shapes, for each
backend: median ms (CUDA events through ``triton.testing.do_bench``), speedup over ``reference``,
achieved GB/s against the card's measured copy bandwidth, peak memory. Also the whole ``PGATr``
(4 blocks, 16 multivector + 32 scalar channels). Results go where ``--out`` says (JSON), and the
markdown table into ``--readme FILE`` only when that is given (it replaces the file's
``<!-- kernels-<card>:start/end -->`` block); no command writes anywhere else.

``variants``: every candidate of every :mod:`hpga_fast.profile.cases` module against its
reference.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import pathlib
import pkgutil
import sys
from collections.abc import Callable

import torch

import hpga_fast
from hpga_fast import ops
from hpga_fast.atomic import atomic_write
from hpga_fast.profile import cases as case_modules
from hpga_fast.profile.common import (
    bench_ms,
    card_name,
    copy_bandwidth_gbs,
    event_time_us,
    graph_replay_ms,
    peak_mb,
    tensors,
)

log = logging.getLogger("hpga_fast.profile")


@dataclasses.dataclass
class Case:
    """One benchmark: ``make()`` returns (positional args, kwargs); ``op`` is the ops function."""

    op: str
    shape: str
    make: Callable[[], tuple[list, dict]]
    fn: Callable[..., object]


def _mv(*shape, dtype, device, grad=True):
    return torch.randn(*shape, 16, dtype=dtype, device=device).requires_grad_(grad)


def _p(*shape, dtype, device, scale=0.1):
    return (torch.randn(*shape, dtype=dtype, device=device) * scale).requires_grad_()


def kernel_cases(dtype: torch.dtype, device: str, large: bool = True) -> list[Case]:
    """The op × shape grid of issue 3: hPGA-DP shapes (256 × 16 tokens × 16/32 channels) and large
    shapes (4096 × 16 tokens × 64 channels)."""
    kw = dict(dtype=dtype, device=device)
    shapes = [("hpga-256x16x16", 256, 16, 16), ("hpga-256x16x32", 256, 16, 32)]
    if large:
        shapes.append(("large-4096x16x64", 4096, 16, 64))
    cases = []
    for tag, b, t, c in shapes:
        cases += [
            Case("geometric_product", tag,
                 lambda b=b, t=t, c=c: ([_mv(b, t, c, **kw), _mv(b, t, c, **kw)], {}),
                 ops.geometric_product),
            Case("join", tag,
                 lambda b=b, t=t, c=c: (
                     [_mv(b, t, c, **kw), _mv(b, t, c, **kw), _mv(b, 1, 1, **kw)], {}),
                 ops.join),
            Case("equi_linear", tag,
                 lambda b=b, t=t, c=c: (
                     [_mv(b, t, c, **kw), _p(c, c, 9, **kw), _p(c, **kw)], {}),
                 ops.equi_linear),
            Case("equi_linear_mixed", tag,
                 lambda b=b, t=t, c=c: (
                     [_mv(b, t, c, **kw), _p(b, t, 2 * c, **kw, scale=1.0), _p(c, c, 9, **kw),
                      _p(c, **kw), _p(c, 2 * c, **kw), _p(2 * c, c, **kw),
                      _p(2 * c, 2 * c, **kw), _p(2 * c, **kw)], {}),
                 ops.equi_linear_mixed),
            Case("equi_layer_norm", tag,
                 lambda b=b, t=t, c=c: ([_mv(b, t, c, **kw), _p(b, t, 2 * c, **kw)], {}),
                 ops.equi_layer_norm),
            Case("gated_gelu", tag,
                 lambda b=b, t=t, c=c: ([_mv(b, t, c, **kw), _p(b, t, 2 * c, **kw)], {}),
                 ops.gated_gelu),
            Case("geometric_bilinear", tag,
                 lambda b=b, t=t, c=c: (
                     [_mv(b, t, c, **kw), None, _p(4 * max(1, c // 2), c, 9, **kw),
                      _mv(b, 1, **kw)], {}),
                 ops.geometric_bilinear),
            Case("geometric_attention", tag,
                 lambda b=b, t=t, c=c: (
                     [_mv(b, 4, t, c // 4, **kw), _mv(b, 4, t, c // 4, **kw),
                      _mv(b, 4, t, c // 4, **kw), _p(b, 4, t, 8, **kw, scale=1.0),
                      _p(b, 4, t, 8, **kw, scale=1.0), _p(b, 4, t, 8, **kw, scale=1.0)],
                     {"distance_aware": True}),
                 ops.geometric_attention),
        ]  # fmt: skip
    return cases


def _fwd_bwd(fn, args, kwargs, grads):
    def run():
        out = [o for o in tensors(fn(*args, **kwargs))]
        leaves = [a for a in tensors(args) if a.requires_grad]
        torch.autograd.grad(out, leaves, grads, allow_unused=True)

    return run


def time_call(fn, args, kwargs) -> dict:
    """Forward and forward+backward medians, bytes floors and peak memory of one call."""
    nbytes_in = sum(t.numel() * t.element_size() for t in tensors(args))
    outs = tensors(fn(*args, **kwargs))
    grads = [torch.randn_like(o) for o in outs]
    nbytes_out = sum(o.numel() * o.element_size() for o in outs)
    fb = _fwd_bwd(fn, args, kwargs, grads)
    ms_f = bench_ms(lambda: fn(*args, **kwargs))
    ms_fb = bench_ms(fb)
    peak = peak_mb(fb)
    # Bytes floors: forward reads inputs and writes outputs once; forward+backward additionally
    # reads the output grads and writes one grad per input.
    floor_f = nbytes_in + nbytes_out
    floor_fb = floor_f + nbytes_out + nbytes_in
    return {
        "fwd_ms": ms_f,
        "fwd_bwd_ms": ms_fb,
        "fwd_gbs": floor_f / ms_f / 1e6,
        "fwd_bwd_gbs": floor_fb / ms_fb / 1e6,
        "peak_mem_mb": peak,
        "bytes_fwd": floor_f,
        "bytes_fwd_bwd": floor_fb,
    }


def bench_case(case: Case, backend: str) -> dict:
    args, kwargs = case.make()
    with hpga_fast.backend(backend):
        row = time_call(case.fn, args, kwargs)
        if torch.cuda.is_available() and getattr(case, "graph", True) and backend in GRAPH_BACKENDS:
            # Per-op capture: launch overhead drops out, and an op that cannot be captured is
            # named here rather than only failing the whole network's capture.
            outs = tensors(case.fn(*args, **kwargs))
            fb = _fwd_bwd(case.fn, args, kwargs, [torch.randn_like(o) for o in outs])
            try:
                row["fwd_bwd_graph_ms"] = graph_replay_ms(fb)
            except Exception as exc:
                row["graph_error"] = repr(exc)[:300]
                torch.cuda.synchronize()
    return {"op": case.op, "shape": case.shape, "backend": backend, **row}


def run_variants(args) -> dict:
    """Time every candidate of every :mod:`hpga_fast.profile.cases` module against its
    reference (``args.modules``: a comma list of module names, empty for all)."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[args.dtype]
    rows = []
    mods = [m.name for m in pkgutil.iter_modules(case_modules.__path__)]
    wanted = set(args.modules.split(",")) if getattr(args, "modules", "") else None
    torch.backends.cuda.matmul.allow_tf32 = getattr(args, "tf32", True)
    for name in sorted(mods):
        if wanted is not None and name not in wanted:
            continue
        mod = importlib.import_module(f"{case_modules.__name__}.{name}")
        shapes = list(mod.SHAPES)
        for cname, ref_fn, cand_fn, make in mod.bench_cases():
            for shape in shapes:
                ref_label = f"reference[{getattr(ref_fn, '__name__', 'ref')}]"
                for label, fn in ((ref_label, ref_fn), (cname, cand_fn)):
                    done = {(r["variant"], r["module"], r["shape"]) for r in rows}
                    if (label, name, str(shape)) in done:
                        continue
                    try:
                        a, kw = make(shape, dtype, device)
                        row = time_call(fn, a, kw)
                    except Exception as exc:  # keep going; the row records the failure
                        log.error("%s %s %s failed: %s", name, label, shape, exc)
                        row = {"error": repr(exc)[:300]}
                    rows.append({"module": name, "variant": label, "shape": str(shape), **row})
                    log.info("%s", rows[-1])
                    if torch.cuda.is_available():
                        torch.cuda.empty_cache()
    cmd = "python -m hpga_fast.profile " + " ".join(args.argv)
    return {"card": card_name(), "torch": torch.__version__, "dtype": args.dtype,
            "command": cmd, "rows": rows}  # fmt: skip


def pgatr_case(dtype, device, batch=256, tokens=16):
    from hpga_fast.nn import PGATr

    net = PGATr(16, 16, 16, 4, 32, 32, 32, num_heads=4).to(device=device, dtype=dtype)
    mv = torch.randn(batch, tokens, 16, 16, dtype=dtype, device=device)
    s = torch.randn(batch, tokens, 32, dtype=dtype, device=device)

    def run():
        # as in a training step (optimizer.zero_grad(set_to_none=True)): backward writes fresh
        # weight grads instead of adding into the last ones (one add kernel per parameter)
        net.zero_grad(set_to_none=True)
        out_mv, out_s = net(mv, s)
        (out_mv.square().mean() + out_s.square().mean()).backward()

    return net, run


KERNEL_TOP = 12


def kernel_trace(run) -> dict | None:
    """Kernel launches, summed GPU kernel time and the heaviest kernels of one ``run()``.

    The summed kernel time against the captured-graph time tells kernel work from launch gaps;
    ``None`` on a CPU.
    """
    if not torch.cuda.is_available():
        return None
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    run()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        run()
        torch.cuda.synchronize()
    rows = []
    for e in prof.key_averages():
        if getattr(e, "device_type", None) != DeviceType.CUDA:
            continue
        rows.append({"name": e.key[:120], "calls": e.count, "ms": event_time_us(e, True) / 1e3})
    rows.sort(key=lambda r: -r["ms"])
    return {
        "kernel_launches": sum(r["calls"] for r in rows),
        "kernel_ms": sum(r["ms"] for r in rows),
        "top_kernels": rows[:KERNEL_TOP],
    }


# Backends whose kernel rows are also timed as one captured CUDA graph. Only ours: on an H100
# (2026-12-15) a failed capture of the reference geometric product invalidated the CUDA RNG
# state for the rest of the process ("Offset increment outside graph capture"), so every later
# row of the run errored.
GRAPH_BACKENDS = ("triton",)
# The whole PGATr row is captured under every backend, so that its speedup can also be read
# captured against captured (the same treatment for both). A failed capture can leave the
# process unusable (above), so the other backends' rows run after triton's.
PGATR_GRAPH_ORDER = ("triton", "reference", "compile")




def tuning_picks() -> dict:
    """The launch configs our kernels settled on so far in this process, per kernel and key.

    Autotuned kernels: the autotuner's cache (key -> config). Under ``HPGA_AUTOTUNE=0`` the
    folded GEMMs pick by a shape rule instead; its cache is listed under ``"rule"``. Recorded
    beside the PGATr row so that the rule can be checked against what the autotuner chose.
    """
    from hpga_kernels._common import autotuners

    picks = {
        name: [{"key": [str(k) for k in key], "config": str(cfg)}
               for key, cfg in tuner.cache.items()]
        for name, tuner in autotuners() if tuner.cache
    }  # fmt: skip
    el = importlib.import_module("hpga_kernels.equi_linear")
    rule = [{"key": [str(k) for k in key[1:]], "config": str(cfg)}
            for key, cfg in el._RULE_CACHE.items()]  # fmt: skip
    if rule:
        picks["rule"] = rule
    return picks


def bench_pgatr(backend: str, dtype, device, fused: bool = True) -> dict:
    """The PGATr row; on the triton backend ``fused`` picks the fused block kernels (the default
    path) or the per-op kernels (``ops.fused_blocks(False)``), reported as "triton-per-op"."""
    label = backend if backend != "triton" or fused else "triton-per-op"
    row = {"op": "PGATr(4 blocks, 16mv+32s)", "shape": "256x16", "backend": label}
    with hpga_fast.backend(backend), ops.fused_blocks(fused):
        net, run = pgatr_case(dtype, device)
        run()
        row["fwd_bwd_ms"] = bench_ms(run)
        row["peak_mem_mb"] = peak_mb(run)
        if torch.cuda.is_available():
            # Capture before the launch count: the profiler's CUPTI session is not to be active
            # around a capture.
            try:
                row["fwd_bwd_graph_ms"] = graph_replay_ms(run)
            except Exception as exc:  # capture can fail for a backend; record, don't hide
                log.error("PGATr %s graph capture failed: %s", backend, exc)
                row["graph_error"] = repr(exc)[:300]
                torch.cuda.synchronize()
        trace = kernel_trace(run)
        if trace is not None:
            row.update(trace)
        if backend == "triton":
            row["tuning_picks"] = tuning_picks()
    return row


def run_kernels(args) -> dict:
    import hpga_fast.nn  # noqa: F401

    device = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[args.dtype]
    backends = args.backends.split(",")
    for b in backends:
        if b not in ops.BACKENDS:
            raise ValueError(f"unknown backend {b!r} in --backends; choose from {ops.BACKENDS}")
    ops_filter = set(args.ops.split(",")) if args.ops else None
    # TF32 for fp32 matrix products applies to every backend alike (cuBLAS in reference/compile,
    # the Triton GEMMs follow torch's flag), so the comparison stays fair.
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    torch.backends.cudnn.allow_tf32 = args.tf32
    bw = copy_bandwidth_gbs()
    log.info("card %s, copy bandwidth %.0f GB/s", card_name(), bw)
    rows = []
    cases = [c for c in kernel_cases(dtype, device, large=not args.small)
             if ops_filter is None or c.op in ops_filter]  # fmt: skip
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    it = [(c, b) for c in cases for b in backends]
    for case, b in tqdm(it, desc="kernels") if tqdm else it:
        try:
            row = bench_case(case, b)
        except Exception as exc:  # report, keep going: one failing variant must not hide the rest
            log.error("%s %s %s failed: %s", case.op, case.shape, b, exc)
            row = {"op": case.op, "shape": case.shape, "backend": b, "error": repr(exc)[:300]}
        rows.append(row)
        if args.partial:  # progress survives a killed run
            atomic_write(pathlib.Path(args.partial), json.dumps(rows, indent=1))
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
    if not args.small and (ops_filter is None or "PGATr" in ops_filter):
        done: dict[str, dict] = {}
        # triton twice: the fused block kernels (its default) and the per-op kernels
        runs = [(b, f) for b in sorted(backends, key=PGATR_GRAPH_ORDER.index)
                for f in ((True, False) if b == "triton" else (True,))]  # fmt: skip
        for b, fused in runs:
            label = b if fused else f"{b}-per-op"
            try:
                done[label] = bench_pgatr(b, dtype, device, fused)
            except Exception as exc:
                log.error("PGATr %s failed: %s", label, exc)
                done[label] = {"op": "PGATr(4 blocks, 16mv+32s)", "backend": label,
                               "error": repr(exc)}  # fmt: skip
            if args.partial:
                so_far = rows + list(done.values())
                atomic_write(pathlib.Path(args.partial), json.dumps(so_far, indent=1))
        # rows in the order of --backends, triton's per-op row after its fused one
        rows.extend(done[k] for b in backends
                    for k in ((b, f"{b}-per-op") if b == "triton" else (b,)))  # fmt: skip
    # speedups relative to reference of the same op/shape
    ref = {(r["op"], r.get("shape")): r for r in rows if r["backend"] == "reference"}
    for r in rows:
        base = ref.get((r["op"], r.get("shape")))
        if base and "error" not in r and "error" not in base:
            for k in ("fwd_ms", "fwd_bwd_ms", "fwd_bwd_graph_ms"):
                if k in r and k in base:
                    r[f"speedup_{k}"] = base[k] / r[k]
            if "fwd_gbs" in r and bw == bw:
                r["fwd_pct_copy_bw"] = 100 * r["fwd_gbs"] / bw
    import triton  # noqa: F401  (version recorded; only reached on GPU hosts or with triton)

    return {
        "card": card_name(),
        "device_name": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
        "torch": torch.__version__,
        "triton": sys.modules["triton"].__version__,
        "dtype": args.dtype,
        "tf32": args.tf32,
        "command": "python -m hpga_fast.profile " + " ".join(args.argv),
        "copy_bandwidth_gbs": bw,
        "rows": rows,
    }


def markdown_table(result: dict) -> str:
    head = (
        f"Card: {result['device_name']} · torch {result['torch']} · triton {result['triton']} · "
        f"{result['dtype']} · copy bandwidth {result['copy_bandwidth_gbs']:.0f} GB/s\n"
        f"Command: `{result['command']}`\n\n"
        "| op | shape | backend | fwd ms | fwd+bwd ms | fwd+bwd ms (graph) | speedup fwd+bwd "
        "| fwd GB/s | % copy BW | peak MB |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )

    def f(x, fmt="{:.3f}"):
        return "" if x is None or x != x else fmt.format(x)

    lines, extra = [], []
    for r in result["rows"]:
        if "error" in r:
            lines.append(
                f"| {r['op']} | {r.get('shape', '')} | {r['backend']} | error | | | | | | |"
            )
            continue
        if "fwd_bwd_graph_ms" in r or "kernel_launches" in r:
            extra.append(
                f"| {r['op']} | {r['backend']} | {f(r.get('fwd_bwd_ms'))} | "
                f"{f(r.get('fwd_bwd_graph_ms'))} | "
                f"{f(r.get('speedup_fwd_bwd_ms'), '{:.2f}×')} | "
                f"{f(r.get('speedup_fwd_bwd_graph_ms'), '{:.2f}×')} | {r.get('kernel_launches')} | "
                f"{f(r.get('kernel_ms'))} | {f(r.get('peak_mem_mb'), '{:.0f}')} |"
            )
        lines.append(
            f"| {r['op']} | {r.get('shape', '')} | {r['backend']} | {f(r.get('fwd_ms'))} | "
            f"{f(r.get('fwd_bwd_ms'))} | "
            f"{f(r.get('fwd_bwd_graph_ms')) or ('capture failed' if 'graph_error' in r else '')} | "
            f"{f(r.get('speedup_fwd_bwd_ms'), '{:.1f}×')} | "
            f"{f(r.get('fwd_gbs'), '{:.0f}')} | {f(r.get('fwd_pct_copy_bw'), '{:.0f}%')} | "
            f"{f(r.get('peak_mem_mb'), '{:.0f}')} |"
        )
    net = ""
    if extra:
        net = (
            "\n| network | backend | fwd+bwd ms (eager) | fwd+bwd ms (CUDA graph) "
            "| speedup (eager) | speedup (graph) | kernels/step | GPU kernel ms/step | peak MB |\n"
            "|---|---|---|---|---|---|---|---|---|\n"
            + "\n".join(extra)
            + "\n"
        )
    return head + "\n".join(lines) + "\n" + net
