"""The dispatch front that the ``nn`` layers call: one function per PGA primitive, five backends.

- ``reference``: the torch functions of ``hpga_fast.pga`` (the float64 oracle of every test).
- ``dense``: the same math in fast torch forms (``hpga_fast.pga.dense``: folded dense GEMMs,
  fused attention).
- ``native``: ``dense`` with C kernels for the bilinear products, the equi-linear layers, the
  attention features, the layer norm and the gated GELU (``hpga_fast.pga.native``, compiled
  once per machine with the system C compiler; the default on CPU where one is found, where
  training and sampling run it).
- ``compile``: ``torch.compile`` of the reference functions.
- ``triton``: the fused kernels of ``hpga_kernels`` (the default on CUDA). Asking for it where
  Triton cannot run raises `BackendUnavailable`; there is no silent fallback.

Select with ``with hpga_fast.backend("triton"): ...``, `set_backend`, or the ``HPGA_BACKEND``
environment variable (``auto`` = pick per device: ``triton`` on CUDA, ``native`` elsewhere, or
``dense`` where the native kernels cannot be built: no C compiler; a warning says so once).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import importlib
import logging
import os

import torch

from hpga_fast.pga import dense as _D
from hpga_fast.pga import functional as _F
from hpga_fast.pga import layers as _L
from hpga_fast.pga import native as _N
from hpga_fast.pga import native_lib as _native_lib

BACKENDS = ("reference", "dense", "native", "compile", "triton")
log = logging.getLogger(__name__)
_active: contextvars.ContextVar[str | None] = contextvars.ContextVar("hpga_backend", default=None)


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run here (e.g. ``triton`` without CUDA or Triton)."""


def _validate(name: str | None) -> str | None:
    if name is None or name == "auto":
        return None
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {BACKENDS} or 'auto'")
    return name


def _check_available(name: str | None) -> None:
    if name == "triton":
        triton_status(raise_error=True)
    elif name == "native":
        native_status(raise_error=True)


def set_backend(name: str | None) -> None:
    """Set the backend for this context (``None``/``'auto'``: native on CPU, triton on CUDA)."""
    name = _validate(name)
    _check_available(name)
    _active.set(name)


@contextlib.contextmanager
def backend(name: str | None):
    """Context manager selecting the backend, e.g. ``with backend("reference"): ...``."""
    name = _validate(name)
    _check_available(name)
    token = _active.set(name)
    try:
        yield
    finally:
        _active.reset(token)


def _interpret() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@functools.lru_cache(maxsize=1)
def _triton_import_error() -> str | None:
    try:
        importlib.import_module("triton")
    except Exception as exc:  # noqa: BLE001 - any import failure means "unavailable"
        return f"triton is not importable ({exc})"
    return None


def triton_status(raise_error: bool = False) -> str | None:
    """None when the triton backend can run here, else the reason."""
    reason = _triton_import_error()
    if reason is None and not (torch.cuda.is_available() or _interpret()):
        reason = "no CUDA device (TRITON_INTERPRET=1 runs the kernels in the interpreter)"
    if reason and raise_error:
        raise BackendUnavailable(f"backend 'triton' cannot run here: {reason}")
    return reason


def native_status(raise_error: bool = False) -> str | None:
    """None when the native backend's C kernels are built and load here, else the reason."""
    reason = _native_lib.status()
    if reason and raise_error:
        raise BackendUnavailable(f"backend 'native' cannot run here: {reason}")
    return reason


@functools.lru_cache(maxsize=1)
def _cpu_default() -> str:
    reason = native_status()
    if reason is None:
        return "native"
    log.warning("the CPU runs the 'dense' backend, about 3x slower than 'native': %s", reason)
    return "dense"


def get_backend(x: torch.Tensor | None = None) -> str:
    """The backend that an op on tensor ``x`` would use now."""
    name = _active.get()
    if name is None:
        name = _validate(os.environ.get("HPGA_BACKEND") or None)
        _check_available(name)
    if name is not None:
        return name
    if x is not None and x.is_cuda:
        return "triton" if triton_status() is None else "dense"
    return _cpu_default()


# name -> reference implementation
_REFERENCE = {
    "geometric_product": _F.geometric_product,
    "outer_product": _F.outer_product,
    "join": _F.join,
    "inner_product": _F.inner_product,
    "equi_linear": _F.equi_linear,
    "equi_linear_mixed": _L.equi_linear_mixed,
    "equi_layer_norm": _L.equi_layer_norm,
    "equi_layer_norm_with_skip": _L.equi_layer_norm_with_skip,
    "gated_gelu": _L.gated_gelu,
    "geometric_bilinear": _L.geometric_bilinear,
    "geometric_attention": _L.geometric_attention,
    "packed_geometric_attention": _L.packed_geometric_attention,
    "pgatr_block": _L.pgatr_block,
}


# name -> fast torch form (the same math; tests/test_dense.py holds it to the reference)
_DENSE = {name: getattr(_D, name) for name in _REFERENCE}
# name -> the native backend's (its C kernels, else the dense forms it shares)
_NATIVE = {name: getattr(_N, name) for name in _REFERENCE}


@functools.cache
def _compiled(name: str):
    return torch.compile(_REFERENCE[name], dynamic=None)


@functools.cache
def _triton_impl(name: str):
    mod = importlib.import_module("hpga_kernels")
    fn = getattr(mod, name, None)
    if fn is None:
        raise BackendUnavailable(f"backend 'triton' has no kernel for {name!r} yet")
    return fn


