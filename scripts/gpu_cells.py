"""Train, fit open-loop and evaluate a list of run cells on one GPU host, several at a time.

A cell is one training run (preset, seed, extra flags); for each, in order:
``python -m hpga_fast.train`` (captured step, TF32, no evaluation inside), then
``scripts/open_loop_fit.py`` on the export (DDPM-20 chunks against the demos, no simulator), then
``python -m hpga_fast.eval`` with 50 rollouts (DDPM-100, each worker's policy on the GPU).
Cells run ``--parallel`` at a time in the order of the file; a cell is not started when fewer
than ``--cell-s`` seconds are left before ``--deadline-s``; every subprocess is killed at the
deadline. After each step the small result files of every cell are packed again into
``OUT/cells.tar`` (a GPU host's output folder takes few files), so a call cut short still
returns what finished.

    python scripts/gpu_cells.py CELLS.yaml --out DIR [--only GLOB] [--parallel 3]

CELLS.yaml::

    data: data/stack.hdf5          # the demos (carried, or generated beforehand)
    flags: [--train.cuda_graph=true, ...]   # for every cell
    cells:
      - {name: stack-hpga_u-s0, preset: stack_hpga_u, seed: 0, flags: [--diffusion.eta=0.5]}
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import logging
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import yaml

log = logging.getLogger("gpu_cells")
ROOT = Path(__file__).resolve().parents[1]
# config.json: the export's config and provenance (policy.json in exports before 2026-12-18)
_SMALL = ("summary.json", "metrics.jsonl", "config.yaml", "config.json", "policy.json")


def _fail(msg: str) -> None:
    sys.stderr.write(f"gpu_cells: {msg}\n")
    raise SystemExit(2)


def load_cells(path: Path) -> tuple[dict, list[dict]]:
    """The spec and its cells, each checked for a name, a preset and a seed."""
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        _fail(f"cannot read {str(path)!r}: {e}")
    if not isinstance(spec, dict) or not isinstance(spec.get("cells"), list):
        _fail(f"{str(path)!r} needs a 'cells' list")
    names = set()
    for c in spec["cells"]:
        if not isinstance(c, dict) or not {"name", "preset", "seed"} <= set(c):
            _fail(f"a cell needs name, preset and seed, got {c!r}")
        if c["name"] in names:
            _fail(f"cell name {c['name']!r} appears twice")
        names.add(c["name"])
    return spec, spec["cells"]


class Runner:
    def __init__(self, spec: dict, out: Path, a: argparse.Namespace) -> None:
        self.spec, self.out, self.a = spec, out, a
        self.t_end = time.monotonic() + a.deadline_s
        # cells' files are staged outside OUT: a GPU host returns only a few files from it
        self.stage = Path(tempfile.mkdtemp(prefix="gpu_cells_")) / "cells"
        self.lock = threading.Lock()

    def left(self) -> float:
        return self.t_end - time.monotonic()

    def _run(self, cmd: list[str], logf: Path) -> int:
        budget = self.left()
        if budget < 5:
            return 124
        with open(logf, "w") as fh:
            try:
                return subprocess.run(
                    cmd, stdout=fh, stderr=subprocess.STDOUT, timeout=budget, cwd=ROOT
                ).returncode
            except subprocess.TimeoutExpired:
                return 124

    def pack(self) -> None:
        with self.lock:
            tmp = self.out / "cells.tar.tmp"
            with tarfile.open(tmp, "w") as tf:
                tf.add(self.stage, arcname="cells")
            os.replace(tmp, self.out / "cells.tar")

    def cell(self, c: dict) -> dict:
        name, a = c["name"], self.a
        d = self.stage / name
        d.mkdir(parents=True, exist_ok=True)
        res: dict = {"name": name, "preset": c["preset"], "seed": c["seed"],
                     "flags": c.get("flags", [])}  # fmt: skip
        if self.left() < a.cell_s:
            res["status"] = "not started: too little time left"
            return self._record(d, res)
        run = ROOT / "runs" / "cells" / name
        if run.exists():
            shutil.rmtree(run)
        py = sys.executable
        t0 = time.monotonic()
        rc = self._run(
            [py, "-m", "hpga_fast.train", f"--preset={c['preset']}", f"--seed={c['seed']}",
             f"--out_dir={run}", f"--data.path={self.spec['data']}",
             *self.spec.get("flags", []), *c.get("flags", [])],
            d / "train.log",
        )  # fmt: skip
        res["train_s"] = time.monotonic() - t0
        for f in _SMALL:
            for src in (run / f, run / "export" / f):
                if src.exists():
                    shutil.copy(src, d / (f if src.parent == run else f"export-{f}"))
        if rc != 0 or not (run / "export" / "config.json").exists():
            res["status"] = f"train failed (rc {rc})"
            return self._record(d, res)
        self.pack()
        rc = self._run(
            [py, "scripts/open_loop_fit.py", "--data", self.spec["data"], str(run / "export"),
             "--device", a.device, "--out", str(d / "fit.json")],
            d / "fit.log",
        )  # fmt: skip
        res["fit_rc"] = rc
        t0 = time.monotonic()
        rc = self._run(
            [py, "-m", "hpga_fast.eval", f"--checkpoint={run / 'export'}",
             f"--rollouts={a.rollouts}", f"--workers={a.eval_workers}", f"--device={a.device}",
             f"--out={d / 'eval.json'}"],
            d / "eval.log",
        )  # fmt: skip
        res["eval_s"] = time.monotonic() - t0
        res["status"] = "done" if rc == 0 else f"eval failed (rc {rc})"
        if (d / "eval.json").exists():
            res["success_rate"] = json.loads((d / "eval.json").read_text())["success_rate"]
        return self._record(d, res)

    def _record(self, d: Path, res: dict) -> dict:
        (d / "cell.json").write_text(json.dumps(res, indent=1))
        self.pack()
        log.info("%s: %s %s", res["name"], res["status"], res.get("success_rate", ""))
        return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", default="*", help="fnmatch pattern on cell names")
    ap.add_argument("--parallel", type=int, default=3)
    ap.add_argument("--deadline-s", type=float, default=540.0)
    ap.add_argument("--cell-s", type=float, default=150.0,
                    help="do not start a cell with fewer seconds left")  # fmt: skip
    ap.add_argument("--rollouts", type=int, default=50)
    ap.add_argument("--eval-workers", type=int, default=5)
    ap.add_argument(
        "--device", default="cuda", choices=("cuda", "cpu"),
        help="where the open-loop fit and the rollout workers run the policy",
    )  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for k in ("parallel", "rollouts", "eval_workers"):
        if getattr(a, k) < 1:
            _fail(f"--{k.replace('_', '-')} must be >= 1, got {getattr(a, k)}")
    spec, cells = load_cells(a.cells)
    cells = [c for c in cells if fnmatch.fnmatch(c["name"], a.only)]
    if not cells:
        _fail(f"no cell matches --only={a.only!r}")
    if not Path(spec.get("data", "")).exists():
        _fail(f"data file {spec.get('data')!r} does not exist")
    a.out.mkdir(parents=True, exist_ok=True)
    r = Runner(spec, a.out, a)
    r.stage.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(a.parallel) as ex:
        results = list(ex.map(r.cell, cells))
    (a.out / "cells.json").write_text(json.dumps(results, indent=1))
    r.pack()
    for x in results:
        sys.stdout.write(f"{x['name']:40s} {x['status']:30s} {x.get('success_rate', '')}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
