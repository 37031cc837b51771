"""No OpenGL unless frames are rendered, and pool workers that cannot start, or die while
working, end their caller.

The worker tests put a broken ``robosuite`` package first on ``sys.path`` (spawned workers get
the parent's ``sys.path``), as a GPU host without ``libEGL`` broke every rollout worker at
``import robosuite`` on 2026-12-21; the pool then respawned them forever.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hpga_fast.envs import gl

needs_sim = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                               reason="robosuite not installed")


class StillPolicy:
    """Holds the robot where it is; refuses to start in a worker that has bound OpenGL."""

    def reset(self):
        pass

    def act(self, history):
        from hpga_fast.envs import geometry as G

        o = history[-1]
        q = G.quat_multiply(o["eef_quat"], np.array([0, 0, -np.sqrt(0.5), np.sqrt(0.5)]))
        return np.repeat(G.pose_to_action(o["eef_pos"], q, -1.0)[0][None], 2, axis=0)


class DyingPolicy(StillPolicy):
    """Kills its own process at its first action, as a crash in native code would."""

    def act(self, history):
        os.kill(os.getpid(), signal.SIGKILL)


def dying_policy():
    return DyingPolicy()


def _square_or_die(x):
    if x == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _pid(_):
    import time

    time.sleep(0.05)  # long enough that both workers take some
    return os.getpid()


def still_policy_without_gl():
    """Factory run in each worker after its env is built (robosuite imported by then)."""
    bound = [m for m in ("OpenGL", "mujoco.egl", "mujoco.osmesa") if m in sys.modules]
    if bound:
        raise RuntimeError(f"this worker bound OpenGL: {bound}")
    return StillPolicy()


@contextlib.contextmanager
def deadline(seconds: int):
    """Fail instead of hanging (the bug this file guards against is a hang)."""

    def fire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture
def broken_robosuite(tmp_path: Path, monkeypatch):
    """Workers started now fail at ``import robosuite``; this process keeps the real one."""
    import robosuite  # noqa: F401  (the parent's, imported before the broken one shadows it)

    pkg = tmp_path / "shadow" / "robosuite"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(
        "raise ImportError('found no EGL library to bind to (test stand-in)')\n")
    monkeypatch.syspath_prepend(str(pkg.parent))


def test_use_backend_sets_both_variables_and_refuses_unknown(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "")  # restored after the test
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    gl.use_backend("osmesa")
    assert (os.environ["MUJOCO_GL"], os.environ["PYOPENGL_PLATFORM"]) == ("osmesa", "osmesa")
    gl.use_backend(gl.NO_GL)
    assert os.environ["MUJOCO_GL"] == "disable" and "PYOPENGL_PLATFORM" not in os.environ
    with pytest.raises(ValueError, match="got 'bogus'"):
        gl.use_backend("bogus")


def test_render_backend_follows_the_user_then_the_host(monkeypatch):
    monkeypatch.setattr(gl, "_USER_GL", "")
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl.render_backend() == "osmesa"
    gl.use_backend(gl.NO_GL)  # ours, not the user's: the host decides
    assert gl.render_backend() == ("egl" if gl.gpu_host() else "osmesa")
    monkeypatch.setattr(gl, "_USER_GL", "egl")  # as the user's environment had it at start
    assert gl.render_backend() == "egl"


@pytest.mark.sim
@needs_sim
def test_rollout_workers_bind_no_gl_whatever_mujoco_gl_says(monkeypatch):
    from hpga_fast.envs.rollout import evaluate

    monkeypatch.setenv("MUJOCO_GL", "bogus")  # mujoco refuses this value at import
    with deadline(120):
        res = evaluate("lift", still_policy_without_gl, n_rollouts=2, workers=2, max_steps=3,
                       progress=False)
    assert res["n_rollouts"] == 2 and res["env_steps"] == 6


@pytest.mark.sim
@needs_sim
def test_a_rollout_worker_that_cannot_start_ends_evaluate(broken_robosuite):
    from hpga_fast.envs.pool import WorkerStartError
    from hpga_fast.envs.rollout import evaluate

    with deadline(120), pytest.raises(WorkerStartError) as info:
        evaluate("lift", still_policy_without_gl, n_rollouts=4, workers=2, max_steps=3,
                 progress=False)
    msg = str(info.value)
    assert "a rollout worker (pid" in msg and "could not start: ImportError: found no EGL" in msg
    assert "robosuite/__init__.py" in msg  # the worker's traceback travels with it


@pytest.mark.sim
@needs_sim
def test_a_demo_worker_that_cannot_start_ends_generate(broken_robosuite, tmp_path: Path):
    from hpga_fast.data.generate import generate
    from hpga_fast.envs.pool import WorkerStartError

    out = tmp_path / "lift.hdf5"
    with deadline(120), pytest.raises(WorkerStartError, match="a demo generation worker .* "
                                      "could not start: ImportError: found no EGL"):
        generate("lift", episodes=2, out=out, workers=2, progress=False, style="scripted",
                 source="expert")
    assert not out.exists()


def test_worker_pool_maps_and_a_worker_that_dies_ends_the_map(caplog):
    from hpga_fast.cli import run_cli
    from hpga_fast.envs.pool import WorkerDiedError, WorkerPool

    with deadline(120):
        with WorkerPool(2, int, (), "test") as pool:  # int(): a do-nothing initializer
            assert sorted(pool.imap_unordered(_square_or_die, [3, 1, 2])) == [1, 4, 9]
            assert list(pool.imap_unordered(_square_or_die, [])) == []
        with pytest.raises(WorkerDiedError) as info:
            with WorkerPool(2, int, (), "test") as pool:
                pids = set(pool.imap_unordered(_pid, range(6)))
                list(pool.imap_unordered(_square_or_die, [1, "die", 2, 3]))
    assert pids and all(not Path(f"/proc/{p}").exists() for p in pids)  # ended and reaped
    # which worker, and how: the one that killed itself, not the ones the pool ended after it
    assert re.fullmatch(
        r"a test worker process died while working \(pid (\d+) killed by "
        r"SIGKILL: out of memory, or killed from outside\); stopped instead of "
        r"waiting for its lost work",
        str(info.value),
    ), str(info.value)
    assert int(re.search(r"pid (\d+)", str(info.value))[1]) in pids

    def dies():
        with WorkerPool(2, int, (), "test") as pool:
            list(pool.imap_unordered(_square_or_die, ["die"]))

    # every CLI runs its body through run_cli: one error line, exit code 1 (not a usage error)
    with deadline(120), caplog.at_level(logging.ERROR):
        assert run_cli(dies, logging.getLogger("test")) == 1
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert errors[0].startswith("a test worker process died while working (pid ")
    assert not any(r.exc_info for r in caplog.records)  # no traceback logged with it


@pytest.mark.sim
@needs_sim
def test_a_rollout_worker_that_dies_mid_episode_ends_evaluate():
    from hpga_fast.envs.pool import WorkerDiedError
    from hpga_fast.envs.rollout import evaluate

    with deadline(120), pytest.raises(WorkerDiedError, match="a rollout worker process died"):
        evaluate("lift", dying_policy, n_rollouts=4, workers=2, max_steps=3, progress=False)


@pytest.mark.sim
@needs_sim
def test_a_rollout_worker_killed_mid_eval_ends_the_eval_cli_with_one_line(tmp_path: Path):
    """``python -m hpga_fast.eval`` whose worker is SIGKILLed: exit code 1 and one error line
    naming the worker and the signal, no traceback (train's evaluation, data.generate,
    data.convert and the experiment CLI share the handling: hpga_fast.cli.run_cli)."""
    from _cli_testing import REPO, child_env, descendants, tiny_argv

    from hpga_fast import train as tr

    run = tmp_path / "run"
    assert tr.main(tiny_argv(run)) == 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "hpga_fast.eval", f"--checkpoint={run}", "--rollouts=4",
         "--workers=2"],
        stderr=subprocess.PIPE, text=True, env=child_env(), cwd=REPO,
    )  # fmt: skip
    try:
        t_end, workers = time.monotonic() + 90, []
        while len(workers) < 2 and time.monotonic() < t_end and proc.poll() is None:
            time.sleep(0.1)
            workers = [p for p in descendants(proc.pid) if b"spawn_main" in _cmdline(p)]
        assert len(workers) == 2, f"rollout workers not found; exit code {proc.poll()}"
        os.kill(workers[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    errors = [ln for ln in err.splitlines() if " ERROR " in ln]
    assert len(errors) == 1, err[-3000:]
    assert (
        f"ERROR hpga_fast.eval: a rollout worker process died while working (pid "
        f"{workers[0]} killed by SIGKILL: out of memory, or killed from outside)"
    ) in errors[0]
