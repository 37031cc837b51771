"""One flag style for every CLI (hpga_fast.flags): both flag forms, unknown keys, bad values, help.

Parsing only: no training, rollouts or benchmarks run here.
"""

from __future__ import annotations

import dataclasses
import typing

import pytest
from _cli_testing import one_error

from hpga_fast import eval as ev
from hpga_fast import export as ex
from hpga_fast.cli import UserError
from hpga_fast.config import Config, load_config
from hpga_fast.data import convert as conv
from hpga_fast.data import generate as gen
from hpga_fast.experiment import cli as exp
from hpga_fast.flags import field_help, leaf_fields, parse, parse_tree
from hpga_fast.profile import args as pargs
from hpga_fast.profile.cli import main as profile_main
from hpga_fast.train import main as train_main


def _split(argv: list[str]) -> list[str]:
    """``--k=v`` -> ``--k v`` (the other form of the same command line)."""
    out = []
    for a in argv:
        k, sep, v = a.partition("=")
        out += [k, v] if sep and a.startswith("--") else [a]
    return out


def _dataclasses(cls: type) -> list[type]:
    found = [cls]
    for tp in typing.get_type_hints(cls).values():
        if dataclasses.is_dataclass(tp):
            found += _dataclasses(tp)
    return found


# ------------------------------------------------------------------ both forms, every CLI
def test_train_both_forms_give_the_same_config():
    argv = ["--task=can", "--train.epochs=3", "--train.lr=1e-3", "--data.path=d/x.hdf5",
            "--model.unet.down_dims=[32,64]", "--out-dir=runs/x", "--resume=true"]  # fmt: skip
    a, b = load_config(argv), load_config(_split(argv))
    assert a == b
    assert (a.task, a.train.epochs, a.train.lr, a.data.path) == ("can", 3, 1e-3, "d/x.hdf5")
    assert a.model.unet.down_dims == [32, 64] and a.out_dir == "runs/x" and a.resume
    # a bare boolean flag is true, at the end or before another flag
    c = load_config(["--data.synthetic", "--resume", "--seed", "4"])
    assert c.data.synthetic and c.resume and c.seed == 4


CASES = [
    (
        "eval",
        lambda argv: ev._parse(argv),
        ["--checkpoint=runs/a", "--rollouts=5", "--max_steps=40", "--out=r/2026.json",
         "--device=cuda", "--seed0=3"],  # fmt: skip
        {"checkpoint": "runs/a", "rollouts": 5, "max_steps": 40, "out": "r/2026.json"},
    ),
    (
        "export",
        lambda argv: vars(ex._parse(argv)),
        ["--checkpoint=runs/a", "--out=runs/a/e", "--overwrite=true"],
        {"checkpoint": "runs/a", "out": "runs/a/e", "overwrite": True},
    ),
    (
        "generate",
        lambda argv: vars(parse(argv, gen.GenerateArgs, dashes=True)[0]),
        ["--task=stack", "--episodes=7", "--out=d/s.hdf5", "--source-demos=src.hdf5",
         "--max_attempts=30", "--no-progress=true"],  # fmt: skip
        {"task": "stack", "episodes": 7, "source_demos": "src.hdf5", "max_attempts": 30,
         "no_progress": True},  # fmt: skip
    ),
    (
        "convert",
        lambda argv: (lambda a, p: {**vars(a), "files": p.positional})(
            *parse(argv, conv.ConvertArgs, positional=2, dashes=True)),
        ["in.hdf5", "out.hdf5", "--workers=2", "--model=env", "--no-progress=true"],
        {"workers": 2, "model": "env", "no_progress": True, "files": ["in.hdf5", "out.hdf5"]},
    ),
    (
        "profile kernels",
        lambda argv: vars(parse(argv, pargs.KernelsArgs, dashes=True)[0]),
        ["--backends=reference,triton", "--ops=PGATr", "--out=k.json", "--no-tf32=true"],
        {"backends": "reference,triton", "ops": "PGATr", "out": "k.json", "no_tf32": True},
    ),
    (
        "experiment",
        lambda argv: exp._parse(argv, exp.RunArgs),
        ["stack-curve", "--cells=*-unet-*", "--workers=3", "--deadline-s=60", "--dry-run=true"],
        None,
    ),
]


@pytest.mark.parametrize("name,read,argv,want", CASES, ids=[c[0] for c in CASES])
def test_both_flag_forms_parse_the_same(name, read, argv, want):
    a, b = read(argv), read(_split(argv))
    assert a == b
    if want is not None:
        assert {k: a[k] for k in want} == want
    else:  # experiment: (RunArgs, grid)
        args, grid = a
        assert grid == "stack-curve" and args.cells == "*-unet-*" and args.workers == 3
        assert args.deadline_s == 60.0 and args.dry_run


def test_profile_ddp_list_flag_repeats_and_dotted_key():
    argv = ["--extra=--train.lr=1e-4", "--extra", "--seed=1", "--data.path", "d.hdf5", "--out=o"]
    # "--extra --seed=1": a value may not start with "--", so this --extra lacks one
    with pytest.raises(UserError, match="--extra needs a value"):
        parse(argv, pargs.DdpArgs, dashes=True)
    a, _ = parse(["--extra=--train.lr=1e-4", "--extra=--seed=1", "--data.path", "d.hdf5",
                  "--out=o"], pargs.DdpArgs, dashes=True)  # fmt: skip
    assert a.extra == ["--train.lr=1e-4", "--seed=1"] and a.data.path == "d.hdf5"