def _dispatch(name: str, x: torch.Tensor, *args, **kwargs):
    b = get_backend(x)
    if b == "reference":
        fn = _REFERENCE[name]
    elif b == "dense":
        fn = _DENSE[name]
    elif b == "native":
        fn = _NATIVE[name]
    elif b == "compile":
        _F.warm_tables(x)  # the derived tables exist before the trace reads them
        fn = _compiled(name)
    else:
        if not (x.is_cuda or _interpret()):
            raise BackendUnavailable(
                f"backend 'triton' got a tensor on {x.device}; the kernels need CUDA tensors "
                "(or TRITON_INTERPRET=1 for the interpreter)"
            )
        fn = _triton_impl(name)
    return fn(x, *args, **kwargs)


def _make(name: str):
    ref = _REFERENCE[name]

    def op(x, *args, **kwargs):
        return _dispatch(name, x, *args, **kwargs)

    op.__name__ = name
    op.__qualname__ = name
    op.__doc__ = f"Dispatching front of ``{ref.__module__}.{name}``.\n\n{ref.__doc__ or ''}"
    return op


geometric_product = _make("geometric_product")
outer_product = _make("outer_product")
join = _make("join")
inner_product = _make("inner_product")
equi_linear = _make("equi_linear")
equi_linear_mixed = _make("equi_linear_mixed")
equi_layer_norm = _make("equi_layer_norm")
equi_layer_norm_with_skip = _make("equi_layer_norm_with_skip")
gated_gelu = _make("gated_gelu")
geometric_bilinear = _make("geometric_bilinear")
geometric_attention = _make("geometric_attention")
packed_geometric_attention = _make("packed_geometric_attention")
pgatr_block = _make("pgatr_block")

# Whether a P-GATr block whose shape fits runs as the fused block kernels on the triton backend
# (``hpga_kernels.pgatr_block``); off only to time or test the per-op kernels against them.
_fused_blocks: contextvars.ContextVar[bool] = contextvars.ContextVar("fused_blocks", default=True)


@contextlib.contextmanager
def fused_blocks(enabled: bool):
    """Scope in which ``PGATrBlock`` does (True, the default) or does not use the fused block
    kernels; the per-op kernels run otherwise. For timing and testing the two paths."""
    token = _fused_blocks.set(bool(enabled))
    try:
        yield
    finally:
        _fused_blocks.reset(token)


def fuses_block(x: torch.Tensor, shape: tuple[int, ...]) -> bool:
    """Whether a block of ``shape`` (tokens, channels, scalars, heads, kv heads, per-head mv and
    scalar channels) on ``x``'s device runs as the fused block kernels."""
    if not _fused_blocks.get() or get_backend(x) != "triton":
        return False
    mod = importlib.import_module("hpga_kernels.pgatr_block")
    return mod.fits(mod.BlockShape(*shape))


@contextlib.contextmanager
def frozen_weights():
    """Scope in which layer weights do not change, so backends may reuse work derived from them.

    The triton backend then keeps each equi-linear layer's folded weight matrix across calls
    (``hpga_kernels.fold_cache``); samplers wrap their denoising loop in it. Do not update the
    weights inside (an optimizer step, ``load_state_dict``). Elsewhere it is a no-op; it never
    imports Triton where Triton is unavailable.
    """
    if triton_status() is not None:
        yield
        return
    with importlib.import_module("hpga_kernels").fold_cache():
        yield


# How fp32 matmuls and convolutions run. A profile or a training run sets one mode for every
# network alike: torch's own defaults are mixed (cuDNN convolutions in TF32, matmuls exact), which
# would give a convolutional U-Net tensor cores while the P-GATr GEMMs ran in exact fp32.
FP32_PRECISIONS = ("torch", "tf32", "ieee")


def set_fp32_precision(mode: str) -> None:
    """Set the fp32 math of torch matmuls, cuDNN convolutions and the Triton GEMMs together.

    Parameters
    ----------
    mode : {"torch", "tf32", "ieee"}
        ``"torch"`` leaves torch's settings as they are (by default: cuDNN convolutions in TF32,
        matmuls and the Triton equi-linear / bilinear / attention dots in exact fp32); ``"tf32"``
        uses TF32 tensor cores for all of them; ``"ieee"`` exact fp32 for all of them. bf16
        inputs are not affected.
    """
    if mode not in FP32_PRECISIONS:
        raise ValueError(f"fp32 precision must be one of {FP32_PRECISIONS}, got {mode!r}")
    if mode == "torch":
        return
    on = mode == "tf32"
    torch.backends.cuda.matmul.allow_tf32 = on  # the Triton GEMMs follow this flag
    torch.backends.cudnn.allow_tf32 = on


# Elementwise sign flips and gathers are not kernels: every backend uses the torch versions.
dual = _F.dual
reverse = _F.reverse
grade_involution = _F.grade_involution
grade_project = _F.grade_project
sandwich = _F.sandwich

__all__ = [
    "BACKENDS",
    "BackendUnavailable",
    "backend",
    "FP32_PRECISIONS",
    "dual",
    "equi_layer_norm",
    "equi_layer_norm_with_skip",
    "equi_linear",
    "equi_linear_mixed",
    "frozen_weights",
    "fused_blocks",
    "fuses_block",
    "gated_gelu",
    "geometric_attention",
    "geometric_bilinear",
    "geometric_product",
    "get_backend",
    "grade_involution",
    "grade_project",
    "inner_product",
    "join",
    "outer_product",
    "packed_geometric_attention",
    "pgatr_block",
    "reverse",
    "sandwich",
    "set_backend",
    "set_fp32_precision",
    "triton_status",
]
