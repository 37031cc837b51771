"""scripts/offline_host.sh: several copies started at once (cells side by side on one GPU host)
unpack the simulator bundle once, under a lock, and each runs its command with the bundle on its
path. Before the lock two copies untarred into one folder and one failed (2026-12-21, H100)."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _fake_tree(root: Path) -> None:
    """A tree with the host script and a bundle holding one module (a large one, so the
    untar takes long enough for the copies to overlap)."""
    (root / "scripts").mkdir(parents=True)
    shutil.copy(REPO / "scripts" / "offline_host.sh", root / "scripts")
    (root / "kernels").mkdir()
    (root / ".simbundle").mkdir()
    with tarfile.open(root / ".simbundle" / "sim-py312.tgz", "w:gz") as tar:
        for name, text in [("fake_sim.py", "VALUE = 42\n"),
                           ("padding.bin", os.urandom(8 << 20).hex()[: 8 << 20])]:
            data = text.encode()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def test_parallel_copies_unpack_once_and_all_run(tmp_path):
    root = tmp_path / "tree"
    _fake_tree(root)
    env = {**os.environ, "TMPDIR": str(tmp_path / "host")}
    (tmp_path / "host").mkdir()
    # the script's version line imports torch and triton: the test's own interpreter has both
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    cmd = ["bash", str(root / "scripts" / "offline_host.sh"), "python", "-c",
           "import fake_sim; print('value', fake_sim.VALUE)"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(4)]
    outs = [p.communicate(timeout=240) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        assert "value 42" in out
    sim = tmp_path / "host" / "sim"
    assert (sim / "fake_sim.py").is_file() and (sim / ".unpacked").is_file()
    assert not (tmp_path / "host" / "sim.tmp").exists()
