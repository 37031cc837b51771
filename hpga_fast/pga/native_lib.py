"""Build and load the ``native`` backend's C kernels (:mod:`hpga_fast.pga.native_src`).

The library is compiled once per machine with the system C compiler (``$CC``, else ``cc``,
``gcc`` or ``clang``) at ``-O3 -march=native`` with OpenMP, into
``$XDG_CACHE_HOME/hpga_fast`` (default ``~/.cache/hpga_fast``; ``HPGA_NATIVE_CACHE`` names another
folder). The file name hashes the source, the compiler's version and the CPU's flags, so a cache
shared by machines with other CPUs never loads code built for another instruction set. The
build writes to a temporary file and renames it into place (a concurrent build by another
process is harmless). Compiling takes a few seconds.

:func:`status` is None when the library loads, else the reason (no compiler, the build failed);
the ``native`` backend refuses to run without it and ``auto`` then picks ``dense``.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

from hpga_fast.pga import native_src

__all__ = ["library", "status", "cache_dir"]

log = logging.getLogger(__name__)

FLAGS = ("-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-fno-math-errno")
# x86: 512-bit vectors where the CPU has them (gcc's -march=native prefers 256 on most Xeons);
# one multivector is then one register (measured 1.2-1.4x faster equi-linear fwd and bwd)
X86_FLAGS = ("-mprefer-vector-width=512",)
_P, _I64, _INT = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int


def cache_dir() -> Path:
    if os.environ.get("HPGA_NATIVE_CACHE"):
        return Path(os.environ["HPGA_NATIVE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hpga_fast"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _signatures(lib) -> None:
    for suf in ("f32", "f64"):
        for kind in native_src.PRODUCTS:
            getattr(lib, f"{kind}_fwd_{suf}").argtypes = [_P, _P, _P, _I64, _INT]
            getattr(lib, f"{kind}_bwd_{suf}").argtypes = [_P, _P, _P, _P, _P, _I64, _INT]
        dims = [_I64, _I64, _I64, _INT]
        getattr(lib, f"bilinear_fwd_{suf}").argtypes = [_P, _P, _P, _I64, _I64, _INT]
        getattr(lib, f"bilinear_bwd_{suf}").argtypes = [_P, _P, _P, _P, _P, _I64, _I64, _INT]
        getattr(lib, f"linear_fwd_{suf}").argtypes = [_P] * 6 + dims
        getattr(lib, f"linear_bwd_{suf}").argtypes = [_P] * 7 + dims
        getattr(lib, f"linear_fold_{suf}").argtypes = [_P, _P, _P, _I64]
        getattr(lib, f"linear_unfold_{suf}").argtypes = [_P, _P, _P, _I64]
        heads = [_I64] * 6 + [_INT, _INT]  # b, n, h, hk, c, sc, dist, nt
        getattr(lib, f"attn_features_fwd_{suf}").argtypes = [_P] * 5 + heads
        getattr(lib, f"attn_features_bwd_{suf}").argtypes = [_P] * 6 + heads
        real = ctypes.c_float if suf == "f32" else ctypes.c_double
        getattr(lib, f"norm_fwd_{suf}").argtypes = [_P, _P, _P, _I64, _I64, real, _INT]
        getattr(lib, f"norm_bwd_{suf}").argtypes = [_P, _P, _P, _P, _I64, _I64, real, _INT]
        getattr(lib, f"gelu_fwd_{suf}").argtypes = [_P, _P, _I64, real, _INT]
        getattr(lib, f"gelu_bwd_{suf}").argtypes = [_P, _P, _P, _I64, real, _INT]
        names = [f"{k}_{d}" for k in (*native_src.PRODUCTS, "bilinear", "linear", "norm", "gelu")
                 for d in ("fwd", "bwd")]  # fmt: skip
        names += ["linear_fold", "linear_unfold", "attn_features_fwd", "attn_features_bwd"]
        for name in names:
            getattr(lib, f"{name}_{suf}").restype = None


def _build(cc: str) -> Path:
    src = native_src.source()
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        cc_id = version.stdout.splitlines()[0] if version.stdout else cc
    except (OSError, subprocess.SubprocessError) as exc:
        raise RuntimeError(f"the C compiler {cc!r} does not run ({exc})") from None
    flags = FLAGS + (X86_FLAGS if platform.machine().lower() in ("x86_64", "amd64") else ())
    key = hashlib.sha256("\0".join([src, cc_id, " ".join(flags), _cpu_flags()]).encode())
    out = cache_dir() / f"native-{key.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hpga-native-") as tmp:
        c_file = Path(tmp) / "native.c"
        c_file.write_text(src)
        so_tmp = Path(tmp) / "native.so"
        log.info("compiling the native CPU kernels with %s (once per machine)", cc)
        proc = subprocess.run([cc, *flags, "-o", str(so_tmp), str(c_file), "-lm"],
                              capture_output=True, text=True)  # fmt: skip
        if proc.returncode != 0:
            err = (proc.stderr or proc.stdout).strip().splitlines()
            raise RuntimeError(f"{cc} failed: {err[0] if err else proc.returncode}")
        # a rename within the cache folder is atomic: copy beside the target, then move
        fd, staged = tempfile.mkstemp(dir=out.parent, prefix=".native-", suffix=".so")
        os.close(fd)
        shutil.copyfile(so_tmp, staged)
        os.replace(staged, out)
    return out


@functools.lru_cache(maxsize=1)
def _load() -> tuple[ctypes.CDLL | None, str | None]:
    cc = _compiler()
    if cc is None:
        return None, "no C compiler found (set CC, or install gcc or clang)"
    try:
        lib = ctypes.CDLL(str(_build(cc)))
        _signatures(lib)
    except (OSError, RuntimeError, AttributeError) as exc:
        return None, f"the native kernels did not build or load: {exc}"
    return lib, None


def status() -> str | None:
    """None when the native kernels are built and loaded here, else the reason."""
    return _load()[1]


def library() -> ctypes.CDLL:
    """The loaded kernels; raises RuntimeError with the reason where they cannot be built."""
    lib, reason = _load()
    if lib is None:
        raise RuntimeError(reason)
    return lib
