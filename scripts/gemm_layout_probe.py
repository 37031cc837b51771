"""Time the folded equi-linear GEMMs of the P-GATr benchmark one by one, per kernel variant.

The weight gradient ``[a1 | a2]ᵀ [g1 | g2]`` and the forward ``[a1 | a2] @ W`` at the PGATr row's
shapes (4 blocks, 16 mv + 32 s channels, 256 × 16 items = 4096 rows), each variant checked
against a float64 reference and timed with ``triton.testing.do_bench`` (median) on one card, as
a CUDA graph of 20 calls (``--eager``: each call eagerly, host overhead included):

- ``wgrad``: the working tree's ``_wgrad_kernel`` (autotuned) on row-major operands;
  ``wgrad-old``: the same kernel of a baseline file (``--old PATH/TO/equi_linear.py``);
  ``wgrad-kmajor``: the working tree's kernel on copies of the operands stored transposed (rows
  contiguous: what TF32 tensor cores read without a transpose, and what the GEMMs write for it;
  the copies are not timed); ``wgrad-transpose``: the same with the transposing copies timed;
- ``mm``: the forward GEMM with W (K, N) row-major as the fold writes it, ``mm-wt``: with W
  stored (N, K) (read through swapped strides).

``--configs`` times instead every launch config of the two GEMMs that ``HPGA_AUTOTUNE=0``'s shape
rule chooses from (``_MM_CONFIGS`` on the forward with Wᵀ, ``_WG_CONFIGS`` on k-major operands,
the layouts the kernels use), each forced through the rule's hook and checked against
float64, and marks the config the rule picks: the data to check the rule against (rows
``mm/cfgI``, ``wgrad/cfgI``).

    python scripts/gemm_layout_probe.py --old .old/kernels/equi_linear.py \
        --out profiling/results/gemm-layout-h100.json

Diagnostic only; needs a CUDA device (``--device cpu``: an interpreter smoke test).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import sys
import time

import torch

# calls per CUDA graph when timing (per-call time = replay time / GRAPH_CALLS)
GRAPH_CALLS = 20

# (k1, k2, n1, n2) of each weight-gradient launch of one PGATr fwd+bwd, and how many there are
SHAPES = {
    "linear-288x288": ((256, 32, 256, 32), 6),
    "qkv-288x864": ((256, 32, 768, 96), 4),
    "bilinear-288x1024": ((256, 32, 1024, 0), 4),
    "mlp-out-544x576": ((512, 32, 512, 64), 4),
    "mlp-in-576x288": ((512, 64, 256, 32), 4),
    # hPGA-U's encoder input and decoder output projections (its other P-GATr GEMMs have the
    # shapes above, at 3504 and 4096 rows); not in the PGATr total
    "hpga_u-in-35x288": ((16, 19, 256, 32), 0),
    "hpga_u-out-288x16": ((256, 32, 16, 0), 0),
}


def _load_old(path: str):
    spec = importlib.util.spec_from_file_location("hpga_kernels._baseline_equi_linear", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _kmajor(t):
    """The same (M, K) values stored with unit row stride (None stays None)."""
    return None if t is None else t.T.contiguous().T


def _rel(a: torch.Tensor, ref: torch.Tensor) -> float:
    return float((a.double() - ref).norm() / ref.norm().clamp_min(1e-30))


def _wgrad_ref(a1, a2, g1, g2, k1, k2, n1, n2) -> torch.Tensor:
    a = torch.cat([a1, a2], 1).double() if k2 else a1.double()
    g = torch.cat([g1, g2], 1).double() if n2 else g1.double()
    return torch.cat([a.T @ g, g.sum(0, keepdim=True)], 0)


def _probe_shape(el, old, dims, m, dev, gen, prec, bench):
    """(variant, µs, rel. error, flop) of every variant at one (k1, k2, n1, n2)."""
    k1, k2, n1, n2 = dims

    def rnd(*shape):
        return torch.randn(*shape, device=dev, generator=gen)

    a1, a2 = rnd(m, k1), rnd(m, k2) if k2 else None
    g1, g2 = rnd(m, n1), rnd(m, n2) if n2 else None
    ref = _wgrad_ref(a1, a2, g1, g2, k1, k2, n1, n2)
    flop = 2 * m * (k1 + k2) * (n1 + n2)
    ka1, ka2, kg1, kg2 = (_kmajor(t) for t in (a1, a2, g1, g2))
    variants = {
        "wgrad": lambda: el._launch_wgrad(a1, a2, g1, g2, k1, k2, n1, n2, prec),
        "wgrad-kmajor": lambda: el._launch_wgrad(ka1, ka2, kg1, kg2, k1, k2, n1, n2, prec),
    }

    def transposed():
        t = [_kmajor(x) for x in (a1, a2, g1, g2)]  # (the copies timed)
        return el._launch_wgrad(t[0], t[1], t[2], t[3], k1, k2, n1, n2, prec)

    variants["wgrad-transpose"] = transposed
    if old is not None:
        variants["wgrad-old"] = lambda: old._launch_wgrad(a1, a2, g1, g2, k1, k2, n1, n2, prec)
    for name, fn in variants.items():
        err = _rel(fn().sum(0), ref)
        yield name, bench(fn), err, flop
    # forward GEMM [a1 | a2] @ W: W (K, N) as the fold writes it, and stored transposed
    w = rnd(k1 + k2, n1 + n2)
    wt = w.T.contiguous()
    a = torch.cat([a1, a2], 1) if k2 else a1
    yref = a.double() @ w.double()
    layouts = {"mm": (w, (w.stride(0), w.stride(1))), "mm-wt": (wt, (wt.stride(1), wt.stride(0)))}
    for name, (b, strides) in layouts.items():
        def fn(b=b, strides=strides):
            return el._launch_mm(a1, a2, b, n1, n2, k1, k2, strides, precision=prec)

        y1, y2 = fn()
        err = _rel(torch.cat([y1, y2], 1) if n2 else y1, yref)
        yield name, bench(fn), err, flop


@contextlib.contextmanager
def _forced(el, cfg):
    """Equi-linear's launches run ``cfg`` where it is one of a kernel's rule configs: the shape
    rule's path (``HPGA_AUTOTUNE=0``) with `rule_config` answering ``cfg``. Under the
    interpreter too, so that the CPU smoke test runs the same tiles."""
    saved = el.AUTOTUNE, el.INTERPRET, el.rule_config
    real = saved[2]

    def rule(configs, programs, tile, sms):
        return cfg if cfg in configs else real(configs, programs, tile, sms)

    el.AUTOTUNE, el.INTERPRET, el.rule_config = False, False, rule
    el._RULE_CACHE.clear()
    try:
        yield
    finally:
        el.AUTOTUNE, el.INTERPRET, el.rule_config = saved
        el._RULE_CACHE.clear()


def _sweep_shape(el, dims, m, dev, gen, prec, bench):
    """(variant, µs, rel. error, flop, extra) of every rule config of the forward GEMM (Wᵀ
    layout) and of the weight gradient (k-major operands) at one (k1, k2, n1, n2)."""
    from hpga_kernels._common import cdiv, num_sms
    from triton.runtime.errors import OutOfResources

    k1, k2, n1, n2 = dims
    k, n = k1 + k2, n1 + n2

    def rnd(*shape):
        return torch.randn(*shape, device=dev, generator=gen)

    a1, a2 = rnd(m, k1), rnd(m, k2) if k2 else None
    g1, g2 = rnd(m, n1), rnd(m, n2) if n2 else None
    ka1, ka2, kg1, kg2 = (_kmajor(t) for t in (a1, a2, g1, g2))
    wref = _wgrad_ref(a1, a2, g1, g2, k1, k2, n1, n2)
    wt = rnd(n, k)
    a = torch.cat([a1, a2], 1) if k2 else a1
    yref = a.double() @ wt.T.double()
    _, split = el._split_rows(m, k, n, dev)
    sms = num_sms(dev)

    def mm():
        y1, y2 = el._launch_mm(a1, a2, wt, n1, n2, k1, k2, (wt.stride(1), wt.stride(0)),
                               precision=prec)  # fmt: skip
        return torch.cat([y1, y2], 1) if n2 else y1

    def wgrad():
        return el._launch_wgrad(ka1, ka2, kg1, kg2, k1, k2, n1, n2, prec).sum(0)

    kinds = (
        ("mm", el._MM_CONFIGS, el._mm_tile, mm, yref,
         lambda c: cdiv(m, c.kwargs["BLOCK_M"]) * cdiv(n, c.kwargs["BLOCK_N"])),
        ("wgrad", el._WG_CONFIGS, el._wgrad_tile, wgrad, wref,
         lambda c: cdiv(k, c.kwargs["BLOCK_K"]) * cdiv(n, c.kwargs["BLOCK_N"]) * split),
    )  # fmt: skip
    flop = 2 * m * k * n
    for kind, configs, tile, fn, ref, programs in kinds:
        pick = el.rule_config(configs, programs, tile, sms)
        for i, cfg in enumerate(configs):
            extra = {"config": str(cfg), "programs": programs(cfg), "tile": tile(cfg),
                     "rule_pick": cfg is pick, "sms": sms}  # fmt: skip
            try:
                with _forced(el, cfg):
                    err = _rel(fn(), ref)
                    us = bench(fn)
            except OutOfResources as exc:
                # (the autotuner drops such a config; on an H200 the k-major weight gradient's
                # 128 x 128 x 64 tile asked for 294,912 bytes of shared memory)
                err = us = float("nan")
                extra["skipped"] = str(exc)[:200]
            yield f"{kind}/cfg{i}", us, err, flop, extra


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=4096)
    ap.add_argument("--old", default="", help="a baseline kernels/equi_linear.py (wgrad-old)")
    ap.add_argument("--precision", default="tf32", choices=("tf32", "ieee"))
    ap.add_argument("--rep-ms", type=int, default=100)
    ap.add_argument("--shapes", default=",".join(SHAPES), help="comma list of shape tags")
    ap.add_argument("--eager", action="store_true",
                    help="time each call eagerly (host overhead included) instead of "
                    f"{GRAPH_CALLS} calls replayed as one CUDA graph")  # fmt: skip
    ap.add_argument("--configs", action="store_true",
                    help="time every shape-rule config of the forward GEMM and the weight "
                    "gradient instead of the layout variants")  # fmt: skip
    ap.add_argument("--out", default="")
    ap.add_argument("--device", default="cuda",
                    help="cuda; cpu runs the variants under TRITON_INTERPRET=1 (a smoke test, "
                    "its times mean nothing)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gemm_layout_probe needs a CUDA device (or --device cpu)")
    import triton

    el = importlib.import_module("hpga_kernels.equi_linear")
    old = _load_old(a.old) if a.old else None
    dev = torch.device(a.device)
    torch.backends.cuda.matmul.allow_tf32 = a.precision == "tf32"
    gen = torch.Generator(device=dev).manual_seed(0)
    rows = []

    def bench(fn):
        if dev.type != "cuda":
            t0 = time.perf_counter()
            fn()
            return 1e6 * (time.perf_counter() - t0)
        fn()
        torch.cuda.synchronize()
        if a.eager:
            return 1e3 * triton.testing.do_bench(fn, warmup=25, rep=a.rep_ms)  # µs
        # GRAPH_CALLS calls in one CUDA graph: a small GEMM's eager launch costs more host time
        # (≈ 20 µs on an H100 host) than its kernel, which hid the layout gains of session 11
        from hpga_fast.profile.common import capture_graph

        graph = capture_graph(fn, GRAPH_CALLS)
        us = 1e3 * triton.testing.do_bench(graph.replay, warmup=25, rep=a.rep_ms)
        return us / GRAPH_CALLS

    m = a.rows
    tags = [t for t in a.shapes.split(",") if t]
    unknown = [t for t in tags if t not in SHAPES]
    if unknown:
        raise SystemExit(f"unknown shape tags {unknown}; known: {', '.join(SHAPES)}")
    for tag in tags:
        dims, calls = SHAPES[tag]
        if a.configs:
            found = _sweep_shape(el, dims, m, dev, gen, a.precision, bench)
        else:
            found = ((*r, {}) for r in _probe_shape(el, old, dims, m, dev, gen, a.precision,
                                                    bench))  # fmt: skip
        for name, us, err, flop, extra in found:
            rows.append({"shape": tag, "variant": name, "us": us, "calls": calls,
                         "tflops": flop / us / 1e6, "rel_err": err, **extra})  # fmt: skip
            note = f" {extra['config']}{' (rule)' if extra['rule_pick'] else ''}" if extra else ""
            if "skipped" in extra:
                note += f" skipped: {extra['skipped']}"
            print(f"{tag:20s} {name:15s} {us:8.1f} us {flop / us / 1e6:6.1f} TFLOP/s "
                  f"err {err:.1e}{note}", flush=True)  # fmt: skip
    totals = {}
    for r in rows:
        totals[r["variant"]] = totals.get(r["variant"], 0.0) + r["us"] * r["calls"] / 1e3
    if a.configs:
        # per kernel: the rule's picks against the fastest config of each shape, calls weighted
        for kind in ("mm", "wgrad"):
            mine = [r for r in rows if r["variant"].startswith(kind + "/")]
            for label, pick in (("rule", lambda rs: next(x for x in rs if x["rule_pick"])),
                                ("best", lambda rs: min((x for x in rs if x["us"] == x["us"]),
                                        key=lambda x: x["us"]))):
                totals[f"{kind}-{label}"] = sum(
                    pick([r for r in mine if r["shape"] == t])["us"] * SHAPES[t][1] / 1e3
                    for t in tags)  # fmt: skip
    print("per PGATr fwd+bwd (ms, calls weighted): "
          + ", ".join(f"{k} {v:.3f}" for k, v in totals.items()))  # fmt: skip
    if a.out:
        card = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
        doc = {"card": card, "torch": torch.__version__,
               "triton": triton.__version__, "rows": m, "precision": a.precision,
               "autotune": "1" if el.AUTOTUNE else "0",
               "timing": "eager per call" if a.eager else f"CUDA graph of {GRAPH_CALLS} calls",
               "command": "python scripts/gemm_layout_probe.py " + " ".join(argv or sys.argv[1:]),
               "results": rows, "totals_ms": totals}  # fmt: skip
        from hpga_fast.atomic import atomic_write

        atomic_write(a.out, json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
