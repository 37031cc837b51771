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


def _code_files():
    for pattern in ("hpga_fast/**/*.py", "kernels/*.py", "scripts/*.py", "docs/*.md"):
        yield from sorted(ROOT.glob(pattern))


def test_switches_are_documented_and_read_in_one_place():
    """Every ``HPGA_*`` environment variable the code or docs name is a row of the README's
    switch table and vice versa; each is parsed in one file; in the kernel package only
    ``_config.py`` reads the environment."""
    names = re.compile(r"\bHPGA_[A-Z0-9_]+\b")
    used = {n for f in _code_files() for n in names.findall(f.read_text())}
    readme = (ROOT / "README.md").read_text()
    table = set(re.findall(r"^\| `(HPGA_[A-Z0-9_]+)` \|", readme, flags=re.M))
    assert used == table, (sorted(used - table), sorted(table - used))
    for name in table:
        read = re.compile(rf"""environ(\.get\(|\[)\s*["']{name}["']|getenv\(\s*["']{name}["']""")
        readers = [f for f in _code_files() if f.suffix == ".py" and read.search(f.read_text())]
        assert len(readers) == 1, (name, readers)
    for f in sorted((ROOT / "kernels").glob("*.py")):
        if f.name != "_config.py":
            assert "environ" not in f.read_text() and "getenv" not in f.read_text(), f


def test_kernels_import_only_public_pga_names():
    """The kernel package sits on ``hpga_fast.pga`` only, and on its public names."""
    import ast

    for f in sorted((ROOT / "kernels").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods, names = [node.module], [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                mods, names = [a.name for a in node.names], []
            else:
                continue
            for mod in mods:
                if mod.split(".")[0] == "hpga_fast":
                    assert mod.startswith("hpga_fast.pga"), (f.name, mod)
                    assert not any(p.startswith("_") for p in mod.split(".")), (f.name, mod)
                    assert not any(n.startswith("_") for n in names), (f.name, mod, names)


MAX_LINES = 700


def test_no_source_file_over_700_lines():
    """Files of a few hundred lines, one concern each: no ``.py`` file under hpga_fast/, kernels/,
    scripts/ or tests/ is over 700 lines, except generated code (a first line saying so)."""
    long = []
    for top in ("hpga_fast", "kernels", "scripts", "tests"):
        for f in sorted((ROOT / top).rglob("*.py")):
            text = f.read_text()
            if text.startswith('"""GENERATED'):
                continue
            n = len(text.splitlines())
            if n > MAX_LINES:
                long.append(f"{f.relative_to(ROOT)}: {n} lines")
    assert not long, long
