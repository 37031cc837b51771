"""Where the host time of one eager P-GATr fwd+bwd goes (the PGATr benchmark row, triton backend).

The eager PGATr row is host-bound on an H100 (≈ 35–40 ms per step for ≈ 2.8 ms of kernels), so
its ratio to the reference backend is set by Python, autograd and Triton's launch path, not by
the kernels. This times eager steps (wall clock, synchronised), then runs the same steps under
cProfile and prints the functions with the most own time and the launch-path totals.

    python scripts/host_profile.py [--steps 20] [--batch 256] [--tokens 16] [--out prof.txt]
    python scripts/host_profile.py --device cpu --stub-launches --batch 2 --tokens 3   # no GPU

``--stub-launches`` (CPU only) runs the Triton kernels as no-ops under the interpreter, so that
what is timed is the Python around them. Diagnostic only: nothing here is a benchmark result.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--tokens", type=int, default=16)
    ap.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    ap.add_argument("--stub-launches", action="store_true",
                    help="CPU: Triton kernels as no-ops (interpreter), to time the Python only")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--out", help="write the full report here as well")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.warmup < 0:
        ap.error(f"--steps must be >= 1 and --warmup >= 0, got {a.steps} and {a.warmup}")
    if a.device == "cpu":
        if not a.stub_launches:
            ap.error("--device cpu needs --stub-launches (the triton backend has no CPU kernels)")
        os.environ["TRITON_INTERPRET"] = "1"
    elif a.stub_launches:
        ap.error("--stub-launches is for --device cpu")

    import torch

    import hpga_fast
    from hpga_fast.profile.kernels import pgatr_case

    if a.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda, but torch sees no CUDA device")
    if a.stub_launches:
        import hpga_kernels._fold
        import triton.runtime.interpreter as interp

        interp.InterpretedFunction.run = lambda self, *args, **kw: None
        hpga_kernels._fold.FOLD_IMPL = "triton"  # the code path CUDA takes
    sync = torch.cuda.synchronize if a.device == "cuda" else (lambda: None)

    with hpga_fast.backend("triton"):
        _, run = pgatr_case(torch.float32, a.device, a.batch, a.tokens)
        for _ in range(a.warmup):
            run()
        sync()
        t0 = time.perf_counter()
        for _ in range(a.steps):
            run()
        sync()
        wall = (time.perf_counter() - t0) / a.steps * 1e3
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(a.steps):
            run()
        sync()
        prof.disable()

    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf)
    total = st.total_tt / a.steps * 1e3
    head = (f"eager PGATr fwd+bwd ({a.batch}x{a.tokens}, {a.device}"
            f"{', launches stubbed' if a.stub_launches else ''}): {wall:.2f} ms/step wall, "
            f"{total:.2f} ms/step under cProfile")  # fmt: skip
    # own time by area: Triton's launch path, torch autograd, our kernels' Python, the rest
    areas: dict[str, float] = {}
    for (file, _line, _fn), (_cc, _nc, tt, _ct, _callers) in st.stats.items():
        area = ("triton" if "/triton/" in file else "torch" if "/torch/" in file
                else "hpga" if ("/kernels/" in file or "hpga_kernels/" in file
                                or "/hpga_fast/" in file)
                else "builtin" if file == "~" else "other")  # fmt: skip
        areas[area] = areas.get(area, 0.0) + tt
    area_line = "own time per step by area: " + ", ".join(
        f"{k} {v / a.steps * 1e3:.2f} ms" for k, v in sorted(areas.items(), key=lambda kv: -kv[1]))
    st.sort_stats("tottime").print_stats(a.top)
    report = "\n".join([head, area_line, buf.getvalue()])
    print(report)
    if a.out:
        from hpga_fast.atomic import atomic_write

        atomic_write(a.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
