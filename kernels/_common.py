"""Host-side helpers every kernel module of the package uses: buffers, grid arithmetic, the
autotuner's benchmark, device facts.
"""

from __future__ import annotations

import torch
import triton

from ._config import INTERPRET

# Per-config benchmark of the autotuner, in ms. Triton's default (25 ms warm-up + 100 ms timed per
# config) made the first hPGA-U training epoch on an H100 take ~300 s (dozens of kernels x shape
# buckets x 8 configs); these kernels run for microseconds, so short runs rank configs as well.
TUNE_WARMUP_MS = 5.0
TUNE_REP_MS = 20.0


def tune_bench(kernel_call, quantiles=None, **kwargs):
    """The ``do_bench`` every ``triton.autotune`` here uses (short runs, see `TUNE_REP_MS`)."""
    return triton.testing.do_bench(
        kernel_call, warmup=TUNE_WARMUP_MS, rep=TUNE_REP_MS, quantiles=quantiles, **kwargs
    )


# Test hook: when True every output/gradient buffer the launchers allocate starts as NaN, so an
# element a kernel forgets to write fails the equivalence tests instead of passing by luck.
POISON = False


def empty(shape, device, dtype) -> torch.Tensor:
    """``torch.empty``, NaN-filled when `POISON` is set (tests only)."""
    t = torch.empty(shape, device=device, dtype=dtype)
    if POISON and t.is_floating_point():
        t.fill_(float("nan"))
    return t


def cdiv(a: int, b: int) -> int:
    """``ceil(a / b)`` for the launchers' grids. Triton's own ``triton.cdiv`` is a
    ``ConstexprFunction`` in recent releases, ≈ 2 µs per host call; eager steps make hundreds."""
    return -(-a // b)


def next_pow2(n: int) -> int:
    """Smallest power of two ≥ n (0 for n ≤ 0), as ``triton.next_power_of_2``, in plain Python."""
    return 1 << (n - 1).bit_length() if n > 0 else 0


def bucket(n: int) -> int:
    """Power-of-two bucket of a row count: the autotune key, so a new batch size reuses configs."""
    return next_pow2(max(int(n), 1))


def dot_f32(dtype: torch.dtype) -> bool:
    """Whether a GEMM kernel must upcast its operands for ``tl.dot``: Triton 3.9's interpreter
    computes tl.dot on bf16 operands wrongly (garbage magnitudes), so under the interpreter they
    run upcast (bf16 products are exact in fp32: the result equals a bf16 tensor-core dot with
    fp32 accumulation). Never on a GPU."""
    return INTERPRET and dtype in (torch.bfloat16, torch.float16)


def check_transposed_out(at_out: torch.Tensor | None, rows: int, m: int) -> None:
    """``at_out`` of a GEMM that also stores its A operand transposed: (≥ rows, ≥ m) with unit
    column stride, or None."""
    if at_out is not None and (at_out.shape[0] < rows or at_out.shape[1] < m
                               or at_out.stride(1) != 1):  # fmt: skip
        raise ValueError(f"at_out must be (>= {rows}, >= {m}) with unit column stride, got "
                         f"{tuple(at_out.shape)} strides {at_out.stride()}")  # fmt: skip


def num_sms(device: torch.device) -> int:
    """Streaming multiprocessors of ``device`` (4 off CUDA): sizes the split-K grids."""
    if device.type != "cuda":
        return 4
    idx = device.index if device.index is not None else torch.cuda.current_device()
    n = _SMS.get(idx)
    if n is None:  # (the property lookup costs microseconds; launchers ask on every call)
        n = _SMS[idx] = torch.cuda.get_device_properties(idx).multi_processor_count
    return n


_SMS: dict[int, int] = {}


def autotuners() -> list:
    """``(module.name, Autotuner)`` of every autotuned kernel of the package."""
    import importlib
    import pkgutil

    from triton.runtime.autotuner import Autotuner

    pkg = importlib.import_module(__package__)
    # public modules first, each tuner once: a kernel defined in a private module and imported
    # by its front module (``attention`` from ``_attention_fwd``) is listed under the front's name
    infos = sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: (i.name[0] == "_", i.name))
    found, seen = [], set()
    for info in infos:
        if info.name.startswith("_bench"):
            continue
        mod = importlib.import_module(f"{__package__}.{info.name}")
        for name, obj in vars(mod).items():
            if isinstance(obj, Autotuner) and id(obj) not in seen:
                seen.add(id(obj))
                found.append((f"{info.name}.{name}", obj))
    return found
