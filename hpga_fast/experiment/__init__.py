"""The paper's experiments as grids of cells: ``python -m hpga_fast.experiment GRID.yaml``.

A grid (``configs/experiments/*.yaml``, :mod:`~hpga_fast.experiment.grid`) names tasks,
networks, conditions (``state``, ``6d``), seeds and override sets; a cells file
(``configs/cells/*.yaml``, :mod:`~hpga_fast.experiment.cellsfile`) lists named runs (preset,
seed, flags) on one demo file; both build the types of :mod:`~hpga_fast.experiment.spec`. Every
cell is trained with the trainer, fitted open-loop, evaluated with rollouts and recorded as one
JSON file (:mod:`~hpga_fast.experiment.runner`, :mod:`~hpga_fast.experiment.records`), in this
process or several at a time in child processes under a deadline, packed in one tar
(:mod:`~hpga_fast.experiment.parallel`); ``report`` renders the records beside the paper's
numbers (:mod:`~hpga_fast.experiment.report`). See :mod:`hpga_fast.experiment.cli` for the
commands and docs/experiments.md for the grids.
"""

from hpga_fast.experiment.grid import Cell, Grid, GridError, load_grid, select_cells

__all__ = ["Cell", "Grid", "GridError", "load_grid", "select_cells"]
