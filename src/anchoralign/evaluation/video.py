"""Rollout videos: mp4 files (PyAV, H.264) and animated GIFs in TensorBoard's image tab.

TensorBoard's own add_video needs moviepy, which we do not ship; a GIF-encoded image summary is
what add_video writes anyway, so we build that proto directly.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .writer import summary_writer

log = logging.getLogger(__name__)


def write_mp4(frames: np.ndarray, path: str | Path, fps: int = 20) -> Path:
    """frames: [T, H, W, 3] uint8. Pads odd sizes to even (yuv420p needs it)."""
    import av

    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"frames must be [T, H, W, 3] uint8 with T >= 1, got {frames.shape}")
    t, h, w, _ = frames.shape
    ph, pw = h + h % 2, w + w % 2
    if (ph, pw) != (h, w):
        frames = np.pad(frames, ((0, 0), (0, ph - h), (0, pw - w), (0, 0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "23", "preset": "veryfast"}
        for f in frames:
            for pkt in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(pkt)
        for pkt in stream.encode():
            container.mux(pkt)
    return path


def gif_bytes(frames: np.ndarray, fps: int = 20, max_frames: int = 200) -> bytes:
    from PIL import Image

    step = max(1, int(np.ceil(len(frames) / max_frames)))
    ims = [Image.fromarray(f) for f in frames[::step]]
    buf = io.BytesIO()
    ims[0].save(buf, format="GIF", save_all=True, append_images=ims[1:], duration=int(1000 * step / fps), loop=0)
    return buf.getvalue()


def add_video(writer: Any, tag: str, frames: np.ndarray, step: int = 0, fps: int = 20) -> None:
    """An animated GIF image summary (what SummaryWriter.add_video writes)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    t, h, w, c = frames.shape
    img = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif_bytes(frames, fps))
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=img)]), step)


def write_videos(outputs: Sequence[Any], out_dir: str | Path, logger: Any = None, tag: str = "eval",
                 step: int = 0, fps: int = 20) -> list[Path]:
    """One mp4 per recorded episode: <suite>_<axis>_L<level>_ep<k>_<success|fail>.mp4."""
    w = summary_writer(logger)
    paths = []
    for o in outputs:
        if o.frames is None:
            continue
        r = o.record
        stem = f"{r.suite}_{r.axis}_L{r.level}_ep{r.episode}_{'success' if r.success else 'fail'}"
        try:
            paths.append(write_mp4(o.frames, Path(out_dir) / f"{stem}.mp4", fps))
            if w is not None and hasattr(w, "_get_file_writer"):
                add_video(w, f"{tag}/{r.suite}/{r.axis}/L{r.level}/ep{r.episode}", o.frames, step, fps)
        except Exception as e:  # a video is a nicety; never lose the results for it
            log.warning("could not write video %s: %s", stem, e)
    return paths
