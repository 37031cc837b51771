"""Rollout videos (issue 39): ``eval --video=N`` films N rollouts into playable MP4s on the CPU
(OSMesa), and a host that cannot render is told what to install before any rollout."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest
from _cli_testing import one_error, tiny_argv

from hpga_fast import eval as ev
from hpga_fast import train as tr

needs_sim = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                               reason="robosuite not installed")
pytestmark = [pytest.mark.sim, needs_sim]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("trained") / "run"
    assert tr.main(tiny_argv(run, "--eval.after_training=false")) == 0
    return run


def test_eval_video_writes_playable_mp4s_named_by_seed_and_outcome(trained, tmp_path, monkeypatch):
    from hpga_fast.envs.video import read_video

    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # the CPU renderer, also on a GPU host
    out = tmp_path / "res" / "eval.json"
    argv = [f"--checkpoint={trained}", "--rollouts=3", "--workers=1", "--max_steps=5",
            "--video=2", f"--out={out}"]
    assert ev.main(argv) == 0
    res = json.loads(out.read_text())
    vdir = out.parent / res["video_dir"]
    assert vdir == out.parent / "eval_videos"
    filmed = [o for o in res["outcomes"] if "video" in o]
    assert [o["seed"] for o in filmed] == [o["seed"] for o in res["outcomes"][:2]]
    assert sorted(p.name for p in vdir.iterdir()) == sorted(o["video"] for o in filmed)
    frames = {}
    for o in filmed:
        assert o["video"] == f"seed{o['seed']}_{'success' if o['success'] else 'failure'}.mp4"
        f, size = read_video(vdir / o["video"])
        assert size == (256, 256) and f.shape == (o["length"] + 1, 256, 256, 3)
        frames[o["seed"]] = f
    a, b = frames.values()
    # a rendered scene, not a blank frame, and each episode its own (different seeds)
    assert a[0, 40:-20].std() > 10 and np.abs(a[0].astype(int) - b[0]).mean() > 1
    # the overlay: a dark top band; the yellow border on the frame starting the first chunk
    assert a[0, :10].mean() < a[0, 40:-20].mean()
    r, g, bl = (a[1, 30:-30, 0:2].reshape(-1, 3).mean(0))
    assert r > 180 and g > 150 and bl < 100, (r, g, bl)
    # the picks a report keeps: failures only here (the tiny policy lifts nothing)
    picked = ev.pick_videos(out)
    assert picked["success"] is None and picked["failure"] == vdir / filmed[0]["video"]
    assert ev.main(argv) == 2  # the videos are not overwritten unasked


def test_eval_video_without_gl_is_one_line_naming_the_package(trained, tmp_path, monkeypatch,
                                                               caplog):
    shadow = tmp_path / "shadow" / "OpenGL"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('Unable to load OpenGL library')\n")
    monkeypatch.setenv("PYTHONPATH", f"{shadow.parent}:{os.environ.get('PYTHONPATH', '')}")
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    out = tmp_path / "eval.json"
    assert ev.main([f"--checkpoint={trained}", "--video=1", f"--out={out}"]) == 2
    one_error(caplog, "rendering with MUJOCO_GL=osmesa failed",
              "Unable to load OpenGL library", "libosmesa6")
    assert not out.exists() and not (tmp_path / "eval_videos").exists()


@pytest.mark.parametrize("argv, needle", [
    (["--video=1"], "--video needs --out=FILE.json"),
    (["--video=-1", "--out=x.json"], "invalid value -1 for --video"),
])
def test_eval_video_flags_are_checked_first(trained, argv, needle, caplog):
    assert ev.main([f"--checkpoint={trained}", *argv]) == 2
    one_error(caplog, needle)


def test_train_eval_video_films_its_periodic_evaluations(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")  # the [log] extra
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    run = tmp_path / "run"
    argv = tiny_argv(run, "--train.epochs=2", "--train.eval_every=1", "--eval.rollouts=1",
                     "--eval.workers=1", "--eval.max_steps=3", "--eval.video=1",
                     "--train.tensorboard=true")
    assert tr.main(argv) == 0
    (video,) = sorted((run / "eval_epoch1_videos").iterdir())
    assert video.name.startswith("seed10000000_") and video.suffix == ".mp4"
    acc = EventAccumulator(str(run / "tb"), size_guidance={"images": 0}).Reload()
    (event,) = acc.Images(f"eval/video/{video.stem}")
    assert event.step == 1 and event.width == 256
    assert event.encoded_image_string[:6] == b"GIF89a"
