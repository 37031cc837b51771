"""Host-side helpers shared by the row-wise multivector kernels (gp, outer, join, inner, bilinear).

The kernels see every operand as a 2-D ``(rows, 16)`` view with a row stride and a component
stride, so contiguous tensors, strided views and stride-0 broadcasts pass without a copy; only a
broadcast that cannot be expressed with one row stride (e.g. ``(B, 1, 16)`` against
``(B, C, 16)``) is materialised.
"""

from __future__ import annotations

import os

import torch
import triton

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
# One autotune config per kernel: always under the interpreter (fast CPU tests), and on a GPU when
# HPGA_AUTOTUNE=0 (quick start-up, e.g. the equivalence suite at real shapes, which otherwise
# compiles every config for every new shape). Read at import.
SINGLE_CONFIG = INTERPRET or os.environ.get("HPGA_AUTOTUNE", "1") == "0"

# Per-config benchmark of the autotuner, in ms. Triton's default (25 ms warm-up + 100 ms timed per
# config) made the first hPGA-U training epoch on an H100 take ~300 s (dozens of kernels x shape
# buckets x 8 configs); these kernels run for microseconds, so short runs rank configs as well.
TUNE_WARMUP_MS = float(os.environ.get("HPGA_TUNE_WARMUP_MS", "5"))
TUNE_REP_MS = float(os.environ.get("HPGA_TUNE_REP_MS", "20"))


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


def check_mv(t: torch.Tensor, name: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < 1 or t.shape[-1] != 16:
        raise ValueError(f"{name} must have shape (..., 16), got {tuple(t.shape)}")


def as_rows(t: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """``t`` broadcast to ``shape (..., 16)`` as a ``(rows, 16)`` view; copies only when needed."""
    if tuple(t.shape) != tuple(shape):
        t = t.expand(shape)
    try:
        return t.view(-1, 16)
    except RuntimeError:
        return t.reshape(-1, 16)


def reduce_to(g: torch.Tensor, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
    """Gradient of a broadcast input: sum ``g`` over the broadcast dims, cast to the input dtype."""
    if tuple(g.shape) != tuple(shape):
        g = g.sum_to_size(shape)
    return g.to(dtype)


def needs_i64(n_rows: int, *row_strides: int) -> bool:
    """Whether row offsets can overflow int32 (then the kernels index in int64)."""
    return n_rows * max([16, *[abs(s) for s in row_strides]]) >= 2**31 - 1


def env_choice(name: str, choices: tuple[str, ...], default: str) -> str:
    """The value of the switch ``name`` (read at each call, so tests can set it), one of
    ``choices``; anything else raises a ValueError naming the variable and the value."""
    v = os.environ.get(name, default)
    if v not in choices:
        raise ValueError(f"{name} must be {'|'.join(choices)}, got {v!r}")
    return v


def check_transposed_out(at_out: torch.Tensor | None, rows: int, m: int) -> None:
    """``at_out`` of a GEMM that also stores its A operand transposed: (≥ rows, ≥ m) with unit
    column stride, or None."""
    if at_out is not None and (at_out.shape[0] < rows or at_out.shape[1] < m
                               or at_out.stride(1) != 1):  # fmt: skip
        raise ValueError(f"at_out must be (>= {rows}, >= {m}) with unit column stride, got "
                         f"{tuple(at_out.shape)} strides {at_out.stride()}")  # fmt: skip


def autotuners() -> list:
    """``(module.name, Autotuner)`` of every autotuned kernel of the package."""
    import importlib
    import pkgutil

    from triton.runtime.autotuner import Autotuner

    pkg = importlib.import_module(__package__)
    found = []
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("_bench"):
            continue
        mod = importlib.import_module(f"{__package__}.{info.name}")
        found += [(f"{info.name}.{name}", obj) for name, obj in vars(mod).items()
                  if isinstance(obj, Autotuner)]  # fmt: skip
    return found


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


def row_configs(blocks=(128, 256, 512, 1024), warps=(4, 8)) -> list[triton.Config]:
    """Autotune configs of the row kernels (one config under the interpreter: fast CPU tests)."""
    configs = [triton.Config({"BLOCK": b}, num_warps=w) for b in blocks for w in warps]
    return configs[:1] if SINGLE_CONFIG else configs


def float_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dt = tensors[0].dtype
    for t in tensors[1:]:
        dt = torch.promote_types(dt, t.dtype)
    if dt not in (torch.float32, torch.bfloat16, torch.float16):
        raise TypeError(f"the Triton kernels take float32/bfloat16/float16 inputs, got {dt}")
    return dt


def dot_f32(dtype: torch.dtype) -> bool:
    """Whether a GEMM kernel must upcast its operands for ``tl.dot``: Triton 3.9's interpreter
    computes tl.dot on bf16 operands wrongly (garbage magnitudes), so under the interpreter they
    run upcast (bf16 products are exact in fp32: the result equals a bf16 tensor-core dot with
    fp32 accumulation). Never on a GPU."""
    return INTERPRET and dtype in (torch.bfloat16, torch.float16)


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
