"""A plain (non-editable) ``pip install .`` works outside the repository: the presets and grids
of ``configs/`` ship as the package data ``hpga_fast.presets``, so ``--preset=tiny`` and the
experiment grids resolve from any folder. The source checkout reads ``configs/`` itself."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from hpga_fast.config import PRESET_DIR, Config, load_config
from hpga_fast.experiment.grid import GRID_DIR

REPO = Path(__file__).resolve().parents[1]
# what the build reads: pyproject.toml (with its readme) and the mapped package folders
_SOURCES = ("pyproject.toml", "README.md", "hpga_fast", "kernels", "configs")


def _run(cmd: list, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    res = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert res.returncode == 0, f"{cmd}: rc {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res


def _running_site_packages() -> list[str]:
    """The site-packages folders of the interpreter running the tests (a venv's own, plus the
    system's or the user's where that interpreter sees them)."""
    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    return [d for d in dirs if d in sys.path and Path(d).is_dir()]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the venv's python, a folder outside the repository) after ``pip install`` of a copy of
    the sources (the build writes build/ and *.egg-info beside them, so not into the checkout).
    """
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    src.mkdir()
    for name in _SOURCES:
        if (REPO / name).is_dir():
            ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
            shutil.copytree(REPO / name, src / name, ignore=ignore)
        else:
            shutil.copy(REPO / name, src / name)
    # The venv is built on the interpreter running this test: a .pth file puts the running
    # environment's site-packages (torch, numpy, pip, setuptools, ...) after the venv's own, so the
    # install is offline and needs nothing from the system site (where a fresh machine, whose
    # packages live in CI's own venv, has no torch). Paths named in a .pth are not scanned for
    # .pth files, so the running environment's editable install of hpga_fast stays invisible.
    venv.create(root / "venv", system_site_packages=False, with_pip=False)
    py = root / "venv" / "bin" / "python"
    purelib = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    venv_site = Path(_run([py, "-c", purelib], root).stdout.strip())
    (venv_site / "_running_env.pth").write_text("\n".join(_running_site_packages()) + "\n")
    has_wheel = subprocess.run(
        [py, "-c", "import setuptools.command.bdist_wheel"], capture_output=True
    ).returncode
    if has_wheel != 0:  # setuptools < 70.1 builds wheels only with the `wheel` package
        _run([py, "-m", "pip", "install", "-q", "wheel"], root)
    # --ignore-installed: the running environment's hpga_fast (seen through the .pth) is left
    # alone instead of pip trying to uninstall it
    _run(
        [py, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--ignore-installed", "--no-index", src],
        root,
    )  # fmt: skip
    shutil.rmtree(src)  # what runs below can only come from the venv
    work = root / "elsewhere"
    work.mkdir()
    return py, work


def test_source_checkout_reads_configs_beside_the_package():
    assert PRESET_DIR == REPO / "configs" and GRID_DIR == REPO / "configs" / "experiments"


def test_installed_package_finds_presets_and_grids_outside_the_repo(installed):
    py, work = installed
    probe = (
        "import json, hpga_fast\n"
        "from hpga_fast.config import PRESET_DIR, load_config\n"
        "from hpga_fast.experiment.grid import grid_path, load_grid\n"
        "cfg = load_config(['--preset=tiny'])\n"
        "names = [p.relative_to(PRESET_DIR).as_posix() for p in PRESET_DIR.rglob('*.yaml')]\n"
        "print(json.dumps({'pkg': hpga_fast.__file__, 'presets': str(PRESET_DIR),\n"
        "    'names': sorted(names),\n"
        "    'tiny': cfg.to_dict(), 'grid': str(grid_path('paper-table')),\n"
        "    'cells': len(load_grid('paper-table').cells)}))\n"
    )
    got = json.loads(_run([py, "-c", probe], work).stdout)
    venv_dir = py.parents[1]
    assert Path(got["pkg"]).is_relative_to(venv_dir), got["pkg"]
    assert Path(got["presets"]) == Path(got["pkg"]).parent / "presets"
    want = sorted(p.relative_to(PRESET_DIR).as_posix() for p in PRESET_DIR.rglob("*.yaml"))
    assert got["names"] == want and "cells/fidelity-lift.yaml" in want
    assert got["tiny"] == json.loads(json.dumps(load_config(["--preset=tiny"]).to_dict()))
    assert got["tiny"] != json.loads(json.dumps(Config().to_dict()))  # the preset applied
    assert Path(got["grid"]) == Path(got["presets"]) / "experiments" / "paper-table.yaml"
    from hpga_fast.experiment.grid import load_grid

    assert got["cells"] == len(load_grid("paper-table").cells)


def test_installed_train_help_runs_outside_the_repo(installed):
    py, work = installed
    res = _run([py, "-m", "hpga_fast.train", "--help"], work)
    assert "python -m hpga_fast.train" in res.stdout
    # the per-field help lines are read from the installed config.py's comments
    assert "--network  (str, default hpga_u)" in res.stdout
    assert "one evaluation when training ends" in res.stdout
