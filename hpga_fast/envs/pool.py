"""Process-pool workers whose start-up failure ends the pool's user, not the worker alone.

``multiprocessing.Pool`` replaces a worker whose initializer raised with a new one, which fails
the same way: a pool whose workers cannot start (a missing GL library at ``import robosuite``,
a policy that cannot load) respawns them forever and its ``imap`` never returns (reproduced on
the CPU 2026-12-21: 93 workers in 90 s). Here the initializer's exception is kept in the
worker's state instead, the worker stays up, and its first task raises
:class:`WorkerStartError` carrying the original error and traceback, which the pool sends back
to the caller's ``imap``: the caller ends at once with the reason.

A worker that dies *while working* (killed, out of memory, a crash in native code such as the
simulator or an OpenGL library) is the other way a ``multiprocessing.Pool`` hangs: it starts a
replacement, and the lost task's result never comes. :class:`WorkerPool` runs on
``concurrent.futures``' process pool instead, which marks itself broken when a worker process
ends abruptly; its :meth:`WorkerPool.imap_unordered` then raises :class:`WorkerDiedError`,
naming the worker and how it ended (the CLIs print it as one line, exit code 1: a
:class:`hpga_fast.cli.OneLineError`).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from hpga_fast.cli import OneLineError

__all__ = ["WorkerDiedError", "WorkerPool", "WorkerStartError", "check_started", "guarded_start"]

_KEY = "_start_error"


class WorkerStartError(RuntimeError):
    """A pool worker could not start; the message holds its error and traceback."""


class WorkerDiedError(OneLineError):
    """A pool worker process ended while tasks were running or waiting (a ``RuntimeError``)."""


# signals that mean the process crashed in its own (native) code
_CRASH_SIGNALS = {signal.SIGSEGV, signal.SIGBUS, signal.SIGABRT, signal.SIGILL, signal.SIGFPE}


def _how_ended(pid: int | None, code: int) -> str:
    """``pid 123 killed by SIGKILL: why`` from a ``multiprocessing`` exit code."""
    if code >= 0:
        return f"pid {pid} exited with code {code}"
    try:
        sig = signal.Signals(-code)
    except ValueError:
        return f"pid {pid} killed by signal {-code}"
    if sig == signal.SIGKILL:
        why = "out of memory, or killed from outside"
    elif sig in _CRASH_SIGNALS:
        why = "a crash in native code such as the simulator or an OpenGL library"
    else:
        why = "killed from outside"
    return f"pid {pid} killed by {sig.name}: {why}"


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


class WorkerPool:
    """``workers`` spawned processes, each set up by ``initializer(*initargs)``.

    Use as a context manager: leaving it normally waits for the workers to exit; leaving it on
    an exception (Ctrl-C included) ends them at once.

    Parameters
    ----------
    workers : number of processes (>= 1).
    initializer, initargs : run once in each worker (wrap it with :func:`guarded_start`).
    what : names the workers in errors ("rollout", "demo generation").
    """

    def __init__(self, workers: int, initializer: Callable[..., None], initargs: tuple,
                 what: str) -> None:  # fmt: skip
        self.what = what
        self._ex = ProcessPoolExecutor(int(workers), mp_context=mp.get_context("spawn"),
                                       initializer=initializer, initargs=initargs)  # fmt: skip

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable) -> Iterator:
        """``fn(item)`` for every item, in the order they finish; raises
        :class:`WorkerDiedError` as soon as a worker process has died."""
        pending = {self._ex.submit(fn, x) for x in items}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        except BrokenProcessPool:
            raise WorkerDiedError(
                f"a {self.what} worker process died while working ({self._deaths()}); stopped "
                "instead of waiting for its lost work"
            ) from None
        # Tasks still pending when the caller stops are not cancelled: ending the workers
        # (terminate) makes the executor fail them itself, and a future cancelled meanwhile
        # makes its manager thread die with InvalidStateError (CPython 3.11's terminate_broken).

    def _deaths(self, wait_s: float = 2.0) -> str:
        """How the workers that had ended when the pool broke ended. The executor ends the
        others with SIGTERM right after it noticed; those are left out when another had ended
        otherwise."""
        procs = list((getattr(self._ex, "_processes", None) or {}).values())
        deadline = time.monotonic() + wait_s
        # The exit code can lag the pipe that told the executor of the death, and while the
        # executor's thread reaps a worker (it joins them all) that worker reads as still
        # running here: wait until every worker has ended (the executor SIGTERMs the others),
        # else a SIGTERMed one could be named instead of the one that died first.
        while True:
            ended = [(p.pid, p.exitcode) for p in procs if p.exitcode is not None]
            if len(ended) == len(procs) or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        if not ended:
            return ("exit status unknown: killed by a signal, out of memory, or a crash in "
                    "native code such as the simulator")  # fmt: skip
        first = [e for e in ended if e[1] != -signal.SIGTERM] or ended
        return "; ".join(_how_ended(pid, code) for pid, code in first)

    def terminate(self) -> None:
        """End every worker now (running tasks are lost)."""
        procs = list((getattr(self._ex, "_processes", None) or {}).values())
        for p in procs:  # the executor has no public way to stop a running task
            if p.is_alive():
                p.terminate()
        # its manager thread sees the workers gone, fails what was pending and exits
        self._ex.shutdown(wait=True)
        for p in procs:
            p.join(5)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._ex.shutdown(wait=True)
        else:
            self.terminate()
