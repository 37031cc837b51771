"""No OpenGL unless frames are rendered, and pool workers that cannot start, or die while
working, end their caller.

The worker tests put a broken ``robosuite`` package first on ``sys.path`` (spawned workers get
the parent's ``sys.path``), as a GPU host without ``libEGL`` broke every rollout worker at
``import robosuite`` on 2026-12-21; the pool then respawned them forever.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import signal
import sys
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


def test_worker_pool_maps_and_a_worker_that_dies_ends_the_map():
    from hpga_fast.envs.pool import WorkerDiedError, WorkerPool

    with deadline(120):
        with WorkerPool(2, int, (), "test") as pool:  # int(): a do-nothing initializer
            assert sorted(pool.imap_unordered(_square_or_die, [3, 1, 2])) == [1, 4, 9]
            assert list(pool.imap_unordered(_square_or_die, [])) == []
        with pytest.raises(WorkerDiedError, match="a test worker process died while working"):
            with WorkerPool(2, int, (), "test") as pool:
                pids = set(pool.imap_unordered(_pid, range(6)))
                list(pool.imap_unordered(_square_or_die, [1, "die", 2, 3]))
    assert pids and all(not Path(f"/proc/{p}").exists() for p in pids)  # ended and reaped


@pytest.mark.sim
@needs_sim
def test_a_rollout_worker_that_dies_mid_episode_ends_evaluate():
    from hpga_fast.envs.pool import WorkerDiedError
    from hpga_fast.envs.rollout import evaluate

    with deadline(120), pytest.raises(WorkerDiedError, match="a rollout worker process died"):
        evaluate("lift", dying_policy, n_rollouts=4, workers=2, max_steps=3, progress=False)
