"""What the command-line tools share: user errors, output checks, child-process lifetime.

A :class:`UserError` is a mistake in what the user asked for (a bad flag, a missing or wrong
file, an occupied run directory). The CLIs (``train``, ``eval``, ``export``,
``data.generate``) print it as one line and exit with code 2, before any expensive work where
the check allows. A :class:`OneLineError` is a failure the user did not cause but whose
message says all a traceback would (a worker process killed while working,
:class:`hpga_fast.envs.pool.WorkerDiedError`): one line and exit code 1. Every other exception
keeps its traceback. This module imports nothing from the package, so any layer may use it.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = [
    "UserError",
    "OneLineError",
    "run_cli",
    "check_writable_file",
    "check_writable_dir",
    "die_with_parent",
    "exit_on_sigterm",
    "sigterm_raises",
    "run_child",
]

EXIT_FAILED = 1
EXIT_USAGE = 2


class UserError(ValueError):
    """A mistake in the user's request; the CLIs print its message as one line (exit 2).

    A ``ValueError``, so library callers that catch bad input that way keep working.
    """


class OneLineError(RuntimeError):
    """A failure outside the user's request whose message is the whole story (where a worker
    died, and how); the CLIs print it as one line and exit with code 1, without a traceback.
    """


def run_cli(body: Callable[[], int], log: logging.Logger) -> int:
    """Run a CLI's ``body``: a :class:`UserError` becomes one logged line and exit code 2, a
    :class:`OneLineError` one logged line and exit code 1.

    Anything else propagates with its traceback (a bug, or a failure the user cannot fix by
    changing the command line).
    """
    try:
        return body()
    except UserError as e:
        log.error("%s", _one_line(str(e)))
        return EXIT_USAGE
    except OneLineError as e:
        log.error("%s", _one_line(str(e)))
        return EXIT_FAILED


def _one_line(msg: str) -> str:
    return " ".join(msg.split())


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe_dir(d: Path, what: str, target: Path) -> None:
    """Create and remove a temp file in ``d`` (``os.access`` says yes to root on read-only
    mounts and ignores the file system's own refusals)."""
    if not d.is_dir():
        raise UserError(f"{what} {str(target)!r}: {str(d)!r} is not a directory")
    try:
        fd, name = tempfile.mkstemp(dir=d, prefix=".write-test-")
    except OSError as e:
        raise UserError(
            f"{what} {str(target)!r}: cannot write in {str(d)!r} ({e.strerror})"
        ) from None
    os.close(fd)
    os.unlink(name)


def check_writable_file(path: str | os.PathLike, what: str) -> Path:
    """Check that a file can be written at ``path`` (missing parent folders may be created).

    Nothing is created. Raises :class:`UserError` naming ``what`` and the path.
    """
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{what} {str(p)!r} is a directory, expected a file path")
    _probe_dir(_nearest_existing(p.parent), what, p)
    return p


def check_writable_dir(path: str | os.PathLike, what: str) -> Path:
    """Check that the folder ``path`` exists and is writable, or can be created. Nothing is
    created. Raises :class:`UserError` naming ``what`` and the path."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{what} {str(p)!r} exists and is not a directory")
    _probe_dir(_nearest_existing(p), what, p)
    return p


_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux; elsewhere a
    no-op). Called first thing in worker processes (e.g. a pool initializer): a parent killed
    by SIGKILL, which runs no cleanup of its own, then still takes its workers with it."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):  # no prctl (e.g. a libc without it): best effort
        return


def _raise_exit(signum, frame):
    raise SystemExit(128 + signum)


def exit_on_sigterm() -> None:
    """Turn SIGTERM into ``SystemExit(143)`` (call from the main thread), so ``finally`` blocks
    (temp files, worker pools, child processes, locks) run as they do for Ctrl-C."""
    signal.signal(signal.SIGTERM, _raise_exit)


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """:func:`exit_on_sigterm` for the duration of a block, then the old handler again (a no-op
    outside the main thread, where signal handlers cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_child(cmd: list[str], grace_s: float = 30.0) -> int:
    """Run ``cmd`` and wait for it; if this process is interrupted (Ctrl-C, SIGTERM) or fails
    while waiting, the child is terminated (killed after ``grace_s``) before the error goes on.

    Returns the child's exit code.
    """
    proc = subprocess.Popen(cmd)
    try:
        with sigterm_raises():
            return proc.wait()
    except BaseException:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise
