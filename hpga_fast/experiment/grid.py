"""Grid files: which (task, network, condition, seed, variant) cells an experiment runs.

A grid is a YAML mapping (``configs/experiments/NAME.yaml``)::

    description: one line for the report
    preset: "{task}_{network}"      # configs/<preset>.yaml per cell (default: the paper presets)
    tasks: [lift, stack]            # product form: every combination is a cell
    networks: [unet, hpga_u]
    conditions: [state, 6d]         # default [state]
    seeds: [0, 1, 2]                # default [0]
    set:                            # dotted config keys -> value, for every cell
      train.checkpoint_every: 10
    variants:                       # named override sets; "base" is the preset as-is
      base: {}
      no_clip: {diffusion.clip_decoder_input: false}
    sweep:                          # dotted key -> values: one variant per value ("eta0.05")
      diffusion.eta: [0, 0.05, 0.1]
    cells:                          # instead of the product form, for irregular grids: each
      - {task: stack, network: hpga_u, seed: [0, 1], variant: [base, no_clip]}   # item is a
      - {task: stack, network: [unet, mlp_u], seed: [0, 1]}                      # small product
    eval:
      rollouts: 50                  # per evaluation (the paper's 50)
      max_steps: null               # episode limit (null: the task's)
      sampler: null                 # null: the config's (ddpm); steps: inference steps
      steps: null
      curve_every: 0                # >0: export every N epochs and evaluate every export
      curve_sampler: null           # sampler / steps of those intermediate evaluations
      curve_steps: null
      open_loop_frames: 96          # open-loop fit of the final export (0: none), DDPM with
      open_loop_steps: 20           # these steps (hpga_fast.openloop)

A cells file (``configs/cells/*.yaml``, :mod:`~hpga_fast.experiment.cellsfile`) is the other
format: named runs, each a preset, a seed and trainer flags, on one demo file.

A cell's id is ``<task>-<network>-<condition>-s<seed>`` plus ``-<variant>`` for a variant other
than ``base`` (``stack-hpga_u-state-s0-eta0.05``). Ids are stable: records, run folders and
``--cells`` patterns use them.

Every cell's training config is built (:func:`hpga_fast.config.load_config`) when the grid is
loaded, so an unknown network, key or value fails at once, before any training.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path
from typing import Any

import yaml

from hpga_fast.config import CONDITIONS, NETWORKS, PRESET_DIR, TASKS
from hpga_fast.experiment.cellsfile import is_cells_file, load_cells_file
from hpga_fast.experiment.spec import (  # noqa: F401 (re-exported: the grid's types)
    BASE,
    Cell,
    EvalSpec,
    Grid,
    GridError,
    Variant,
    _check_configs,
    _eval_spec,
    _flag,
    train_command,
)

__all__ = [
    "CELLS_DIR",
    "GRID_DIR",
    "Cell",
    "EvalSpec",
    "Grid",
    "GridError",
    "Variant",
    "grid_path",
    "load_grid",
    "select_cells",
]

GRID_DIR = PRESET_DIR / "experiments"
CELLS_DIR = PRESET_DIR / "cells"  # cells files (hpga_fast.experiment.cellsfile)
_GRID_KEYS = {
    "name",
    "description",
    "preset",
    "tasks",
    "networks",
    "conditions",
    "seeds",
    "set",
    "variants",
    "sweep",
    "cells",
    "eval",
}
_CELL_KEYS = {"task", "network", "condition", "seed", "variant"}
# Set by the runner or by the cell itself: an override set may not change them.
_RESERVED = {
    "task",
    "network",
    "seed",
    "out_dir",
    "resume",
    "overwrite",
    "device",
    "data.condition",
}
_NAME_RE = re.compile(r"^[A-Za-z0-9_.]+$")


# ---------------------------------------------------------------------- loading
def grid_path(name: str | Path) -> Path:
    """A grid file path, or a name in ``configs/experiments/`` or ``configs/cells/``."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise GridError(f"grid file {str(p)!r} not found")
        return p
    for d in (GRID_DIR, CELLS_DIR):
        q = d / f"{name}.yaml"
        if q.is_file():
            return q
    avail = sorted(x.stem for d in (GRID_DIR, CELLS_DIR) for x in d.glob("*.yaml"))
    raise GridError(f"unknown grid {str(name)!r} (a .yaml path, or one of {avail})")


