"""One launch path for every kernel of the package: Triton's own on the first call of a
specialisation, the cached compiled kernel's launcher on every later one.

Why: an eager P-GATr fwd+bwd at hPGA-DP sizes makes ~145 launches for ~2.5 ms of GPU work, and
each ``kernel[grid](...)`` through Triton's ``JITFunction.run`` (argument binder, cache key, knobs
and hook lookups, launch metadata), behind an ``Autotuner`` for most of them, costs tens of µs of
host time: the eager step is host-bound (28 ms wall for 2.5 ms of kernels on an H100 host,
``profiling/results/host-profile-h100-session11.txt``).

`launch` keys a call by everything that decides which compiled kernel Triton would pick: the
kernel, the current device, each tensor argument's dtype and 16-byte alignment, every int, bool,
None and constexpr value exactly (a superset of Triton's ``== 1`` / ``% 16`` integer
specialisation and of every autotune key), floats by type only (Triton does not specialise on a
float's value). The first call of a key goes through Triton (compiling and autotuning as usual)
and keeps the ``CompiledKernel`` it returns, with the config the autotuner chose; later calls
rebuild the argument list in the kernel's parameter order and call the kernel's launcher
directly on the current stream (so CUDA-graph capture still sees the launches).

Not taken, and left to Triton every time: the interpreter (``TRITON_INTERPRET=1``), autotuned
kernels whose config has a ``pre_hook``, wrappers other than ``Autotuner`` (e.g. heuristics),
keys first called while Triton's launch hooks (``knobs.runtime.launch_enter_hook``, used by
profilers such as proton) were set, and tracing under ``torch.compile`` (Dynamo captures
``kernel[grid]`` calls itself). The hooks are looked at on a key's first call only: after setting
one, call ``hpga_kernels.clear_launch_cache()`` so that every launch sees it.

Measured (H200, triton 3.6, 2026-12-15; ``profiling/README.md``'s git history): the eager
PGATr fwd+bwd row 21.5 → 16.9 ms; on CUDA ``tests/kernels/test_launch.py`` checks that the
cached path gives bit-identical outputs and grads.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
from triton import knobs
from triton.runtime.autotuner import Autotuner

from ._config import INTERPRET

# the cached path (off under the interpreter, which has no compiled kernels to cache)
FAST = not INTERPRET

# stands for every float argument in a key: Triton compiles one kernel for any fp32 value
_FP = "<float>"

# (kernel, device, argument key...) -> _Entry, or None where the fast path does not apply
_CACHE: dict[tuple, _Entry | None] = {}


_compiling = torch.compiler.is_compiling


def _device() -> int:
    return torch.cuda.current_device()


def _stream(device: int) -> int:
    return torch._C._cuda_getCurrentRawStream(device)


def _hooks_set() -> bool:
    """Whether a launch hook is set (None, or an empty ``HookChain`` in newer Triton, is none)."""
    hooks = (getattr(knobs.runtime, n, None) for n in ("launch_enter_hook", "launch_exit_hook"))
    return any(h is not None and bool(getattr(h, "calls", True)) for h in hooks)


def _key_of(a: Any) -> Any:
    if isinstance(a, torch.Tensor):
        return (a.dtype, not a.data_ptr() & 15)
    return _FP if type(a) is float else a


class _Entry:
    """A compiled kernel and how to turn a call's arguments into its launcher's arguments."""

    __slots__ = ("run", "function", "packed", "n_args", "tail", "kw_slots", "meta")

    def __init__(self, compiled, names, args, kwargs, config_kwargs, defaults):
        self.run = compiled.run  # loads the module on first access
        self.function = compiled.function
        self.packed = compiled.packed_metadata
        self.n_args = len(args)
        values = dict(zip(names, args))
        for src in (kwargs, config_kwargs):
            values.update((k, v) for k, v in src.items() if k in defaults)
        missing = [n for n in names if n not in values and defaults[n] is inspect.Parameter.empty]
        if missing:
            raise TypeError(f"launch of {compiled!r}: no value for parameters {missing}")
        full = [values[n] if n in values else defaults[n] for n in names]
        # keyword arguments whose key is not their value (tensors, floats) change per call
        self.kw_slots = tuple((names.index(k), k) for k, v in kwargs.items()
                              if k in defaults and _key_of(v) is not v)  # fmt: skip
        for slot, _ in self.kw_slots:
            full[slot] = None  # filled per call; not kept alive here
        self.tail = full[self.n_args:]
        # what a callable grid reads: the constexprs and ints of this key; tensors and floats,
        # which differ per call and which no grid reads, are dropped (not kept alive)
        self.meta = {n: (None if isinstance(v, (torch.Tensor, float)) else v)
                     for n, v in zip(names, full)}  # fmt: skip


_SIGNATURES: dict[int, tuple[list[str], dict[str, Any]]] = {}


def _signature(jit) -> tuple[list[str], dict[str, Any]]:
    sig = _SIGNATURES.get(id(jit))
    if sig is None:
        params = inspect.signature(jit.fn).parameters
        sig = ([*params], {n: p.default for n, p in params.items()})
        _SIGNATURES[id(jit)] = sig
    return sig


def _triton_launch(fn, grid, args, kwargs):
    """Triton's own launch; returns the ``CompiledKernel`` it ran (None under the interpreter)."""
    return fn[grid](*args, **kwargs)


