"""Validated configuration dataclasses for training and evaluation.

A configuration is built in layers, later ones winning: the dataclass defaults (the no-argument
CPU default: Lift, a small hPGA-U), a preset ``configs/NAME.yaml`` (``--preset=NAME``), a YAML file
(``--config=PATH``), then dotted command-line flags (``--train.epochs=30`` or ``--train.epochs
30``, :mod:`hpga_fast.flags`). Every layer goes
through :func:`from_dict`, which rejects unknown keys (naming them) and bad values (quoting them)
with ``ValueError``. Presets are plain data: no ``_target_``, no code, no ``eval``.

Flag values are parsed with ``yaml.safe_load`` (``--unet.down_dims=[128,256,512]``,
``--train.amp=bf16``, ``--data.path=null``). A field's ``#`` comment is its ``--help`` line.

The sections' dataclasses and the presets as data live in :mod:`hpga_fast.config_parts`, one
concern a file; this module re-exports them and holds :class:`Config` and the loading.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from hpga_fast.config_parts.common import (  # noqa: F401  (PAPER_EPOCHS: re-exported)
    CONDITIONS,
    NETWORKS,
    PAPER_EPOCHS,
    TASKS,
    _check,
)
from hpga_fast.config_parts.data import DataConfig
from hpga_fast.config_parts.diffusion import DiffusionConfig
from hpga_fast.config_parts.eval import EvalConfig
from hpga_fast.config_parts.model import (  # noqa: F401  (the sub-sections: re-exported)
    CodecConfig,
    ModelConfig,
    PGATrConfig,
    TransformerConfig,
    UnetConfig,
)
from hpga_fast.config_parts.presets import paper_preset, tiny_preset
from hpga_fast.config_parts.train import TrainConfig
from hpga_fast.flags import build as _build
from hpga_fast.flags import parse_tree

__all__ = [
    "CONDITIONS",
    "NETWORKS",
    "TASKS",
    "Config",
    "DataConfig",
    "DiffusionConfig",
    "EvalConfig",
    "ModelConfig",
    "TrainConfig",
    "from_dict",
    "given_keys",
    "load_config",
    "parse_cli",
    "paper_preset",
    "tiny_preset",
    "PRESET_DIR",
]


def _preset_dir() -> Path:
    # A plain `pip install .` ships configs/ as the package data hpga_fast/presets; a source
    # checkout (or an editable install) reads configs/ beside the package.
    here = Path(__file__).resolve().parent
    return here / "presets" if (here / "presets").is_dir() else here.parent / "configs"


PRESET_DIR = _preset_dir()


@dataclass
class Config:
    """Everything a training run needs. Defaults = the no-argument CPU run."""

    task: str = "lift"  # lift, can, stack, square or mug (the robosuite task)
    # denoiser family: unet, transformer, pgatr, hpga_u, hpga_t, mlp_u/t, trans_u/t
    network: str = "hpga_u"
    seed: int = 0  # seeds torch, numpy and the synthetic data
    device: str = "auto"  # auto: cuda if available else cpu
    backend: str = "auto"  # hpga_fast.backend name; auto: native on CPU, triton on CUDA
    out_dir: str | None = None  # None: runs/{task}_{network}_s{seed}
    # torch intra-op threads of training on a CPU; 0: torch's default (the physical cores) shared
    # among this host's torchrun processes. Nothing else runs while a step does (demos are made
    # before, rollout workers -- one thread each -- after or between epochs): 2 threads took a
    # 2-core box's main-job step from 265 to 177 ms (2026-12-21).
    cpu_threads: int = 0
    resume: bool = False  # continue the run in out_dir from its checkpoint.pt
    overwrite: bool = False  # start a new run in a non-empty out_dir, replacing the old run
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(self.task in TASKS, "task", self.task, f"one of {list(TASKS)}")
        _check(self.network in NETWORKS, "network", self.network, f"one of {list(NETWORKS)}")
        _check(
            self.backend in ("auto", "reference", "dense", "native", "compile", "triton"),
            "backend",
            self.backend,
            "'auto', 'reference', 'dense', 'native', 'compile' or 'triton'",
        )
        _check(
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
            "device",
            self.device,
            "'auto', 'cpu' or 'cuda[:N]'",
        )
        _check(self.cpu_threads >= 0, "cpu_threads", self.cpu_threads, ">= 0")
        _check(
            not (self.resume and self.overwrite),
            "overwrite",
            self.overwrite,
            "false with resume=true (continue the run or replace it, not both)",
        )
        _check(
            not (self.train.cuda_graph and self.device == "cpu"),
            "train.cuda_graph",
            self.train.cuda_graph,
            "false with device 'cpu' (CUDA graphs need a CUDA device)",
        )
        for k in ("data", "model", "diffusion", "train", "eval"):
            getattr(self, k).validate(k)

    # ----------------------------------------------------------------- helpers
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def resolved_out_dir(self) -> Path:
        if self.out_dir:
            return Path(self.out_dir)
        return Path("runs") / f"{self.task}_{self.network}_s{self.seed}"

    def default_data_path(self) -> Path:
        return Path("data") / f"{self.task}.hdf5"

    def resolved_data_path(self) -> Path:
        return Path(self.data.path) if self.data.path else self.default_data_path()


# --------------------------------------------------------------------------- (de)serialisation
def from_dict(data: dict, base: Config | None = None) -> Config:
    """Overlay the nested mapping ``data`` on ``base`` (default: the defaults) and validate.

    Raises
    ------
    ValueError
        On an unknown key (named) or a bad value (quoted).
    """
    cfg = _build(Config, data, "", base if base is not None else Config())
    cfg.validate()
    return cfg


def _read_yaml(path: Path) -> dict:
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(
            f"config file {str(path)!r} must hold a mapping, got {type(data).__name__}"
        )
    return data


def preset_path(name: str) -> Path:
    """``configs/NAME.yaml``; ``name`` may also be a path to a YAML file."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    q = PRESET_DIR / f"{name}.yaml"
    if not q.exists():
        avail = sorted(x.stem for x in PRESET_DIR.glob("*.yaml")) if PRESET_DIR.exists() else []
        raise ValueError(f"unknown preset {name!r} (available: {avail})")
    return q


