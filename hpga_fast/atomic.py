"""Atomic file writes: a temp file in the target's folder, then ``os.replace``.

Readers (and a run killed mid-write) never see half a file: the target either keeps its old
content or holds the new one whole. Used by every CLI that writes results, checkpoints, exports
and plots.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import secrets
from collections.abc import Iterator

__all__ = ["atomic_path", "atomic_write"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a temp path beside ``path``; on a clean exit it replaces ``path``.

    The temp name ends in ``.tmp<suffix>`` so writers that pick a format from the suffix
    (``savefig``) still see it. On an exception the temp file is removed and ``path`` is left
    as it was. The parent folder is created when missing.

    Parameters
    ----------
    path : str or PathLike
        The file to write.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a unique name, not created here: the writer creates it with the usual permissions
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
