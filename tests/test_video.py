"""Episode videos that play everywhere: H.264, yuv420p, even sizes, index first, written through a
temporary name; read back with PyAV."""

from __future__ import annotations

import numpy as np
import pytest

from savla_cli.formats.video import read_video, write_video


def _frames(T=7, H=15, W=21):
    """A moving gradient: smooth, so a lossy codec keeps it within a few grey levels."""
    v, u = np.mgrid[0:H, 0:W]
    return np.stack(
        [np.stack([(u * 10 + 3 * t) % 256, (v * 12) % 256, np.full_like(u, 40 + 20 * t)], -1) for t in range(T)]
    ).astype(np.uint8)


def test_write_video_is_h264_yuv420p_even_sized_and_reads_back(tmp_path):
    import av

    frames = _frames()
    path = write_video(tmp_path / "videos" / "ep.mp4", list(frames), fps=20)
    assert sorted(p.name for p in path.parent.iterdir()) == ["ep.mp4"]  # no temporary file left
    with av.open(str(path)) as f:
        s = f.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert (s.width, s.height) == (22, 16)  # odd sizes padded to even (yuv420p halves both)
        assert float(s.average_rate) == 20.0
        decoded = [fr.to_ndarray(format="rgb24") for fr in f.decode(s)]
    assert len(decoded) == len(frames)
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # the index first: plays while it downloads
    got, times = read_video(path)
    assert got.shape == (7, 16, 22, 3) and np.allclose(times, np.arange(7) / 20)
    assert np.abs(got[:, :15, :21].astype(int) - frames).mean() < 6  # lossy, but the same picture
    clip, t = read_video(path, 0.1 - 0.025, 0.25 - 0.025)  # frames 2, 3, 4 (timestamps to half a frame)
    assert np.allclose(t, [0.1, 0.15, 0.2]) and np.array_equal(clip, got[2:5])


def test_write_video_rejects_bad_frames_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "a.mp4", np.zeros((3, 8, 8, 3), np.float32), fps=20)
    with pytest.raises(ValueError, match="T >= 1"):
        write_video(tmp_path / "a.mp4", np.zeros((0, 8, 8, 3), np.uint8), fps=20)
    with pytest.raises(ValueError, match="fps"):
        write_video(tmp_path / "a.mp4", np.zeros((2, 8, 8, 3), np.uint8), fps=0)
    assert list(tmp_path.iterdir()) == []


def test_read_video_decodes_lerobots_default_av1(tmp_path):
    """LeRobot encodes datasets in AV1 (libsvtav1, yuv420p, a key frame every 2 frames, crf 30;
    docs/facts.md, "LeRobot datasets"): lossy, so frames come back within a few grey levels."""
    import av
    from fractions import Fraction

    v, u = np.mgrid[0:64, 0:64]
    frames = np.stack(
        [np.stack([(u * 3 + 5 * t) % 256, (v * 3) % 256, np.full_like(u, 60 + 10 * t)], -1) for t in range(6)]
    ).astype(np.uint8)
    path = tmp_path / "file-000.mp4"
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream(
            "libsvtav1", rate=Fraction(20), options={"crf": "30", "g": "2", "preset": "12", "svtav1-params": "lp=1"}
        )
        s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
        for f in frames:
            c.mux(s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        c.mux(s.encode())
    got, times = read_video(path)
    assert got.shape == frames.shape and np.allclose(times, np.arange(6) / 20)
    assert np.abs(got.astype(int) - frames).mean() < 8
    clip, t = read_video(path, 0.15 - 0.025, 0.25 - 0.025)  # seeks to a key frame, keeps frames 3 and 4
    assert np.allclose(t, [0.15, 0.2]) and np.array_equal(clip, got[3:5])
