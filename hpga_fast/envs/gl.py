"""Which OpenGL backend MuJoCo gets: none at all unless frames are rendered.

``import mujoco`` binds an OpenGL platform as it is imported, chosen by ``MUJOCO_GL``
(``egl``: PyOpenGL must find ``libEGL``; ``osmesa``: ``libOSMesa``); ``MUJOCO_GL=disable``
binds none, and robosuite then builds its environments without a render context. So a process
that renders nothing (demo generation, an evaluation without ``--video``) sets
``MUJOCO_GL=disable`` before robosuite is imported: a GPU host without an EGL loader still
simulates (seen on an H100 host 2026-12-21: every rollout worker died at ``import robosuite``).

Two traps this module exists for:

* robosuite 1.5.2 (``robosuite/utils/binding_utils.py``, at import, with its default macro
  ``MUJOCO_GPU_RENDERING=True``) rewrites ``os.environ["MUJOCO_GL"]`` to ``egl`` unless it is
  ``osmesa`` or ``glx``. It has already imported mujoco by then, so its own process is not
  affected, but every process spawned afterwards inherits ``egl``. Hence :func:`use_backend`
  is called again right before worker processes start, and first thing inside each worker.
* OSMesa's llvmpipe and triton each carry an LLVM: a process that loaded libOSMesa before
  ``import triton`` segfaults there (CPU, 2026-12-21). So only the processes that render bind
  OSMesa, and they import triton first.
* ``PYOPENGL_PLATFORM`` must agree with ``MUJOCO_GL`` (mujoco's ``osmesa`` module refuses
  ``PYOPENGL_PLATFORM=egl``), so both are set together.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["NO_GL", "RENDER_BACKENDS", "gpu_host", "render_backend", "use_backend"]

NO_GL = "disable"
RENDER_BACKENDS = ("egl", "osmesa")
# The user's MUJOCO_GL as this module first saw it (the CLIs import it first thing, before they
# set "disable" for themselves), and the value use_backend last set.
_USER_GL = os.environ.get("MUJOCO_GL", "").lower().strip()
_ours: str | None = None


def use_backend(backend: str) -> None:
    """Set ``MUJOCO_GL`` (and the matching ``PYOPENGL_PLATFORM``) for this process and the
    processes it starts from now on.

    Takes effect in this process only if mujoco is not imported yet; a process that has
    imported it keeps the platform it bound (which worked, since the import succeeded).
    """
    if backend != NO_GL and backend not in RENDER_BACKENDS:
        raise ValueError(f"GL backend must be {NO_GL!r} or one of {RENDER_BACKENDS}, got "
                         f"{backend!r}")
    global _ours
    os.environ["MUJOCO_GL"] = _ours = backend
    if backend in RENDER_BACKENDS:
        os.environ["PYOPENGL_PLATFORM"] = backend
    elif os.environ.get("PYOPENGL_PLATFORM", "").lower() in RENDER_BACKENDS:
        # nothing binds OpenGL under "disable"; a stale platform would only mislead a renderer
        # started later with another backend
        os.environ.pop("PYOPENGL_PLATFORM")


def gpu_host() -> bool:
    """Whether an NVIDIA driver is loaded (EGL renders on the card there); no CUDA init."""
    return Path("/proc/driver/nvidia/version").exists() or Path("/dev/nvidiactl").exists()


def render_backend() -> str:
    """The backend that renders frames here: ``MUJOCO_GL`` when the user set it to ``egl`` or
    ``osmesa``, else ``egl`` on a GPU host and ``osmesa`` on a CPU.

    The user's value is the current one unless :func:`use_backend` set it, or robosuite may
    have (an ``egl`` once robosuite is imported, module docstring); else the one this module
    found at import.
    """
    now = os.environ.get("MUJOCO_GL", "").lower().strip()
    rewritten = now == "egl" and "robosuite" in sys.modules
    if now in RENDER_BACKENDS and now != _ours and not rewritten:
        return now
    if _USER_GL in RENDER_BACKENDS:
        return _USER_GL
    return "egl" if gpu_host() else "osmesa"
