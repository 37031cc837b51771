"""Profiling entry point: ``python -m hpga_fast.profile {kernels,variants,model,convergence,ddp}``.

``kernels`` / ``variants``: per-op kernel benchmarks (:mod:`hpga_fast.profile.kernels`, cases in
:mod:`hpga_fast.profile.cases`); ``model``: training-step timing (:mod:`hpga_fast.profile.model`);
``convergence``: success curves from run dirs (:mod:`hpga_fast.profile.convergence`); ``ddp``:
data-parallel scaling under torchrun (:mod:`hpga_fast.profile.ddp`); ``cpu``: the 4-block
P-GATr per backend against GATr on the CPU (:mod:`hpga_fast.profile.cpu`). Every command writes only
where ``--out`` says (and ``--readme FILE`` when given).
"""

from __future__ import annotations

import difflib
import json
import logging
import pathlib
import sys
import types

from hpga_fast.atomic import atomic_write
from hpga_fast.cli import UserError, run_cli
from hpga_fast.flags import help_text, parse
from hpga_fast.profile import cpu, ddp, kernels
from hpga_fast.profile.args import ConvergenceArgs, DdpArgs, KernelsArgs, ModelArgs, VariantsArgs
from hpga_fast.profile.common import update_readme_section
from hpga_fast.profile.convergence import ConvergenceError, run_convergence
from hpga_fast.profile.model import run_model
from hpga_fast.profile.model_report import entry_key, model_markdown, ratio_rows, result_precision
from hpga_fast.profile.steps import PROGRESS, ModelOptions

__all__ = ["main"]

log = logging.getLogger(__name__)


_COMMANDS = {
    "kernels": KernelsArgs,
    "variants": VariantsArgs,
    "model": ModelArgs,
    "convergence": ConvergenceArgs,
    "ddp": DdpArgs,
    "cpu": cpu.CpuArgs,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    return run_cli(lambda: _main(argv), log)


def _main(argv: list[str]) -> int:
    cmd = argv[0] if argv else None
    if cmd in ("-h", "--help"):
        lines = [f"  {k:12s} {c.__doc__.split(': ', 1)[-1].strip()}" for k, c in _COMMANDS.items()]
        sys.stdout.write(__doc__ + "\nSubcommands (each with --help):\n" + "\n".join(lines) + "\n")
        return 0
    if cmd not in _COMMANDS:
        near = difflib.get_close_matches(str(cmd), list(_COMMANDS), n=1)
        hint = f"; closest: {near[0]}" if near else ""
        raise UserError(
            f"expected a subcommand, one of {list(_COMMANDS)}, got {cmd!r}{hint} (see --help)"
        )
    rest = argv[1:]
    if any(a in ("-h", "--help") for a in rest):
        usage = f"python -m hpga_fast.profile {cmd} [--key=value | --key value ...]"
        if cmd == "convergence":
            usage = "python -m hpga_fast.profile convergence RUN_DIR... --out=JSON [...]"
        usage += "\n\n" + _COMMANDS[cmd].__doc__
        sys.stdout.write(help_text(_COMMANDS[cmd], usage, dashes=True))
        return 0
    if cmd == "ddp":
        return ddp.main(rest)
    command = "python -m hpga_fast.profile " + " ".join([cmd, *rest])
    if cmd == "model":
        return _model(rest, command)
    if cmd == "convergence":
        return _convergence(rest, command)
    if cmd == "cpu":
        return _cpu(rest, command)
    cls = _COMMANDS[cmd]
    parsed, _ = parse(rest, cls, dashes=True)
    args = types.SimpleNamespace(**vars(parsed), tf32=not parsed.no_tf32, argv=argv)
    if cmd == "variants":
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


def _cpu(rest: list[str], command: str) -> int:
    args, _ = parse(rest, cpu.CpuArgs, dashes=True)
    result = cpu.run_cpu(args, command)
    out = pathlib.Path(args.out)
    atomic_write(out, json.dumps(result, indent=1))
    table = cpu.markdown(result)
    log.info("wrote %s\n%s", out, table)
    if args.readme:
        update_readme_section("cpu-pgatr", table, pathlib.Path(args.readme))
    return 0


def _csv(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def _convergence(rest: list[str], command: str) -> int:
    parsed, p = parse(rest, ConvergenceArgs, positional=None, dashes=True)
    if not p.positional:
        raise UserError("convergence needs at least one RUN_DIR (see --help)")
    args = types.SimpleNamespace(**vars(parsed), run_dirs=p.positional, command=command)
    try:
        run_convergence(args)
    except ConvergenceError as exc:
        log.error("%s", exc)
        return 2
    return 0


def _model(rest: list[str], command: str) -> int:
    try:
        args, p = parse(rest, ModelArgs, dashes=True, passthrough=True)
    except UserError as e:
        if "unexpected argument" in str(e):
            raise UserError(f"{e} (config overrides look like --data.path=...)") from None
        raise
    overrides = p.rest  # trainer flags, checked by the trainer's config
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
        split=not args.no_split,
    )
    PROGRESS["on"] = not args.no_progress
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
