"""Profiling entry point: ``python -m hpga_fast.profile {kernels,variants,model,convergence,ddp}``.

``kernels`` / ``variants``: per-op kernel benchmarks (:mod:`hpga_fast.profile.kernels`, cases in
:mod:`hpga_fast.profile.cases`); ``model``: training-step timing (:mod:`hpga_fast.profile.model`);
``convergence``: success curves from run dirs (:mod:`hpga_fast.profile.convergence`); ``ddp``:
data-parallel scaling under torchrun (:mod:`hpga_fast.profile.ddp`). Every command writes only
where ``--out`` says (and ``--readme FILE`` when given).
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys

from hpga_fast.atomic import atomic_write
from hpga_fast.ops import FP32_PRECISIONS
from hpga_fast.profile import ddp, kernels
from hpga_fast.profile.common import update_readme_section
from hpga_fast.profile.convergence import ConvergenceError, run_convergence
from hpga_fast.profile.model import run_model
from hpga_fast.profile.model_report import entry_key, model_markdown, ratio_rows, result_precision
from hpga_fast.profile.steps import PROGRESS, ModelOptions

__all__ = ["main"]

log = logging.getLogger(__name__)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m hpga_fast.profile", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("kernels", help="benchmark every PGA op per backend")
    k.add_argument("--backends", default="reference,compile,triton")
    k.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    k.add_argument("--ops", default="", help="comma list of ops (default all, 'PGATr' included)")
    k.add_argument(
        "--no-tf32",
        dest="tf32",
        action="store_false",
        help="exact fp32 matrix products (default: TF32 on, for every backend)",
    )
    k.add_argument("--small", action="store_true", help="hPGA-DP shapes only, no PGATr")
    k.add_argument("--out", required=True, help="json path of the results")
    k.add_argument(
        "--readme",
        default=None,
        metavar="FILE",
        help="also write the table into FILE's <!-- kernels-<card>:start/end --> block",
    )
    k.add_argument("--partial", default=None, help="rows so far, rewritten after each case")
    sub.add_parser("model", help="training-step timing (see hpga_fast.profile.model)",
                   add_help=False)  # fmt: skip
    sub.add_parser("convergence", help="plots from run dirs (see hpga_fast.profile.convergence)",
                   add_help=False)  # fmt: skip
    sub.add_parser("ddp", help="data-parallel scaling under torchrun (see hpga_fast.profile.ddp)",
                   add_help=False)  # fmt: skip
    v = sub.add_parser("variants", help="time every kernel variant of hpga_fast.profile.cases")
    v.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    v.add_argument("--out", required=True)
    v.add_argument("--no-tf32", dest="tf32", action="store_false")
    v.add_argument("--modules", default="", help="e.g. geometric_product,attention (default all)")
    args, rest = p.parse_known_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.cmd in ("model", "convergence"):
        command = "python -m hpga_fast.profile " + " ".join([args.cmd, *rest])
        return (_model if args.cmd == "model" else _convergence)(rest, command)
    if args.cmd == "ddp":
        return ddp.main(rest)
    if rest:
        p.error(f"unrecognized arguments: {' '.join(rest)}")
    args.argv = argv
    if args.cmd == "variants":
        atomic_write(pathlib.Path(args.out), json.dumps(kernels.run_variants(args), indent=1))
        return 0
    result = kernels.run_kernels(args)
    suffix = "" if args.dtype == "fp32" else f"-{args.dtype}"
    out = pathlib.Path(args.out)
    atomic_write(out, json.dumps(result, indent=1))
    table = kernels.markdown_table(result)
    log.info("wrote %s\n%s", out, table)
    if args.readme:
        update_readme_section(f"kernels-{result['card']}{suffix}", table, pathlib.Path(args.readme))
    return 0


def _csv(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def _model_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpga_fast.profile model",
        description="policy training-step profiling (see module doc)",
    )
    p.add_argument("--task", default="stack")
    p.add_argument("--networks", default="unet,transformer,pgatr,hpga_u,hpga_t")
    p.add_argument("--backends", default="reference,compile,triton")
    p.add_argument("--epochs", type=int, default=1, help="timed full epochs per entry")
    p.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    p.add_argument(
        "--max-steps",
        type=int,
        default=0,
        help="cap timed steps per epoch (MET then extrapolated); 0 = full epochs",
    )
    p.add_argument("--graph", action="store_true", help="also time a CUDA-graph captured step")
    p.add_argument(
        "--compile-step",
        action="store_true",
        help="also time torch.compile(compute_loss, mode='reduce-overhead')",
    )
    p.add_argument(
        "--modes",
        default="",
        help="explicit modes, e.g. graph,trace (overrides --graph/--compile-step); trace = "
        "torch.profiler of a few eager steps: launches and the heaviest kernels",
    )
    p.add_argument(
        "--no-split", dest="split", action="store_false", help="eager without the split hooks"
    )
    p.add_argument(
        "--precision",
        choices=FP32_PRECISIONS,
        default="tf32",
        help="fp32 math, the same for every network: tf32 (default) = TF32 matmuls, cuDNN convs "
        "and Triton GEMMs; ieee = exact fp32 everywhere; torch = torch's mixed defaults "
        "(cuDNN convs TF32, matmuls exact)",
    )
    p.add_argument(
        "--tf32", dest="precision", action="store_const", const="tf32", help="--precision=tf32"
    )
    p.add_argument(
        "--preset",
        default=None,
        help="preset instead of <task>_<network> (e.g. tiny), same for every network",
    )
    p.add_argument(
        "--out", default=None, metavar="JSON", help="result file (required unless --render)"
    )
    p.add_argument("--merge", action="store_true", help="add entries to an existing --out file")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm bars")
    p.add_argument(
        "--render",
        default=None,
        metavar="JSON",
        help="only print the table of an existing result file (and write it to --readme FILE)",
    )
    p.add_argument(
        "--readme",
        default=None,
        metavar="FILE",
        help="also write the table into FILE's <!-- model-<card>:start/end --> block",
    )
    return p


def _convergence_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpga_fast.profile convergence",
        description="success vs epoch / training time from run dirs",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument(
        "--evals",
        default="eval*.json",
        help="which evaluation JSONs of each run to read (glob), e.g. 'ddim16-*.json'",
    )
    p.add_argument("--out", required=True, metavar="JSON", help="result file")
    p.add_argument("--out-dir", default=None, help="PNG folder (default: the folder of --out)")
    p.add_argument(
        "--readme",
        default=None,
        metavar="FILE",
        help="also write the table into FILE's <!-- convergence:start/end --> block",
    )
    return p


def _convergence(rest: list[str], command: str) -> int:
    args = _convergence_parser().parse_args(rest)
    args.command = command
    try:
        run_convergence(args)
    except ConvergenceError as exc:
        log.error("%s", exc)
        return 2
    return 0


def _model(rest: list[str], command: str) -> int:
    args, overrides = _model_parser().parse_known_args(rest)
    bad = [o for o in overrides if not o.startswith("--")]
    if bad:
        log.error("unexpected arguments %s (config overrides look like --data.path=...)", bad)
        return 2
    if args.render:
        result = json.loads(pathlib.Path(args.render).read_text())
        md = model_markdown(result)
        log.info("%s", md)
        if args.readme:
            update_readme_section(f"model-{result['card']}", md, pathlib.Path(args.readme))
        return 0
    if not args.out:
        log.error("--out=JSON is required (where to write the results); got none")
        return 2
    modes = _csv(args.modes) or (
        ("eager",)
        + (("graph",) if args.graph else ())
        + (("compile_step",) if args.compile_step else ())
    )
    opts = ModelOptions(
        task=args.task,
        networks=_csv(args.networks),
        backends=_csv(args.backends),
        modes=modes,
        epochs=args.epochs,
        warmup=args.warmup,
        max_steps=args.max_steps,
        preset=args.preset,
        overrides=tuple(overrides),
        precision=args.precision,
        split=args.split,
    )
    PROGRESS["on"] = args.progress
    out = pathlib.Path(args.out)
    previous = json.loads(out.read_text()) if args.merge and out.exists() else None
    if previous is not None:
        was = result_precision(previous)
        if was != opts.precision:
            log.error("--merge: %s was measured with --precision=%s, this run uses %s; write "
                      "another --out instead", out, was, opts.precision)
            return 2

    def write_partial(doc: dict) -> None:
        if previous is None:  # a merge target is only rewritten once, complete
            atomic_write(out, json.dumps(doc, indent=1))

    try:
        result = run_model(opts, command, on_entry=write_partial)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    if previous is not None:
        old = previous
        old_nets = old.get("networks", {})
        for k, v in old_nets.items():
            result["networks"].setdefault(k, v)
        eager_unet = result["networks"].get(entry_key("unet", "none", "eager"))
        if eager_unet is not None and "error" in eager_unet:
            eager_unet = None
        result["ratios"] = ratio_rows(result["networks"], eager_unet)
        result["command"] = f"{old.get('command', '')} ; {command}"
    atomic_write(out, json.dumps(result, indent=1))
    md = model_markdown(result)
    log.info("wrote %s\n%s", out, md)
    if args.readme:
        update_readme_section(f"model-{result['card']}", md, pathlib.Path(args.readme))
    return 0
