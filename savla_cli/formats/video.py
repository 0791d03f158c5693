"""MP4 video in and out, through PyAV (FFmpeg's libraries, shipped in its wheel).

`write_video` makes files that play everywhere (browsers, QuickTime, phones): H.264 in yuv420p,
even width and height, the index at the front of the file. `read_video` decodes any codec FFmpeg
reads (LeRobot datasets use AV1 or H.264) into RGB frames with their timestamps. Frames are
upright uint8 (H, W, 3) RGB on both sides; this module never flips or rotates them.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

CODEC = "libx264"  # FFmpeg's H.264 encoder
PIX_FMT = "yuv420p"  # the chroma layout every H.264 decoder plays (4:4:4 and RGB do not play in browsers)
CRF = 20  # x264's constant quality (0 lossless, 23 its default): small files, no visible blocking at 128 px


def _even(frames: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) padded to even H and W by repeating the last row / column (yuv420p halves both)."""
    T, H, W, _ = frames.shape
    return np.pad(frames, ((0, 0), (0, H % 2), (0, W % 2), (0, 0)), mode="edge")


def write_video(path: Path | str, frames, fps: float) -> Path:
    """Write upright uint8 RGB `frames` ((T, H, W, 3) or a list of (H, W, 3)) to an H.264 yuv420p
    MP4 at `fps` frames per second (odd sizes padded by one row / column), through a temporary name
    renamed into place: nothing half-written is ever at `path`."""
    import av

    frames = _even(_check(frames))
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"}) as out:
            stream = out.add_stream(CODEC, rate=Fraction(fps).limit_denominator(1001), options={"crf": str(CRF)})
            stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], PIX_FMT
            for f in frames:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
            out.mux(stream.encode())  # flush the encoder's delayed frames
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _check(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not frames.shape[0]:
        raise ValueError(f"frames must be uint8 (T, H, W, 3) with T >= 1, got {frames.shape} {frames.dtype}")
    return frames


def read_video(
    path: Path | str,
    start_s: float | None = None,
    end_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(frames (T, H, W, 3) uint8 RGB, timestamps (T,) seconds) of the first video stream, keeping
    the frames whose timestamp t has start_s <= t < end_s (None: no bound). With `start_s` the
    decoder seeks to the key frame before it, so a clip of a long file decodes only its own part."""
    import av

    frames, times = [], []
    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        stream.thread_type = "AUTO"
        if start_s:
            f.seek(int(start_s / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in f.decode(stream):
            t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time or 0.0)
            if start_s is not None and t < start_s:
                continue
            if end_s is not None and t >= end_s:
                break
            frames.append(frame.to_ndarray(format="rgb24"))
            times.append(t)
    if not frames:
        return np.zeros((0, 0, 0, 3), np.uint8), np.zeros(0)
    return np.stack(frames), np.asarray(times)
