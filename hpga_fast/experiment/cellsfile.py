"""Cells files: a list of named runs on one demo file, run as a grid.

``configs/cells/NAME.yaml`` (``python -m hpga_fast.experiment NAME``)::

    description: one line for the report
    data: data/stack.hdf5                  # the demos of every cell (--data.path)
    flags: [--train.cuda_graph=true, ...]  # trainer flags of every cell
    anchors:                               # free: YAML anchors for the cells' flags
      landed: &landed [--diffusion.latent_norm=false, ...]
    cells:
      - {name: stack-hpga_u-landed-s0, preset: stack_hpga_u, seed: 0, flags: *landed}
      - {name: stack-unet-s0, preset: stack_unet, seed: 0}
    eval: {rollouts: 50}                   # as a grid's eval: (optional)

A cell trains ``python -m hpga_fast.train --preset=P --seed=S --data.path=DATA FLAGS... CELL
FLAGS...`` (later flags win); its id is its ``name``. Task, network and condition come from the
resulting config; in the report a cell's row is its name without the ``-s<seed>`` suffix, so
that the seeds of one run average. Everything else (records, resume, evaluation, the report) is
the grid runner's. Every cell's config is built when the file loads, as for a grid.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from hpga_fast.experiment.spec import (
    BASE,
    Cell,
    Grid,
    GridError,
    Variant,
    _check_configs,
    _eval_spec,
)

__all__ = ["is_cells_file", "load_cells_file"]

_FILE_KEYS = {"description", "data", "flags", "anchors", "cells", "eval"}
_CELL_KEYS = {"name", "preset", "seed", "flags"}
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# trainer flags the runner owns or the cell itself sets
_RESERVED = {"out_dir", "resume", "overwrite", "seed", "preset"}


def is_cells_file(raw: dict) -> bool:
    """A cells file has a demo file (``data``) or its cells have names; a grid has neither."""
    cells = raw.get("cells")
    named = isinstance(cells, list) and any(isinstance(c, dict) and "name" in c for c in cells)
    return "data" in raw or "flags" in raw or named


def _flags(path: Path, where: str, v: Any) -> tuple[str, ...]:
    if v is None:
        return ()
    if not isinstance(v, list):
        raise GridError(f"cells file {str(path)!r}: {where} must be a list of --key=value flags")
    for f in v:
        if not isinstance(f, str) or not f.startswith("--") or "=" not in f:
            raise GridError(
                f"cells file {str(path)!r}: invalid flag {f!r} in {where}: expected --key=value"
            )
        key = f[2:].split("=", 1)[0].replace("-", "_")
        if key in _RESERVED:
            raise GridError(
                f"cells file {str(path)!r}: {where} may not set --{key} (the runner or the "
                "cell sets it)"
            )
    return tuple(v)


def _row_name(name: str, seed: int) -> str:
    suffix = f"-s{seed}"
    return name[: -len(suffix)] if name.endswith(suffix) and len(name) > len(suffix) else name


def load_cells_file(path: Path, raw: dict) -> Grid:
    """Read and validate a cells file (see the module docstring) as a :class:`Grid`.

    Raises
    ------
    GridError
        One line naming the file and the bad key or value.
    """
    from hpga_fast.config import load_config

    unknown = sorted(set(raw) - _FILE_KEYS)
    if unknown:
        raise GridError(
            f"cells file {str(path)!r}: unknown key {unknown[0]!r} (valid: {sorted(_FILE_KEYS)})"
        )
    data = raw.get("data")
    if data is not None and not isinstance(data, str):
        raise GridError(f"cells file {str(path)!r}: invalid data {data!r}: expected a path")
    common = ((f"--data.path={data}",) if data else ()) + _flags(path, "flags", raw.get("flags"))
    items = raw.get("cells")
    if not isinstance(items, list) or not items:
        raise GridError(f"cells file {str(path)!r}: 'cells' must be a non-empty list")
    cells, seen = [], set()
    for i, it in enumerate(items):
        if not isinstance(it, dict) or not {"name", "preset", "seed"} <= set(it):
            raise GridError(
                f"cells file {str(path)!r}: cells[{i}] needs name, preset and seed, got {it!r}"
            )
        bad = sorted(set(it) - _CELL_KEYS)
        if bad:
            raise GridError(
                f"cells file {str(path)!r}: unknown key {bad[0]!r} in cells[{i}] "
                f"(valid: {sorted(_CELL_KEYS)})"
            )
        name, preset, seed = it["name"], it["preset"], it["seed"]
        if not isinstance(name, str) or not _ID_RE.match(name):
            raise GridError(
                f"cells file {str(path)!r}: invalid cell name {name!r} (letters, digits, _ . -)"
            )
        if name in seen:
            raise GridError(f"cells file {str(path)!r}: cell name {name!r} appears twice")
        seen.add(name)
        if not isinstance(preset, str):
            raise GridError(f"cells file {str(path)!r}: cell {name}: invalid preset {preset!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise GridError(
                f"cells file {str(path)!r}: cell {name}: invalid seed {seed!r}: expected an "
                "int >= 0"
            )
        flags = common + _flags(path, f"cell {name}'s flags", it.get("flags"))
        try:
            cfg = load_config([f"--preset={preset}", f"--seed={seed}", *flags])
        except ValueError as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise GridError(f"cells file {str(path)!r}, cell {name}: {msg}") from None
        variant = Variant(_row_name(name, seed))
        cells.append(
            Cell(cfg.task, cfg.network, cfg.data.condition, seed, variant, name, preset, flags)
        )
    grid = Grid(
        name=path.stem,
        path=path,
        description=str(raw.get("description", "")),
        preset="",
        set={},
        variants={c.variant.name: c.variant for c in cells} or {BASE: Variant(BASE)},
        sweep={},
        cells=cells,
        eval=_eval_spec(path, raw.get("eval")),
    )
    _check_configs(grid)  # with the runner's flags added
    return grid