def parse_cli(
    argv: list[str], schema: type | None = None
) -> tuple[dict, str | None, str | None]:
    """Split ``--a.b=v`` / ``--a.b v`` flags into a nested dict plus ``--preset`` and ``--config``.

    The one flag style of :mod:`hpga_fast.flags`. With ``schema`` (:class:`Config`) unknown keys
    are refused naming the closest valid ones, and a bare ``--flag`` is ``true`` for boolean
    fields only; without it any key is read (values YAML-parsed).
    """
    p = parse_tree(argv, schema, extras={"preset": str, "config": str}, positional=0)
    return p.tree, p.extras.get("preset"), p.extras.get("config")


def _leaf_keys(tree: dict, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in tree.items():
        key = f"{prefix}{k}"
        out |= _leaf_keys(v, key + ".") if isinstance(v, dict) else {key}
    return out


def given_keys(argv: list[str]) -> set[str]:
    """Dotted keys that ``argv`` sets through flags, ``--preset`` or ``--config`` (what a
    resumed run compares with its checkpoint; the dataclass defaults are not given)."""
    tree, preset, config_file = parse_cli(list(argv), Config)
    keys = _leaf_keys(tree)
    if preset:
        keys |= _leaf_keys(_read_yaml(preset_path(preset)))
    if config_file:
        keys |= _leaf_keys(_read_yaml(Path(config_file)))
    # saved under their new name
    return {k.replace("data.generate_if_missing", "data.generate") for k in keys}


def load_config(argv: list[str] | None = None, overrides: dict | None = None) -> Config:
    """Build a :class:`Config` from CLI-style flags (defaults < preset < config file < flags)."""
    tree, preset, config_file = parse_cli(list(argv or []), Config)
    cfg = Config()
    if preset:
        cfg = from_dict(_read_yaml(preset_path(preset)), cfg)
    if config_file:
        cfg = from_dict(_read_yaml(Path(config_file)), cfg)
    if tree:
        cfg = from_dict(tree, cfg)
    if overrides:
        cfg = from_dict(overrides, cfg)
    return cfg
