"""What every profile command shares: the card's name, CUDA-event timing, CUDA-graph capture,
and the markdown block writer for ``--readme FILE``."""

from __future__ import annotations

import pathlib
import re
from collections.abc import Callable

import torch

from hpga_fast.atomic import atomic_write

__all__ = [
    "PROFILING",
    "ROOT",
    "bench_ms",
    "capture_graph",
    "card_name",
    "copy_bandwidth_gbs",
    "event_time_us",
    "graph_replay_ms",
    "peak_mb",
    "tensors",
    "update_readme_section",
]

ROOT = pathlib.Path(__file__).resolve().parents[2]
PROFILING = ROOT / "profiling"


def card_name() -> str:
    """Short name of the visible card (``"h100"``, ``"h200"``, ...; ``"cpu"`` without one)."""
    if not torch.cuda.is_available():
        return "cpu"
    name = torch.cuda.get_device_name().lower()
    for key in ("h200", "h100", "a100", "l40s", "4090"):
        if key in name:
            return key
    return re.sub(r"[^a-z0-9]+", "-", name).strip("-")


def bench_ms(fn: Callable[[], object], warmup_ms: int = 25, rep_ms: int = 100) -> float:
    """Median milliseconds of ``fn`` (CUDA events on GPU; perf_counter with sync on CPU)."""
    if torch.cuda.is_available():
        import triton.testing

        return float(
            triton.testing.do_bench(fn, warmup=warmup_ms, rep=rep_ms, return_mode="median")
        )
    import statistics
    import time

    fn()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def copy_bandwidth_gbs(nbytes: int = 1 << 30) -> float:
    """Device-to-device copy bandwidth (bytes read + bytes written per second), in GB/s."""
    if not torch.cuda.is_available():
        return float("nan")
    src = torch.empty(nbytes // 4, dtype=torch.float32, device="cuda").uniform_()
    dst = torch.empty_like(src)
    ms = bench_ms(lambda: dst.copy_(src))
    return 2 * nbytes / ms / 1e6


def tensors(obj) -> list[torch.Tensor]:
    """The tensors of a (nested) tensor / list / tuple / dict, in order."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, (list, tuple)):
        return [t for o in obj for t in tensors(o)]
    if isinstance(obj, dict):
        return [t for o in obj.values() for t in tensors(o)]
    return []


def peak_mb(run: Callable[[], object]) -> float:
    """Peak memory (MiB above what was allocated before) of one ``run()``; NaN on a CPU."""
    if not torch.cuda.is_available():
        return float("nan")
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    run()
    torch.cuda.synchronize()
    return (torch.cuda.max_memory_allocated() - base) / 2**20


def event_time_us(e, device: bool) -> float:
    """Self time of a profiler average (the attribute names moved between torch versions)."""
    names = (
        ("self_device_time_total", "self_cuda_time_total") if device else ("self_cpu_time_total",)
    )
    for n in names:
        v = getattr(e, n, None)
        if v is not None:
            return float(v)
    return 0.0


def capture_graph(run, calls: int = 1) -> torch.cuda.CUDAGraph:
    """``calls`` calls of ``run`` captured as one CUDA graph, after three warm-up calls on a side
    stream (autotuning and compilation happen there, not inside the capture)."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(3):
            run()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        for _ in range(calls):
            run()
    return graph


def graph_replay_ms(run) -> float:
    """Capture ``run`` (one fwd+bwd) in a CUDA graph and time its replays.

    Outside a ``fold_cache`` scope (none is open here) every equi-linear call folds its weight,
    so the folds are part of the graph, as in a training step whose optimizer changes the weights.
    """
    return bench_ms(capture_graph(run).replay)


def update_readme_section(section: str, body: str, readme: pathlib.Path) -> None:
    """Replace the block between ``<!-- section:start -->`` and ``<!-- section:end -->`` of
    ``readme`` (appended when absent; the file is created when missing)."""
    text = readme.read_text() if readme.exists() else "# Profiling results\n"
    start, end = f"<!-- {section}:start -->", f"<!-- {section}:end -->"
    block = f"{start}\n{body}{end}"
    if start in text and end in text:
        text = text[: text.index(start)] + block + text[text.index(end) + len(end) :]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    atomic_write(readme, text)
