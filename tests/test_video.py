"""Mp4Writer: H.264 MP4 that browsers play, checked with PyAV's own probe (FFmpeg's demuxer)."""

import struct

import av
import numpy as np
import pytest

from steer_torchrl.data.video import Mp4Writer

# H.264 profiles every major browser decodes in an MP4 (no 4:2:2 / 4:4:4 / 10-bit "High 10").
BROWSER_PROFILES = {"Baseline", "Constrained Baseline", "Main", "High"}


def _frames(n: int, h: int = 288, w: int = 384) -> list[np.ndarray]:
    """Frames with a red square moving over grey: colour and motion to get right."""
    out = []
    for i in range(n):
        f = np.full((h, w, 3), 90, np.uint8)
        x = 10 + 6 * i
        f[40:100, x : x + 60] = (230, 20, 20)
        out.append(f)
    return out


def _top_level_boxes(path) -> list[str]:
    data = path.read_bytes()
    boxes, at = [], 0
    while at + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[at : at + 8])
        if size == 1:
            size = struct.unpack(">Q", data[at + 8 : at + 16])[0]
        boxes.append(kind.decode("latin-1"))
        if size < 8:
            break
        at += size
    return boxes


def test_mp4_is_h264_yuv420p_that_browsers_play(tmp_path):
    path = tmp_path / "out" / "agent.mp4"
    frames = _frames(25)
    with Mp4Writer(path, fps=10) as video:
        for f in frames:
            video.write(f)
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["agent.mp4"]  # no temp file left
    with av.open(str(path)) as container:
        assert "mp4" in container.format.name
        stream = container.streams.video[0]
        ctx = stream.codec_context
        assert ctx.name == "h264"  # not mp4v (MPEG-4 part 2), which no browser plays
        assert ctx.pix_fmt == "yuv420p"
        assert ctx.profile in BROWSER_PROFILES, ctx.profile
        assert (ctx.width, ctx.height) == (384, 288)
        assert stream.average_rate == 10
        decoded = [fr.to_ndarray(format="rgb24") for fr in container.decode(stream)]
    assert len(decoded) == 25
    # RGB in, RGB out (no BGR swap), within lossy coding error; the square moved.
    for want, got in zip(frames, decoded):
        assert np.abs(got.astype(int) - want.astype(int)).mean() < 3
    assert got[70, 10 + 6 * 24 + 30, 0] > 180 and got[70, 10 + 6 * 24 + 30, 2] < 70
    # The index (moov) comes before the media (mdat): playback starts while it downloads.
    boxes = _top_level_boxes(path)
    assert boxes.index("moov") < boxes.index("mdat"), boxes


def test_odd_frame_sizes_are_padded_to_even(tmp_path):
    path = tmp_path / "odd.mp4"
    with Mp4Writer(path, fps=5) as video:
        for f in _frames(3, h=75, w=101):
            video.write(f)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.width, stream.codec_context.height) == (102, 76)
        assert stream.codec_context.name == "h264"
        assert sum(1 for _ in container.decode(stream)) == 3


def test_bad_frames_are_refused_and_nothing_written_without_frames(tmp_path):
    path = tmp_path / "none.mp4"
    with Mp4Writer(path) as video:
        with pytest.raises(ValueError, match="uint8"):
            video.write(np.zeros((8, 8, 3), np.float32))
    assert not path.exists()  # no frame, no file


def test_opencv_reads_the_frames_too(tmp_path):
    # The tests and tools that count frames with OpenCV keep working.
    import cv2

    path = tmp_path / "cv.mp4"
    with Mp4Writer(path) as video:
        for f in _frames(12):
            video.write(f)
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    ok, first = capture.read()
    assert ok and first.shape == (288, 384, 3)
