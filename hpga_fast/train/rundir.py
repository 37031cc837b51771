"""A training run's directory: who may write it, and what a resumed run keeps.

* :func:`open_run_dir` refuses a non-empty ``out_dir`` unless the run resumes or was asked to
  overwrite, and holds ``train.lock`` in it while the run trains: an exclusive ``flock`` on the
  file, which the kernel drops when the process dies however it dies, so a lock file left by a
  killed run is seen as stale (its pid is named) and taken over.
* :func:`resume_config` merges a checkpoint's config with the command line: the checkpoint's
  wins; flags that only change how long, how visibly or where the run goes on (:data:`SAFE`) are
  applied and named in a warning; flags that would change the model, the data, the diffusion or
  the optimisation are refused.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import socket
from pathlib import Path

from hpga_fast.cli import UserError
from hpga_fast.config import Config, from_dict

__all__ = ["LOCK_NAME", "RUN_FILES", "SAFE", "RunLock", "open_run_dir", "resume_config"]

log = logging.getLogger("hpga_fast.train")

LOCK_NAME = "train.lock"
# What the trainer writes into a run directory (removed by --overwrite; other files are kept).
RUN_FILES = (
    "checkpoint.pt",
    "checkpoint.pt.tmp",
    "config.yaml",
    "metrics.jsonl",
    "intervals.jsonl",
    "summary.json",
    "eval.json",
)
RUN_DIRS = ("export", "tb")  # and export_epoch*/, eval*_videos/
# Keys that --resume takes from the command line whenever they differ: where and how the run
# executes, not what it computes.
RUNTIME = ("device", "backend", "out_dir", "cpu_threads", "resume", "overwrite")
# Keys --resume applies when given and different: length, logging, checkpoint/export cadence,
# evaluation, execution speed-ups. train.epochs also moves the end of the lr schedule.
SAFE = (
    "train.epochs",
    "train.log_every",
    "train.progress",
    "train.tensorboard",
    "train.checkpoint_every",
    "train.eval_every",
    "train.export_every",
    "train.export_shard_mib",
    "train.export_dtype",
    "train.compile",
    "train.cuda_graph",
    "train.fp32_precision",
    "train.fused_blocks",
)
SAFE_SECTIONS = ("eval.",)


class RunLock:
    """``train.lock`` in a run directory, held (``flock``) from :meth:`acquire` to :meth:`release`.

    The file holds ``pid@host`` of the holder, for the messages; the lock itself is the
    ``flock``, so a pid that was reused by another program cannot keep a dead run's lock.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise UserError(
                    f"run directory {str(self.path.parent)!r} is in use by another trainer "
                    f"({holder or 'pid unknown'}, lock file {str(self.path)!r}); wait for it "
                    "to end or choose another --out_dir"
                ) from None
            # The holder may have released (and unlinked) the file between our open and flock:
            # then this lock is on a dead inode; open the path again.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = _read_holder(fd)
        if old:
            log.warning(
                "taking over the stale lock %s of a run that is no longer running (%s)",
                self.path,
                old,
            )
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}@{socket.gethostname()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        # Unlink before unlocking: a trainer waiting on this file then creates a fresh one.
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None


def _read_holder(fd: int) -> str:
    return os.pread(fd, 200, 0).decode(errors="replace").strip()


def _entries(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name != LOCK_NAME)


def _remove_previous_run(d: Path) -> None:
    """Delete what an earlier run wrote (RUN_FILES, export*/, tb/); other files stay."""
    gone = []
    for name in RUN_FILES:
        p = d / name
        if p.is_file():
            p.unlink()
            gone.append(name)
    for p in sorted(d.iterdir()):
        # .export*.tmp-*/.old-*: an export killed while save_pretrained wrote or swapped it
        partial = p.name.startswith(".export") and (".tmp-" in p.name or ".old-" in p.name)
        videos = p.name.startswith("eval") and p.name.endswith("_videos")  # eval.video
        if p.is_dir() and (p.name in RUN_DIRS or p.name.startswith("export_epoch") or partial
                           or videos):
            shutil.rmtree(p)
            gone.append(p.name + "/")
    if gone:
        log.warning("--overwrite: removed the previous run's %s from %s", ", ".join(gone), d)


class RunDir:
    """An opened run directory: the lock, and whether this run created the folder."""

    def __init__(self, path: Path, lock: RunLock, created: bool) -> None:
        self.path, self.lock, self.created = path, lock, created

    def close(self) -> None:
        """Release the lock; a folder this run created and left empty is removed again."""
        self.lock.release()
        if self.created and self.path.is_dir() and not any(self.path.iterdir()):
            self.path.rmdir()


def open_run_dir(path: str | os.PathLike, resume: bool, overwrite: bool) -> RunDir:
    """Create or check ``path`` for a run and lock it (see the module docstring).

    Parameters
    ----------
    path : the run's ``out_dir``.
    resume : continuing the run in it (its files are the run's own).
    overwrite : start a new run here, deleting what an earlier run wrote.

    Raises
    ------
    UserError
        The folder cannot be created or written, holds files and neither flag is given, or
        another live trainer holds its lock.
    """
    d = Path(path)
    if d.exists() and not d.is_dir():
        raise UserError(f"--out_dir {str(d)!r} exists and is not a directory")
    created = not d.exists()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create --out_dir {str(d)!r} ({e.strerror})") from None
    lock = RunLock(d)
    try:
        lock.acquire()
    except OSError as e:
        raise UserError(f"cannot write in --out_dir {str(d)!r} ({e.strerror})") from None
    run = RunDir(d, lock, created)
    try:
        entries = _entries(d)
        if entries and not (resume or overwrite):
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise UserError(
                f"--out_dir {str(d)!r} is not empty ({shown}); pass --resume to continue the "
                "run in it, --overwrite to replace it, or choose another --out_dir"
            )
        if overwrite and entries:
            _remove_previous_run(d)
    except BaseException:
        run.close()
        raise
    return run


# ------------------------------------------------------------------------------ resume
def _flat(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _nest(flat: dict[str, object]) -> dict:
    tree: dict = {}
    for key, v in flat.items():
        node = tree
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


def _is_safe(key: str) -> bool:
    return key in SAFE or key.startswith(SAFE_SECTIONS)


def resume_config(
    saved: dict, cli: Config, given: set[str] | None, ckpt: Path, epochs_done: int
) -> Config:
    """The config a resumed run trains with.

    Parameters
    ----------
    saved : the checkpoint's ``config`` mapping.
    cli : the config the command line built (defaults, preset, config file, flags).
    given : dotted keys the command line set (:func:`hpga_fast.config.given_keys`); None: every
        key of ``cli`` counts as given (a config built in code).
    ckpt : the checkpoint's path (for messages).
    epochs_done : epochs the checkpoint has completed.

    Raises
    ------
    UserError
        A given key outside :data:`SAFE` differs from the checkpoint (all of them are named),
        or ``train.epochs`` is below ``epochs_done``.
    """
    try:
        run_cfg = from_dict(saved)
    except ValueError as e:
        raise UserError(
            f"checkpoint {str(ckpt)!r} holds a config this version rejects: {e}"
        ) from None
    have, want = _flat(run_cfg.to_dict()), _flat(cli.to_dict())
    keys = set(want) if given is None else {k for k in given if k in want}
    changed = {
        k: (have.get(k), want[k]) for k in sorted(keys - set(RUNTIME)) if have.get(k) != want[k]
    }
    refused = {k: v for k, v in changed.items() if not _is_safe(k)}
    if refused:
        diffs = ", ".join(f"{k}={new!r} (checkpoint: {old!r})" for k, (old, new) in refused.items())
        raise UserError(
            f"--resume: {diffs} would change the model, data, diffusion or optimisation of the "
            f"run in {str(ckpt.parent)!r}; drop them to resume it, or start a new run in "
            "another --out_dir"
        )
    merged = dict(have)
    merged.update({k: new for k, (_, new) in changed.items()})
    merged.update({k: want[k] for k in RUNTIME})
    merged["resume"] = True
    try:
        cfg = from_dict(_nest(merged))
    except ValueError as e:  # e.g. a CUDA-graph run resumed with --device=cpu
        raise UserError(f"--resume: the checkpoint's config with this command line: {e}") from None
    if cfg.train.epochs < epochs_done:
        raise UserError(
            f"--resume: train.epochs={cfg.train.epochs} is below the {epochs_done} epochs "
            f"checkpoint {str(ckpt)!r} has completed"
        )
    if changed:
        notes = []
        for k, (old, new) in changed.items():
            note = f"{k} {old!r} -> {new!r}"
            if k == "train.epochs" and cfg.train.lr_schedule == "cosine":
                note += " (the cosine lr schedule now ends at the new last step)"
            notes.append(note)
        log.warning("--resume: applying the command line's %s", ", ".join(notes))
    return cfg
