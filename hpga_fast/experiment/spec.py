"""What the experiment runner runs: cells, their grid, how they are evaluated.

The types both file formats build (:mod:`~hpga_fast.experiment.grid` for grids,
:mod:`~hpga_fast.experiment.cellsfile` for cells files), with the trainer flags of a cell.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hpga_fast.config import Config, load_config

__all__ = ["BASE", "Cell", "EvalSpec", "Grid", "GridError", "Variant", "train_command"]

BASE = "base"


class GridError(ValueError):
    """A bad grid file or value; the message is one line naming it."""


@dataclass(frozen=True)
class EvalSpec:
    """How each cell is evaluated (see the module docstring's ``eval:`` section)."""

    rollouts: int = 50
    max_steps: int | None = None
    batch: int | None = None
    sampler: str | None = None
    steps: int | None = None
    curve_every: int = 0
    curve_sampler: str | None = None
    curve_steps: int | None = None
    open_loop_frames: int = 96
    open_loop_steps: int = 20


@dataclass(frozen=True)
class Variant:
    """A named override set: dotted config keys -> values (``base``: none)."""

    name: str
    overrides: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return dict(self.overrides)


@dataclass(frozen=True)
class Cell:
    """One run of a grid. Cells of a cells file also carry their ``name`` (the id), ``preset``
    and trainer ``flags`` (task, network and condition are then read from their config)."""

    task: str
    network: str
    condition: str
    seed: int
    variant: Variant
    name: str | None = None
    preset: str | None = None
    flags: tuple[str, ...] = ()

    @property
    def id(self) -> str:
        if self.name is not None:
            return self.name
        base = f"{self.task}-{self.network}-{self.condition}-s{self.seed}"
        return base if self.variant.name == BASE else f"{base}-{self.variant.name}"


@dataclass
class Grid:
    name: str
    path: Path
    description: str
    preset: str
    set: dict[str, Any]
    variants: dict[str, Variant]
    sweep: dict[str, list]
    cells: list[Cell]
    eval: EvalSpec = field(default_factory=EvalSpec)

    # ------------------------------------------------------------------ per cell
    def preset_for(self, cell: Cell) -> str:
        if cell.preset is not None:
            return cell.preset
        return self.preset.format(task=cell.task, network=cell.network)

    def train_argv(self, cell: Cell, run_dir: str | Path, device: str | None = None) -> list[str]:
        """The trainer's flags for ``cell`` (``python -m hpga_fast.train <flags>``).

        Layers, later winning: the preset, the cell's identity, the grid's ``set``, the
        variant's overrides, then what the runner owns (out_dir, no in-trainer evaluation,
        exports for a curve, the device).
        """
        if cell.name is not None:  # a cells file's run: its preset, seed and flags as given
            argv = [f"--preset={cell.preset}", f"--seed={cell.seed}", *cell.flags]
        else:
            argv = [
                f"--preset={self.preset_for(cell)}",
                f"--task={cell.task}",
                f"--network={cell.network}",
                f"--seed={cell.seed}",
                f"--data.condition={cell.condition}",
            ]
            argv += [_flag(k, v) for k, v in self.set.items()]
            argv += [_flag(k, v) for k, v in cell.variant.overrides]
        argv += [f"--out_dir={run_dir}", "--eval.after_training=false"]
        if self.eval.curve_every:
            argv.append(f"--train.export_every={self.eval.curve_every}")
        if device:
            argv.append(f"--device={device}")
        return argv

    def config(self, cell: Cell, run_dir: str | Path, device: str | None = None) -> Config:
        return load_config(self.train_argv(cell, run_dir, device))

    def find(self, cell_id: str) -> Cell:
        for c in self.cells:
            if c.id == cell_id:
                return c
        raise KeyError(cell_id)


def train_command(argv: list[str]) -> str:
    return shlex.join(["python", "-m", "hpga_fast.train", *argv])


def _flag(key: str, value: Any) -> str:
    """``--key=value`` that :func:`hpga_fast.config.parse_cli` reads back as ``value``."""
    if isinstance(value, str):
        try:
            if yaml.safe_load(value) == value:
                return f"--{key}={value}"
        except yaml.YAMLError:  # e.g. "[x": quoted below
            pass
    return f"--{key}={json.dumps(value)}"


def _eval_spec(grid: Path, d: Any) -> EvalSpec:
    if d is None:
        return EvalSpec()
    if not isinstance(d, dict):
        raise GridError(f"grid {str(grid)!r}: 'eval' must be a mapping")
    names = set(EvalSpec.__dataclass_fields__)
    for k in d:
        if k not in names:
            raise GridError(f"grid {str(grid)!r}: unknown eval key {k!r} (valid: {sorted(names)})")
    for k, v in d.items():
        if k.endswith("sampler"):
            if v not in (None, "ddpm", "ddim"):
                raise GridError(f"grid {str(grid)!r}: invalid eval.{k} {v!r}: 'ddpm' or 'ddim'")
            continue
        nullable = k not in ("rollouts", "curve_every", "open_loop_frames", "open_loop_steps")
        least = 0 if k in ("curve_every", "open_loop_frames") else 1
        is_int = isinstance(v, int) and not isinstance(v, bool)
        if not ((v is None and nullable) or (is_int and v >= least)):
            raise GridError(
                f"grid {str(grid)!r}: invalid eval.{k} {v!r}: expected an int >= {least}"
                + (" or null" if nullable else "")
            )
    return EvalSpec(**d)


def _check_configs(grid: Grid) -> None:
    for cell in grid.cells:
        try:
            grid.config(cell, "runs/_check")
        except ValueError as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise GridError(f"grid {str(grid.path)!r}, cell {cell.id}: {msg}") from None