def _list(grid: Path, key: str, v: Any, kind: type) -> list:
    vals = v if isinstance(v, list) else [v]
    if not vals:
        raise GridError(f"grid {str(grid)!r}: '{key}' is empty")
    for x in vals:
        if not isinstance(x, kind) or isinstance(x, bool):
            raise GridError(
                f"grid {str(grid)!r}: invalid value {x!r} in '{key}': expected {kind.__name__}"
            )
    return vals


def _check_in(grid: Path, key: str, vals: list, allowed: tuple) -> None:
    for x in vals:
        if x not in allowed:
            raise GridError(
                f"grid {str(grid)!r}: unknown {key} {x!r} (valid: {', '.join(allowed)})"
            )


def _overrides(grid: Path, where: str, d: Any) -> tuple[tuple[str, Any], ...]:
    if d is None:
        return ()
    if not isinstance(d, dict):
        raise GridError(f"grid {str(grid)!r}: '{where}' must map dotted config keys to values")
    for k in d:
        if not isinstance(k, str) or not k:
            raise GridError(f"grid {str(grid)!r}: invalid config key {k!r} in '{where}'")
        if k in _RESERVED:
            raise GridError(
                f"grid {str(grid)!r}: '{where}' may not set {k!r} (the cell sets it; use the "
                "grid's tasks/networks/conditions/seeds)"
            )
    return tuple(d.items())


def _value_name(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v).lower()
    if isinstance(v, int | float):
        return f"{v:g}"
    return re.sub(r"[^A-Za-z0-9_.]+", "_", str(v))


def _sweep_variants(grid: Path, sweep: Any) -> tuple[dict[str, list], list[Variant]]:
    if sweep is None:
        return {}, []
    if not isinstance(sweep, dict) or not sweep:
        raise GridError(f"grid {str(grid)!r}: 'sweep' must map dotted config keys to value lists")
    _overrides(grid, "sweep", sweep)
    lists = {}
    for k, v in sweep.items():
        if not isinstance(v, list) or not v:
            raise GridError(f"grid {str(grid)!r}: sweep {k!r} needs a non-empty list, got {v!r}")
        lists[k] = v
    out = []
    for combo in itertools.product(*lists.values()):
        pairs = tuple(zip(lists.keys(), combo))
        name = "-".join(f"{k.split('.')[-1]}{_value_name(v)}" for k, v in pairs)
        out.append(Variant(name, pairs))
    return lists, out


def load_grid(name: str | Path) -> Grid:
    """Read and validate a grid; every cell's training config is built once to check it.

    Raises
    ------
    GridError
        One line naming the file and the bad key or value.
    """
    path = grid_path(name)
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise GridError(f"grid {str(path)!r} is not valid YAML: {first}") from None
    if not isinstance(raw, dict):
        raise GridError(f"grid {str(path)!r} must hold a mapping, got {type(raw).__name__}")
    if is_cells_file(raw):
        return load_cells_file(path, raw)
    unknown = sorted(set(raw) - _GRID_KEYS)
    if unknown:
        raise GridError(
            f"grid {str(path)!r}: unknown key {unknown[0]!r} (valid: {sorted(_GRID_KEYS)})"
        )
    gname = raw.get("name", path.stem)
    if not isinstance(gname, str) or not re.match(r"^[A-Za-z0-9_-]+$", gname):
        raise GridError(f"grid {str(path)!r}: invalid name {gname!r} (letters, digits, _ and -)")
    preset = raw.get("preset", "{task}_{network}")
    if not isinstance(preset, str):
        raise GridError(f"grid {str(path)!r}: invalid preset {preset!r}: expected a string")
    sets = dict(_overrides(path, "set", raw.get("set")))

    variants: dict[str, Variant] = {}
    vraw = raw.get("variants")
    if vraw is not None and not isinstance(vraw, dict):
        raise GridError(f"grid {str(path)!r}: 'variants' must map names to override sets")
    for vname, d in (vraw or {}).items():
        if not isinstance(vname, str) or not _NAME_RE.match(vname):
            raise GridError(f"grid {str(path)!r}: invalid variant name {vname!r} (A-Z a-z 0-9 _ .)")
        ov = _overrides(path, f"variants.{vname}", d)
        if vname == BASE and ov:
            raise GridError(f"grid {str(path)!r}: variant 'base' is the preset as-is: no overrides")
        variants[vname] = Variant(vname, ov)
    sweep, swept = _sweep_variants(path, raw.get("sweep"))
    for v in swept:
        if v.name in variants:
            raise GridError(f"grid {str(path)!r}: sweep variant {v.name!r} is also in 'variants'")
        variants[v.name] = v
    if not variants:
        variants[BASE] = Variant(BASE)

    cells = _cells(path, raw, variants)
    ids = [c.id for c in cells]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise GridError(f"grid {str(path)!r}: cell {dup[0]!r} is listed twice")
    grid = Grid(
        name=gname,
        path=path,
        description=str(raw.get("description", "")),
        preset=preset,
        set=sets,
        variants=variants,
        sweep=sweep,
        cells=cells,
        eval=_eval_spec(path, raw.get("eval")),
    )
    _check_configs(grid)
    return grid


