"""Export a checkpoint's EMA weights: ``python -m hpga_fast.export --checkpoint=PATH [--out=DIR]``.

For a run killed before its final export: ``PATH`` is a run folder or its ``checkpoint.pt``;
``DIR`` (default ``<run>/export``) gets the folder the trainer would have written at the
checkpoint's epoch (:func:`hpga_fast.train.export_checkpoint`: ``config.json`` and
``model.safetensors``, see :mod:`hpga_fast.policy.export`), ready for
``python -m hpga_fast.eval --checkpoint=DIR``. An existing export there is replaced only with
``--overwrite``. Mistakes (flags, a missing or truncated checkpoint, an unwritable ``--out``)
are one line and exit code 2.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

from hpga_fast.cli import UserError, check_writable_dir, run_cli
from hpga_fast.flags import help_text, parse

__all__ = ["main"]

log = logging.getLogger("hpga_fast.export")


@dataclass
class ExportArgs:
    """The flags of ``python -m hpga_fast.export``."""

    checkpoint: str | None = None  # required: a run folder or its checkpoint.pt
    out: str | None = None  # the export folder; None: <run>/export
    overwrite: bool = False  # replace an export already in --out


def _parse(argv: list[str]) -> ExportArgs:
    args, _ = parse(argv, ExportArgs)
    if not args.checkpoint:
        raise UserError("--checkpoint=PATH is required (a run folder or its checkpoint.pt)")
    return args


def _main(argv: list[str]) -> int:
    from hpga_fast.train import export_checkpoint

    args = _parse(argv)
    ckpt = Path(args.checkpoint)
    if ckpt.is_dir():
        ckpt = ckpt / "checkpoint.pt"
    if not ckpt.is_file():
        raise UserError(f"--checkpoint: no checkpoint at {str(ckpt)!r}")
    out = Path(args.out) if args.out is not None else ckpt.parent / "export"
    check_writable_dir(out, "--out")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise UserError(f"--out {str(out)!r} is not empty; pass --overwrite to replace its export")
    d = export_checkpoint(ckpt, out, overwrite=args.overwrite)
    log.info("exported %s to %s", ckpt, d)
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        sys.stdout.write(help_text(ExportArgs, __doc__))
        return 0
    return run_cli(lambda: _main(argv), log)


if __name__ == "__main__":
    sys.exit(main())