def test_bare_flag_is_true_for_booleans_only():
    with pytest.raises(UserError, match=r"--train.epochs needs a value"):
        load_config(["--train.epochs", "--resume"])
    cfg = load_config(["--resume", "false", "--train.ema", "--train.epochs", "2"])
    assert cfg.resume is False and cfg.train.ema is True and cfg.train.epochs == 2
    with pytest.raises(UserError, match="unexpected argument 'stray'"):
        load_config(["--resume", "stray"])


# ------------------------------------------------------------------ unknown keys
UNKNOWN = [
    (lambda: train_main(["--train.epoch=3"]), "unknown flag 'train.epoch'", "train.epochs"),
    (lambda: train_main(["--trian.lr", "1"]), "unknown flag 'trian.lr'", "train.lr"),
    (lambda: ev.main(["--checkpoint=x", "--rollout=3"]), "unknown flag 'rollout'", "rollouts"),
    (lambda: ex.main(["--checkpoit", "x"]), "unknown flag 'checkpoit'", "checkpoint"),
    (lambda: gen.main(["--task=lift", "--max-attemps", "3"]), "'max-attemps'", "max-attempts"),
    (lambda: profile_main(["kernels", "--opps=x", "--out=o"]), "'opps'", "ops"),
    (lambda: conv.main(["a.hdf5", "b.hdf5", "--worker=2"]), "unknown flag 'worker'", "workers"),
    (lambda: profile_main(["kernls", "--out=o"]), "got 'kernls'", "kernels"),
    (lambda: exp.main(["g", "--cell", "x"]), "unknown flag 'cell'", "cells"),
]


@pytest.mark.parametrize("call,needle,close", UNKNOWN)
def test_unknown_key_is_one_line_naming_it_and_a_close_match(call, needle, close, caplog):
    assert call() == 2
    one_error(caplog, needle, f"closest: {close}")


# ------------------------------------------------------------------ bad values
BAD = [
    (lambda: train_main(["--train.epochs", "many"]), "'many'", "'train.epochs'"),
    (lambda: ev.main(["--checkpoint=x", "--rollouts", "two"]), "'two'", "--rollouts"),
    (lambda: gen.main(["--task=lift", "--out=x.hdf5", "--episodes", "x"]), "'x'", "--episodes"),
    (lambda: ex.main(["--checkpoint=x", "--overwrite=maybe"]), "'maybe'", "--overwrite"),
    (lambda: profile_main(["kernels", "--dtype", "fp8", "--out=o"]), "'fp8'", "--dtype"),
    (lambda: exp.main(["g", "--workers=lots"]), "'lots'", "--workers"),
]


@pytest.mark.parametrize("call,value,key", BAD)
def test_bad_value_names_the_key_and_the_value(call, value, key, caplog):
    assert call() == 2
    one_error(caplog, "invalid value", value, key)


# ------------------------------------------------------------------ help
def test_every_config_field_has_help_text():
    for cls in _dataclasses(Config):
        helps = field_help(cls)
        for f in dataclasses.fields(cls):
            if not dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name]):
                assert helps.get(f.name), f"{cls.__name__}.{f.name} has no help comment"


HELP = [
    (lambda: train_main(["--help"]), Config, False),
    (lambda: ev.main(["--help"]), ev.EvalArgs, False),
    (lambda: ex.main(["--help"]), ex.ExportArgs, False),
    (lambda: gen.main(["--help"]), gen.GenerateArgs, True),
    (lambda: profile_main(["kernels", "--help"]), pargs.KernelsArgs, True),
    (lambda: profile_main(["variants", "--help"]), pargs.VariantsArgs, True),
    (lambda: profile_main(["model", "--help"]), pargs.ModelArgs, True),
    (lambda: profile_main(["convergence", "--help"]), pargs.ConvergenceArgs, True),
    (lambda: profile_main(["ddp", "--help"]), pargs.DdpArgs, True),
    (lambda: exp.main(["--help"]), exp.RunArgs, True),
    (lambda: exp.main(["report", "--help"]), exp.ReportArgs, True),
]


@pytest.mark.parametrize("call,cls,dashes", HELP, ids=[h[1].__name__ for h in HELP])
def test_help_lists_every_field_with_its_help(call, cls, dashes, capsys):
    assert call() == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    for key in leaf_fields(cls):
        shown = "--" + (key.replace("_", "-") if dashes else key)
        i = next((n for n, ln in enumerate(lines) if ln.startswith(f"  {shown}  (")), None)
        assert i is not None, f"{shown} missing from --help"
        *path, leaf = key.split(".")
        owner = cls
        for p in path:
            owner = typing.get_type_hints(owner)[p]
        want = field_help(owner).get(leaf)
        assert want, f"{key} has no help text"
        assert lines[i + 1].strip() and lines[i + 1].strip() in want, (key, lines[i + 1])


def test_tree_without_schema_reads_any_key():
    p = parse_tree(["--k", "3", "--f", "--g=x y"], None)
    assert p.tree == {"k": 3, "f": True, "g": "x y"}


def test_string_fields_keep_the_text_as_typed():
    a, _ = parse(["--ops=", "--out", "2026.json", "--partial=null"], pargs.KernelsArgs)
    assert (a.ops, a.out, a.partial) == ("", "2026.json", None)
    assert load_config(["--out_dir", "123"]).out_dir == "123"
