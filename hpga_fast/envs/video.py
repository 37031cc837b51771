"""Rollout videos: offscreen frames of an episode, annotated, streamed into an MP4.

A :class:`VideoSpec` travels to the rollout workers; the first ``spec.n`` episodes of an
evaluation each get a :class:`Recorder`, which renders robosuite's ``agentview`` camera after
the reset and after every step, draws the step, the success flag and the policy's chunk
boundaries on the frame, and pipes it to the ffmpeg binary that the ``imageio-ffmpeg`` wheel
carries (no system ffmpeg). Nothing is buffered: a 300-step episode is encoded as it runs.
The file is written under a temporary name and renamed ``seed<SEED>_<success|failure>.mp4``
when the episode ends.

Overlay: the top band reads ``step t`` and ``chunk k`` (policy queries so far) on the left,
the seed on the right; from the first successful step it is green and reads ``success``. The
bar along the bottom is the episode's time axis (``max_steps`` wide): grey up to the current
step, a yellow tick at every step where a new action chunk began; the frame that starts a chunk
has a yellow border.

Rendering needs OpenGL: :func:`check_render` starts a throw-away process that opens a GL
context with the chosen backend (``envs.gl``) and turns a failure into one line naming what to
install, before any episode runs.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hpga_fast.cli import UserError

__all__ = ["VideoSpec", "Recorder", "check_render", "read_video", "INSTALL_HINT"]

# What a host lacks when the backend's probe fails (Debian package names).
INSTALL_HINT = {
    "osmesa": "install Debian's libosmesa6 (apt-get install libosmesa6) and PyOpenGL "
    "(pip install -e '.[sim]')",
    "egl": "install an EGL loader: Debian's libegl1 libglvnd0 libopengl0 (apt-get install, or "
    "unpack their .debs and put their lib folder on LD_LIBRARY_PATH, see docs/videos.md); "
    "or render on the CPU with MUJOCO_GL=osmesa",
}

_PROBE = (
    "import mujoco\n"
    "ctx = mujoco.GLContext(32, 32)\n"
    "ctx.make_current()\n"
    "ctx.free()\n"
)


@dataclass(frozen=True)
class VideoSpec:
    """Which episodes are filmed and how (picklable: sent to the rollout workers).

    Attributes
    ----------
    n : the first ``n`` episodes of the evaluation (by seed) are filmed.
    out_dir : folder of the MP4 files (created when needed).
    camera : robosuite camera name.
    size : frame width = height in pixels (a multiple of 16: the encoder's block size).
    fps : playback rate (the controller runs at 20 Hz: real time).
    """

    n: int
    out_dir: str
    camera: str = "agentview"
    size: int = 256
    fps: int = 20

    def __post_init__(self):
        if int(self.n) < 0:
            raise ValueError(f"video n must be >= 0, got {self.n!r}")
        if int(self.size) <= 0 or int(self.size) % 16:
            raise ValueError(f"video size must be a positive multiple of 16, got {self.size!r}")


def check_render(backend: str) -> None:
    """Refuse (one line, :class:`UserError`) when frames cannot be rendered or encoded here."""
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as e:
        raise UserError(
            f"videos need the imageio-ffmpeg wheel (pip install -e '.[sim]'): {e}") from None
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                             text=True, timeout=120)
    except subprocess.TimeoutExpired:
        raise UserError(f"videos: opening a MUJOCO_GL={backend} context hung for 120 s; "
                        f"{INSTALL_HINT[backend]}") from None
    if res.returncode != 0:
        lines = [x.strip() for x in res.stderr.splitlines() if x.strip()]
        why = lines[-1] if lines else f"exit code {res.returncode}"
        raise UserError(f"videos: rendering with MUJOCO_GL={backend} failed ({why}); "
                        f"{INSTALL_HINT[backend]}")


class Recorder:
    """One episode's video: ``add(env, ...)`` after the reset and each step, then ``close``."""

    def __init__(self, spec: VideoSpec, seed: int, max_steps: int) -> None:
        import imageio_ffmpeg

        self.spec, self.seed, self.max_steps = spec, int(seed), int(max_steps)
        self.dir = Path(spec.out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        # ffmpeg picks the container from the suffix, hence .mp4 last
        self.tmp = self.dir / f".seed{self.seed}.part.mp4"
        self.frames = 0
        self._writer = imageio_ffmpeg.write_frames(
            str(self.tmp), (spec.size, spec.size), fps=spec.fps, codec="libx264",
            pix_fmt_out="yuv420p", macro_block_size=16, ffmpeg_log_level="error",
        )
        self._writer.send(None)  # start ffmpeg

    def add(self, env, step: int, boundaries: list[int], success: bool) -> None:
        """Render ``env`` now and append the annotated frame.

        ``step``: env steps taken; ``boundaries``: the steps at which a chunk began (the last
        one equal to ``step - 1`` marks this frame as a chunk's first); ``success``: so far.
        """
        s = self.spec.size
        rgb = env.sim.render(width=s, height=s, camera_name=self.spec.camera)
        frame = np.ascontiguousarray(rgb[::-1])  # OpenGL rows run bottom-up
        _annotate(frame, self.seed, step, self.max_steps, boundaries, success)
        self._writer.send(frame)
        self.frames += 1

    def close(self, success: bool) -> str:
        """Finish the file; returns its final name (within ``spec.out_dir``)."""
        self._writer.close()
        name = f"seed{self.seed}_{'success' if success else 'failure'}.mp4"
        os.replace(self.tmp, self.dir / name)
        return name

    def abort(self) -> None:
        """Drop a partial file (the episode did not finish)."""
        try:
            self._writer.close()
        finally:
            self.tmp.unlink(missing_ok=True)


_YELLOW, _GREEN, _GREY = (255, 210, 0), (40, 200, 60), (150, 150, 150)


def _annotate(frame: np.ndarray, seed: int, step: int, max_steps: int, boundaries: list[int],
              success: bool) -> None:
    """Draw the overlay (module docstring) into ``frame (S, S, 3) uint8`` in place."""
    import cv2

    s = frame.shape[0]
    band = max(14, s // 12)
    frame[:band] = (frame[:band] * 0.35).astype(np.uint8) + (np.array(_GREEN) * 0.5 * success
                                                              ).astype(np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, s / 640  # ~11 px high text in a 256 px frame
    cv2.putText(frame, f"step {step}  chunk {len(boundaries)}", (4, band - 6), font, scale,
                (255, 255, 255), 1, cv2.LINE_AA)
    right = "success" if success else f"seed {seed}"
    (w, _), _ = cv2.getTextSize(right, font, scale, 1)
    cv2.putText(frame, right, (s - w - 4, band - 6), font, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    bar = max(4, s // 40)
    y0 = s - bar
    frame[y0:] = 0
    x = int(round(s * min(step, max_steps) / max_steps))
    frame[y0:, :x] = _GREY
    for b in boundaries:
        bx = min(s - 1, int(round(s * b / max_steps)))
        frame[y0 - 2 :, bx] = _YELLOW
    if boundaries and boundaries[-1] == step - 1:  # this frame shows a chunk's first action
        frame[band : band + 2] = _YELLOW
        frame[y0 - 2 : y0] = _YELLOW
        frame[band:y0, :2] = _YELLOW
        frame[band:y0, -2:] = _YELLOW


def read_video(path: str | Path) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode an MP4 back: frames ``(T, H, W, 3) uint8`` and ``(width, height)``."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = gen.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(f, dtype=np.uint8).reshape(h, w, 3) for f in gen]
    return np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8), (w, h)
