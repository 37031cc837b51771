"""GPU sweep at the networks' real shapes: which attention / bilinear variant wins where.

The model trace (``profile model --modes trace``) showed the GA-attention backward and the fused
bilinear forward as the heaviest kernels of the P-GATr-only step. This times, per shape, the
variants the code can choose between: Triton attention with exact-fp32 (``ieee``) or TF32 dots,
fused or three-kernel backward, the autotuner on or its first config only (``HPGA_AUTOTUNE=0``,
what the short GPU runs used), against features + torch SDPA; and the bilinear fused / unfused.

    python3 scripts/kernel_sweep.py OUT.json [--budget-s 200]

Run on the GPU host (``bash scripts/offline_host.sh python scripts/kernel_sweep.py ...``).
Medians of ``triton.testing.do_bench``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("HPGA_AUTOTUNE", "1")

import functools  # noqa: E402
import importlib  # noqa: E402
import pathlib  # noqa: E402

import torch  # noqa: E402
import triton  # noqa: E402

from hpga_fast.atomic import atomic_write  # noqa: E402

# (the package exports functions under the modules' names: import the modules themselves)
A = importlib.import_module("hpga_kernels.attention")
GB = importlib.import_module("hpga_kernels.geometric_bilinear")
EL = importlib.import_module("hpga_kernels.equi_linear")
make_inputs = importlib.import_module("hpga_fast.profile.cases.attention").make_inputs

# tag -> ((B, H, Hk, N, M, C, Cv, S, Sv), distance_aware): the three networks' attention calls
ATTN = {
    "hpga_u-encoder": ((256, 4, 4, 16, 16, 4, 4, 8, 8), False),
    "hpga_u-decoder": ((106, 4, 4, 48, 48, 4, 4, 8, 8), False),
    "pgatr-denoiser": ((256, 8, 8, 64, 64, 8, 8, 16, 16), False),
}
# tag -> (x shape, in_s, 4h): the bilinear calls
BILINEAR = {
    "hpga_u-encoder": ((256, 16, 16), 32, 64),
    "pgatr-denoiser": ((256, 64, 64), 128, 256),
}
# tag -> (rows, in_mv, in_s, out_mv, out_s): the equi-linear calls (attention projections and
# the block MLP's output layer; rows = batch x tokens)
LINEAR = {
    "hpga_u-encoder-proj": (4096, 16, 32, 16, 32),
    "hpga_u-encoder-lin": (4096, 32, 64, 16, 32),
    "hpga_u-decoder-proj": (5088, 16, 32, 16, 32),
    "pgatr-denoiser-proj": (16384, 64, 128, 64, 128),
    "pgatr-denoiser-lin": (16384, 128, 256, 64, 128),
}


def _set_single(tuners, single: bool, full: dict):
    for t in tuners:
        t.configs = full[id(t)][:1] if single else list(full[id(t)])
        t.cache.clear()


def _time(fn, grad: bool, inputs):
    def run():
        out = fn()
        if grad:
            outs = [o for o in (out if isinstance(out, tuple) else (out,)) if o is not None]
            torch.autograd.backward(outs, [torch.ones_like(o) for o in outs])
            for x in inputs:
                if x is not None:
                    x.grad = None

    run()  # autotune / compile outside the timing
    torch.cuda.synchronize()
    return triton.testing.do_bench(run, warmup=25, rep=100, return_mode="median")


def _graph_time(fn, inputs) -> float:
    """fwd+bwd replayed as one captured CUDA graph: GPU time without the host's launch cost
    (the eager numbers at hPGA-DP sizes are host-bound)."""
    from hpga_fast.profile.common import graph_replay_ms

    leaves = [x for x in inputs if x is not None and x.requires_grad]

    def run():
        out = fn()
        outs = [o for o in (out if isinstance(out, tuple) else (out,)) if o is not None]
        torch.autograd.grad(outs, leaves, [torch.ones_like(o) for o in outs], allow_unused=True)

    return graph_replay_ms(run)


def _fail(msg: str) -> None:
    sys.stderr.write(f"kernel_sweep: {msg}\n")
    raise SystemExit(2)


def _tags(flag: str, value: str, known) -> list[str]:
    tags = [t for t in value.split(",") if t]
    for t in tags:
        if t not in known:
            _fail(f"unknown shape {t!r} in {flag} (one of {', '.join(known)})")
    return tags


def _check_variants(a) -> None:
    """Every variant name is known before the first timing (a sweep is minutes of GPU time)."""
    for v in [v for v in a.variants.split(",") if v]:
        parts = v.split("/")
        ok = v == "sdpa" or (
            len(parts) in (2, 3) and parts[0] in ("ieee", "tf32", "auto")
            and parts[1] in ("fused", "default", "split") and parts[2:] in ([], ["cfg0"])
        )  # fmt: skip
        if not ok:
            _fail(f"unknown attention variant {v!r} in --variants (PREC/BWD[/cfg0] or sdpa)")
    for v in [v for v in a.bilinear_variants.split(",") if v]:
        if v not in ("fused", "unfused", "fused-cfg0", "unfused-cfg0"):
            _fail(f"unknown bilinear variant {v!r} in --bilinear-variants")
    for v in [v for v in a.linear_variants.split(",") if v]:
        if v not in ("triton", "triton-cfg0", "torch"):
            _fail(f"unknown equi-linear variant {v!r} in --linear-variants")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the JSON written (rewritten after every row)")
    ap.add_argument("--budget-s", type=float, default=200.0, help="stop after this many s")
    ap.add_argument("--shapes", default=",".join(ATTN), help="attention shape tags")
    ap.add_argument(
        "--variants",
        default="ieee/fused,auto/default,tf32/split,sdpa",
        help="attention variants PREC/BWD[/cfg0]: PREC ieee | tf32 | auto (follow allow_tf32), "
        "BWD fused (fused backward wherever it fits, the old rule) | default | split (never "
        "fused); /cfg0 = the autotuner's first config only; or sdpa",
    )
    ap.add_argument("--no-bilinear", action="store_true")
    ap.add_argument("--graph", action="store_true",
                    help="also time fwd+bwd as one captured CUDA graph (fwdbwd_graph_ms)")
    ap.add_argument("--bilinear-shapes", default=",".join(BILINEAR))
    ap.add_argument("--bilinear-variants", default="fused,unfused,fused-cfg0,unfused-cfg0")
    ap.add_argument(
        "--linear-shapes", default="", help=f"equi-linear shape tags ({','.join(LINEAR)})"
    )
    ap.add_argument(
        "--linear-variants", default="triton,triton-cfg0,torch",
        help="equi-linear impls: triton (folded GEMM, autotuned), torch (cuBLAS on the folded "
        "weight); -cfg0 = the autotuner's first config",
    )
    a = ap.parse_args(argv)
    _tags("--shapes", a.shapes, ATTN)
    _tags("--bilinear-shapes", a.bilinear_shapes, BILINEAR)
    _tags("--linear-shapes", a.linear_shapes, LINEAR)
    _check_variants(a)
    if pathlib.Path(a.out).exists():
        _fail(f"{a.out!r} exists; not overwriting it")
    if not torch.cuda.is_available():
        _fail("needs a CUDA device (it times kernels on the GPU)")
    t0 = time.time()
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    res = {"card": torch.cuda.get_device_name(), "torch": torch.__version__,
           "triton": triton.__version__, "command": " ".join(sys.argv), "rows": []}  # fmt: skip

    def save():
        atomic_write(pathlib.Path(a.out), json.dumps(res, indent=1))

    def measure(row, fn, inputs, tuners=()):
        """Time one variant into ``row`` (an error is recorded and the sweep goes on)."""
        try:
            row["fwd_ms"] = _time(fn, False, inputs)
            row["fwdbwd_ms"] = _time(fn, True, inputs)
            if a.graph:
                try:
                    row["fwdbwd_graph_ms"] = _graph_time(fn, inputs)
                except Exception as e:  # noqa: BLE001 - a failed capture is recorded
                    row["graph_error"] = f"{type(e).__name__}: {e}"[:300]
                    torch.cuda.synchronize()
            if tuners:
                row["configs"] = {
                    t.fn.__name__: [str(c) for c in t.cache.values()] for t in tuners if t.cache
                }
        except Exception as e:  # noqa: BLE001 - recorded, the sweep goes on
            row["error"] = f"{type(e).__name__}: {e}"[:300]
        print(json.dumps(row), flush=True)
        res["rows"].append(row)
        save()

    def spent() -> bool:
        if time.time() - t0 > a.budget_s:
            print("budget spent: stop", flush=True)
            return True
        return False

    names = ["_attn_fwd_kernel", "_attn_bwd_kernel", "_attn_bwd_dkdv_kernel", "_attn_bwd_dq_kernel"]
    att = [getattr(A, n) for n in names]
    bil = [getattr(GB, n) for n in dir(GB) if isinstance(getattr(GB, n), triton.runtime.Autotuner)]
    lin = [getattr(EL, n) for n in dir(EL) if isinstance(getattr(EL, n), triton.runtime.Autotuner)]
    full = {id(t): list(t.configs) for t in att + bil + lin}
    max_tile = A.FUSED_BWD_MAX_TILE
    tiles = {"fused": 1 << 30, "default": max_tile, "split": 0}

    for tag in [t for t in a.shapes.split(",") if t]:
        shape, da = ATTN[tag]
        args, kw = make_inputs(shape, distance_aware=da)
        kw["distance_aware"] = da
        for variant in a.variants.split(","):
            if spent():
                save()
                return 0
            parts = variant.split("/")
            impl = "sdpa" if parts[0] == "sdpa" else "triton"
            if impl == "triton":
                A.FP32_DOT_PRECISION = None if parts[0] == "auto" else parts[0]
                A.FUSED_BWD_MAX_TILE = tiles[parts[1]]
            _set_single(att, parts[-1] == "cfg0", full)
            fn = functools.partial(A.geometric_attention, *args, **kw, impl=impl)
            measure({"op": "attention", "shape": tag, "variant": variant}, fn, args, att)
    A.FP32_DOT_PRECISION, A.FUSED_BWD_MAX_TILE = None, max_tile
    _set_single(att, False, full)
    for tag in [] if a.no_bilinear else [t for t in a.bilinear_shapes.split(",") if t]:
        xs, ins, h4 = BILINEAR[tag]
        x = torch.randn(*xs, 16, device="cuda").requires_grad_()
        s = torch.randn(*xs[:-1], ins, device="cuda").requires_grad_()
        coeffs = (torch.randn(h4, xs[-1], 9, device="cuda") / xs[-1] ** 0.5).requires_grad_()
        ref = torch.randn(xs[0], 1, 16, device="cuda")
        bias = torch.randn(h4, device="cuda").requires_grad_()
        w = (torch.randn(h4, ins, device="cuda") / ins**0.5).requires_grad_()
        for variant in a.bilinear_variants.split(","):
            if spent():
                save()
                return 0
            _set_single(bil, variant.endswith("cfg0"), full)
            fn = functools.partial(GB.geometric_bilinear, x, s, coeffs, ref, bias, w,
                                   fused=variant.startswith("fused"))  # fmt: skip
            row = {"op": "geometric_bilinear", "shape": tag, "variant": variant}
            measure(row, fn, [x, s, coeffs, bias, w])
    _set_single(bil, False, full)
    for tag in [t for t in a.linear_shapes.split(",") if t]:
        m, ci, si, co, so = LINEAR[tag]
        dev = "cuda"
        x = torch.randn(m, ci, 16, device=dev).requires_grad_()
        s = torch.randn(m, si, device=dev).requires_grad_()
        ws = [(torch.randn(*sh, device=dev) / sh[1] ** 0.5).requires_grad_()
              for sh in ((co, ci, 9), (co, si), (so, ci), (so, si))]  # fmt: skip
        bias = torch.zeros(co, device=dev).requires_grad_()
        b_s = torch.zeros(so, device=dev).requires_grad_()
        dense_macs = m * (16 * ci + si) * (16 * co + so)
        for variant in a.linear_variants.split(","):
            if spent():
                save()
                return 0
            _set_single(lin, variant.endswith("cfg0"), full)
            fn = functools.partial(
                EL.equi_linear_mixed, x, s, ws[0], bias, ws[1], ws[2], ws[3], b_s,
                impl=variant.split("-")[0],
            )
            row = {"op": "equi_linear_mixed", "shape": tag, "variant": variant,
                   "dense_gmac": dense_macs / 1e9}  # fmt: skip
            measure(row, fn, [x, s, *ws, bias, b_s], lin)
    res["wall_s"] = time.time() - t0
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
