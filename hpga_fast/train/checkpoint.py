"""Trainer checkpoints and EMA exports.

* :func:`load_checkpoint_file` reads a ``checkpoint.pt`` (a missing, truncated or foreign file
  is a :class:`~hpga_fast.cli.UserError` naming it); the trainer writes it atomically.
* :func:`export_checkpoint` writes the EMA export of a saved checkpoint (e.g. of a run killed
  mid-way) without any data, as ``python -m hpga_fast.export`` does.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from hpga_fast.cli import UserError
from hpga_fast.config import from_dict
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.tokens import TokenLayout

__all__ = ["CHECKPOINT_KEYS", "load_checkpoint_file", "export_checkpoint"]


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:  # interrupted mid-write: no half file left beside the checkpoint
        tmp.unlink(missing_ok=True)
        raise


CHECKPOINT_KEYS = ("config", "layout", "epoch", "step", "model", "optimizer", "scheduler")


def load_checkpoint_file(path: str | Path, map_location: Any = "cpu") -> dict:
    """``torch.load`` of a trainer checkpoint; a missing, truncated or foreign file is a
    :class:`~hpga_fast.cli.UserError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"no checkpoint at {str(path)!r}")
    try:
        st = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - whatever torch.load hits, the file is unreadable
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise UserError(
            f"checkpoint {str(path)!r} cannot be read ({type(e).__name__}: {first}); it is "
            "truncated or not a checkpoint.pt of hpga_fast.train"
        ) from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(st, dict) or k not in st]
    if missing:
        raise UserError(
            f"checkpoint {str(path)!r} lacks {missing}: not a checkpoint.pt of hpga_fast.train"
        )
    return st


def _write_export(
    model: DiffusionPolicy,
    d: Path,
    epoch: int,
    step: int,
    ema: bool,
    overwrite: bool = True,
    **extra: Any,
) -> None:
    # The trainer's exports live in its own run directory (guarded by open_run_dir): a folder
    # left by an earlier attempt of the same run is replaced.
    t = model.cfg.train
    model.save_pretrained(
        d,
        shard_mib=t.export_shard_mib,
        dtype=t.export_dtype,
        extra={"epoch": epoch, "step": step, "ema": ema, **extra},
        overwrite=overwrite,
    )


def export_checkpoint(
    ckpt_path: str | Path, out_dir: str | Path | None = None, overwrite: bool = False
) -> Path:
    """Export the EMA weights of a saved ``checkpoint.pt`` (e.g. of a run killed mid-way).

    Writes the same folder :meth:`Trainer.export` would have written at the checkpoint's epoch
    (shard size and dtype from the run's config) to ``out_dir``, default ``<run>/export``.
    No data is needed: the checkpoint holds the config, the token layout and the normalizer.
    A non-empty ``out_dir`` is replaced only with ``overwrite`` (else ``FileExistsError``).
    """
    ckpt_path = Path(ckpt_path)
    st = load_checkpoint_file(ckpt_path)
    try:
        cfg = from_dict(st["config"])
    except ValueError as e:
        raise UserError(
            f"checkpoint {str(ckpt_path)!r} holds a config this version rejects: {e}"
        ) from None
    layout = TokenLayout(**st["layout"])
    policy = DiffusionPolicy(cfg, layout)
    has_ema = bool(st.get("ema"))
    policy.load_state_dict(st["ema"]["model"] if has_ema else st["model"])
    d = Path(out_dir) if out_dir is not None else ckpt_path.parent / "export"
    _write_export(
        policy,
        d,
        int(st["epoch"]),
        int(st["step"]),
        has_ema,
        overwrite=overwrite,
        from_checkpoint=str(ckpt_path),
    )
    return d
