"""Rollout videos in TensorBoard: each filmed MP4 of an evaluation as an animated GIF image.

TensorBoard's own ``add_video`` needs moviepy; an image summary holding a GIF is what it writes
too, and TensorBoard's image dashboard plays it. Frames are halved in rate (10 fps) and kept at
their size; the MP4 beside the run stays the full record.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

log = logging.getLogger("hpga_fast.train")

__all__ = ["gif_bytes", "log_videos"]


def gif_bytes(frames, fps: float) -> bytes:
    """An animated GIF of ``frames (T, H, W, 3) uint8`` playing at ``fps``, looping."""
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:],
                 duration=int(round(1000 / fps)), loop=0)
    return buf.getvalue()


def log_videos(writer, res: dict, video_dir: Path, step: int) -> None:
    """Add ``eval/video/seed<S>_<outcome>`` for every filmed outcome of ``res`` to ``writer``
    (a ``torch.utils.tensorboard.SummaryWriter``)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    from hpga_fast.envs.video import read_video

    for o in res.get("outcomes", []):
        name = o.get("video")
        if not name:
            continue
        frames, (w, h) = read_video(Path(video_dir) / name)
        if not len(frames):
            continue
        img = Summary.Image(height=h, width=w, colorspace=3,
                            encoded_image_string=gif_bytes(frames[::2], 10.0))
        tag = f"eval/video/{Path(name).stem}"
        writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=img)]),
                                              step)
    writer.flush()