def _cells(path: Path, raw: dict, variants: dict[str, Variant]) -> list[Cell]:
    product_keys = {"tasks", "networks", "conditions", "seeds"} & set(raw)
    if "cells" in raw:
        if product_keys:
            raise GridError(
                f"grid {str(path)!r}: give either 'cells' or the product keys, not both "
                f"(found {sorted(product_keys)})"
            )
        items = raw["cells"]
        if not isinstance(items, list) or not items:
            raise GridError(f"grid {str(path)!r}: 'cells' must be a non-empty list of mappings")
    else:
        if "tasks" not in raw or "networks" not in raw:
            raise GridError(f"grid {str(path)!r}: needs 'tasks' and 'networks' (or 'cells')")
        items = [
            {
                "task": raw["tasks"],
                "network": raw["networks"],
                "condition": raw.get("conditions", ["state"]),
                "seed": raw.get("seeds", [0]),
                "variant": list(variants),
            }
        ]
    out = []
    for i, it in enumerate(items):
        where = f"cells[{i}]" if "cells" in raw else ""
        if not isinstance(it, dict):
            raise GridError(f"grid {str(path)!r}: {where} must be a mapping, got {it!r}")
        bad = sorted(set(it) - _CELL_KEYS)
        if bad:
            raise GridError(
                f"grid {str(path)!r}: unknown key {bad[0]!r} in {where} "
                f"(valid: {sorted(_CELL_KEYS)})"
            )
        for k in ("task", "network"):
            if k not in it:
                raise GridError(f"grid {str(path)!r}: {where} needs '{k}'")
        tasks = _list(path, "tasks", it["task"], str)
        nets = _list(path, "networks", it["network"], str)
        conds = _list(path, "conditions", it.get("condition", "state"), str)
        seeds = _list(path, "seeds", it.get("seed", 0), int)
        vnames = _list(path, "variant", it.get("variant", BASE), str)
        _check_in(path, "task", tasks, TASKS)
        _check_in(path, "network", nets, NETWORKS)
        _check_in(path, "condition", conds, CONDITIONS)
        for s in seeds:
            if s < 0:
                raise GridError(f"grid {str(path)!r}: invalid seed {s!r}: expected >= 0")
        for v in vnames:
            if v not in variants:
                if v == BASE:
                    variants[BASE] = Variant(BASE)
                else:
                    raise GridError(
                        f"grid {str(path)!r}: unknown variant {v!r} (defined: {sorted(variants)})"
                    )
        for t, n, c, s, v in itertools.product(tasks, nets, conds, seeds, vnames):
            out.append(Cell(t, n, c, int(s), variants[v]))
    return out


def select_cells(grid: Grid, patterns: str | None) -> list[Cell]:
    """The cells whose id matches one of the comma-separated fnmatch ``patterns`` (all: None)."""
    import fnmatch

    if not patterns:
        return list(grid.cells)
    pats = [p for p in patterns.split(",") if p]
    for p in pats:
        if not any(fnmatch.fnmatchcase(c.id, p) for c in grid.cells):
            raise GridError(f"no cell of grid {grid.name!r} matches --cells pattern {p!r}")
    return [c for c in grid.cells if any(fnmatch.fnmatchcase(c.id, p) for p in pats)]
