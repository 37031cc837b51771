"""Training: ``python -m hpga_fast.train [--key=value ...]`` (``--help`` lists the keys).

Modules, one concern each:

* :mod:`~hpga_fast.train.cli` — the command line (``main``);
* :mod:`~hpga_fast.train.run` — one run from a config (``train``): run directory, resume,
  checkpoint/export/evaluation cadence, summary;
* :mod:`~hpga_fast.train.trainer` — the :class:`Trainer` and its epoch loop;
* :mod:`~hpga_fast.train.data` — the training set as stacked tensors (hdf5 demos, generated
  when missing, or synthetic samples);
* :mod:`~hpga_fast.train.checkpoint` — checkpoint files and EMA exports;
* :mod:`~hpga_fast.train.captured` — the training step captured as one CUDA graph;
* :mod:`~hpga_fast.train.distributed` — data parallelism under ``torchrun``;
* :mod:`~hpga_fast.train.rundir` — run-directory lock and resume rules.
"""

from hpga_fast.train.checkpoint import export_checkpoint, load_checkpoint_file
from hpga_fast.train.cli import main
from hpga_fast.train.data import load_training_tensors, synthetic_tensors
from hpga_fast.train.run import train
from hpga_fast.train.trainer import NonFiniteLoss, Trainer, resolve_device

__all__ = [
    "main",
    "train",
    "Trainer",
    "synthetic_tensors",
    "load_training_tensors",
    "resolve_device",
    "export_checkpoint",
    "load_checkpoint_file",
    "NonFiniteLoss",
]
