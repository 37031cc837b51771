"""The flags of each ``python -m hpga_fast.profile`` subcommand, as validated dataclasses.

Parsed by :mod:`hpga_fast.flags` (``--key=value`` or ``--key value``; ``-`` and ``_`` alike);
each field's comment is its ``--help`` line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hpga_fast.ops import BACKENDS, FP32_PRECISIONS

__all__ = ["ConvergenceArgs", "DdpArgs", "KernelsArgs", "ModelArgs", "VariantsArgs"]


def _one_of(key: str, value: object, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"invalid value {value!r} for --{key}: expected one of {list(allowed)}")


def _required(key: str, value: object) -> None:
    if value is None:
        raise ValueError(f"--{key} is required (see --help)")


@dataclass
class KernelsArgs:
    """``profile kernels``: benchmark every PGA op per backend."""

    backends: str = "reference,compile,triton"  # comma list of backends
    dtype: str = "fp32"  # fp32 or bf16
    ops: str = ""  # comma list of ops (default all, 'PGATr' included)
    no_tf32: bool = False  # exact fp32 matrix products (default: TF32 on, for every backend)
    small: bool = False  # hPGA-DP shapes only, no PGATr
    out: str | None = None  # required: json path of the results
    # also write the table into FILE's <!-- kernels-<card>:start/end --> block
    readme: str | None = None
    partial: str | None = None  # rows so far, rewritten after each case

    def validate(self) -> None:
        _one_of("dtype", self.dtype, ("fp32", "bf16"))
        _required("out", self.out)


@dataclass
class VariantsArgs:
    """``profile variants``: time every kernel variant of hpga_fast.profile.cases."""

    dtype: str = "fp32"  # fp32 or bf16
    out: str | None = None  # required: json path of the results
    no_tf32: bool = False  # exact fp32 matrix products
    modules: str = ""  # e.g. geometric_product,attention (default all)

    def validate(self) -> None:
        _one_of("dtype", self.dtype, ("fp32", "bf16"))
        _required("out", self.out)


@dataclass
class ModelArgs:
    """``profile model``: training-step timing; other ``--key=value`` flags go to the trainer."""

    task: str = "stack"  # the task whose preset and shapes are timed
    networks: str = "unet,transformer,pgatr,hpga_u,hpga_t"  # comma list of networks
    backends: str = "reference,compile,triton"  # comma list of backends
    epochs: int = 1  # timed full epochs per entry
    warmup: int = 5  # untimed steps first
    max_steps: int = 0  # cap timed steps per epoch (MET then extrapolated); 0 = full epochs
    graph: bool = False  # also time a CUDA-graph captured step
    compile_step: bool = False  # also time torch.compile(compute_loss, mode='reduce-overhead')
    # explicit modes, e.g. graph,trace (overrides --graph/--compile-step); trace = torch.profiler
    # of a few eager steps: launches and the heaviest kernels
    modes: str = ""
    no_split: bool = False  # eager without the split hooks
    # fp32 math, the same for every network: tf32 = TF32 matmuls, cuDNN convs and Triton GEMMs;
    # ieee = exact fp32 everywhere; torch = torch's mixed defaults (cuDNN convs TF32, matmuls exact)
    precision: str = "tf32"
    tf32: bool = False  # the same as --precision=tf32
    preset: str | None = None  # preset instead of <task>_<network> (e.g. tiny), for every network
    out: str | None = None  # result file (required unless --render)
    merge: bool = False  # add entries to an existing --out file
    no_progress: bool = False  # no tqdm bars
    # only print the table of an existing result file (and write it to --readme FILE)
    render: str | None = None
    # also write the table into FILE's <!-- model-<card>:start/end --> block
    readme: str | None = None

    def validate(self) -> None:
        _one_of("precision", self.precision, tuple(FP32_PRECISIONS))
        if self.tf32:
            self.precision = "tf32"


@dataclass
class ConvergenceArgs:
    """``profile convergence RUN_DIR...``: success vs epoch / training time from run dirs."""

    # which evaluation JSONs of each run to read (glob), e.g. 'ddim16-*.json'
    evals: str = "eval*.json"
    out: str | None = None  # required: the result file (JSON)
    out_dir: str | None = None  # PNG folder (default: the folder of --out)
    # also write the table into FILE's <!-- convergence:start/end --> block
    readme: str | None = None

    def validate(self) -> None:
        _required("out", self.out)


@dataclass
class DataPath:
    """``--data.path`` of ``profile ddp``."""

    path: str | None = None  # the demo file of every run (default: the preset's)


@dataclass
class DdpArgs:
    """``profile ddp``: data-parallel (torchrun/DDP) scaling: samples/s, efficiency, losses."""

    task: str = "stack"  # the task of every run
    network: str = "hpga_u"  # the network of every run
    preset: str | None = None  # configs/NAME.yaml (default <task>_<network>)
    nprocs: str = "1,2"  # comma list of process counts (1 is added)
    batch_per_proc: int = 256  # samples per process and step
    steps: int = 500  # optimisation steps of every run
    log_every: int = 10  # steps per logged interval
    scaling: str = "weak"  # weak (batch per process fixed) or strong (total batch fixed)
    device: str = "auto"  # auto, cpu or cuda
    backend: str = "auto"  # auto, reference, dense, compile or triton
    data: DataPath = field(default_factory=DataPath)
    seed: int = 0  # the seed of every run
    work_dir: str = "runs/ddp"  # run folders (logs, intervals)
    no_plain: bool = False  # skip the plain (non-torchrun) run
    # trainer flags passed through to every run, e.g. --extra='--train.lr=1e-4' (repeatable)
    extra: list[str] = field(default_factory=list)
    out: str | None = None  # required: the result file (JSON)
    # also write the table into FILE's <!-- ddp-<card>-x<maxN>:start/end --> block
    readme: str | None = None

    def validate(self) -> None:
        _one_of("scaling", self.scaling, ("weak", "strong"))
        _one_of("device", self.device, ("auto", "cpu", "cuda"))
        _one_of("backend", self.backend, ("auto", *BACKENDS))
        _required("out", self.out)
