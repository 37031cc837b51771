"""Repository contracts: the README's test command is what CI runs; imports stay light."""

import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)\n```", quick, flags=re.S)


def test_readme_has_two_commands_and_ci_runs_the_test_one():
    cmds = _readme_commands()
    assert len(cmds) == 2, cmds
    test_cmd = next(c for c in cmds if "pytest" in c)
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd in ci.splitlines(), "CI must run the README's test command verbatim"


def test_import_does_not_pull_heavy_optionals():
    code = (
        "import sys, hpga_fast, hpga_fast.nn, hpga_fast.ops, hpga_fast.pga;"
        "bad = [m for m in ('triton', 'robosuite', 'tensorboard') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout


def test_train_help_lists_keys(capsys):
    from hpga_fast.train import main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "python -m hpga_fast.train" in out and "--train.epochs  (int, default 10)" in out
    assert "--network  (str, default hpga_u)" in out
