"""Process-pool workers whose start-up failure ends the pool's user, not the worker alone.

``multiprocessing.Pool`` replaces a worker whose initializer raised with a new one, which fails
the same way: a pool whose workers cannot start (a missing GL library at ``import robosuite``,
a policy that cannot load) respawns them forever and its ``imap`` never returns (reproduced on
the CPU 2026-12-21: 93 workers in 90 s). Here the initializer's exception is kept in the
worker's state instead, the worker stays up, and its first task raises
:class:`WorkerStartError` carrying the original error and traceback, which the pool sends back
to the caller's ``imap``: the caller ends at once with the reason.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable

__all__ = ["WorkerStartError", "guarded_start", "check_started"]

_KEY = "_start_error"


class WorkerStartError(RuntimeError):
    """A pool worker could not start; the message holds its error and traceback."""


def guarded_start(state: dict, init: Callable[..., None], *args) -> None:
    """Run ``init(*args)`` as a pool initializer; an exception is recorded in ``state``."""
    try:
        init(*args)
    except Exception as e:  # every failure: the pool would respawn the worker forever
        state.clear()
        state[_KEY] = (f"{type(e).__name__}: {e}", traceback.format_exc())


def check_started(state: dict, what: str) -> None:
    """Raise :class:`WorkerStartError` if this worker's start-up failed (call in each task)."""
    if _KEY in state:
        line, tb = state[_KEY]
        raise WorkerStartError(
            f"a {what} worker (pid {os.getpid()}) could not start: {line}\n"
            f"worker traceback:\n{tb}"
        )