def _first_call(fn, grid, args, kwargs) -> _Entry | None:
    """Launch through Triton and return the entry for later calls of the same key (or None)."""
    compiled = _triton_launch(fn, grid, args, kwargs)
    config_kwargs: dict = {}
    jit = fn
    if isinstance(fn, Autotuner):
        cfg = getattr(fn, "best_config", None)
        if cfg is None or cfg.pre_hook is not None:
            return None
        config_kwargs, jit = cfg.all_kwargs(), fn.fn
    if compiled is None or isinstance(jit, Autotuner) or not hasattr(jit, "arg_names"):
        return None
    if hasattr(compiled, "result"):  # an asynchronous compile (newer Triton)
        compiled = compiled.result()
    if type(jit).__name__ == "Heuristics" or _hooks_set():
        return None
    names, defaults = _signature(jit)
    return _Entry(compiled, names, args, kwargs, config_kwargs, defaults)


def launch(fn, grid, *args, **kwargs) -> None:
    """``fn[grid](*args, **kwargs)`` with Triton's per-call host work done once per key.

    Parameters
    ----------
    fn : triton.JITFunction or triton.runtime.Autotuner
        The kernel, as ``fn[grid](...)`` would take it.
    grid : tuple of int, or callable
        The launch grid, or a function of the kernel's meta-parameters (constexprs, config
        values, int arguments) returning it.
    *args, **kwargs
        The kernel's arguments, as ``fn[grid](...)`` would take them (options such as
        ``num_warps`` included).
    """
    if not FAST or _compiling():  # under torch.compile, Dynamo captures the kernel[grid] call
        fn[grid](*args, **kwargs)
        return
    dev = _device()
    try:
        key = (fn, dev, *[_key_of(a) for a in args], *[(k, _key_of(v)) for k, v in kwargs.items()])
        entry = _CACHE.get(key, False)
    except TypeError:  # an unhashable constexpr: Triton's own path, every time
        fn[grid](*args, **kwargs)
        return
    if entry is False:
        _CACHE[key] = _first_call(fn, grid, args, kwargs)
        return
    if entry is None:
        fn[grid](*args, **kwargs)
        return
    vals = [*args, *entry.tail]
    for slot, name in entry.kw_slots:
        vals[slot] = kwargs[name]
    if callable(grid):
        grid = grid(entry.meta)
    n = len(grid)
    entry.run(grid[0], grid[1] if n > 1 else 1, grid[2] if n > 2 else 1, _stream(dev),
              entry.function, entry.packed, None, None, None, *vals)  # fmt: skip


def clear_launch_cache() -> None:
    """Forget every cached compiled kernel (the next call of each key goes through Triton)."""
    _CACHE.clear()
