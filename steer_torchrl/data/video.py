"""MP4 writing that browsers play: H.264 (yuv420p) with PyAV, which ships FFmpeg's codecs.

OpenCV's ``mp4v`` (MPEG-4 part 2) plays in desktop players but in no browser, so a report's
video would not show in a viewer of the run directory. TorchRL's own video writers need
torchvision or torchcodec; PyAV is one wheel with libx264 inside.
"""

from __future__ import annotations

import contextlib
import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from steer_torchrl.atomic import atomic_path

__all__ = ["Mp4Writer", "h264_encoder"]

# libx264 first (in PyAV's wheels); another H.264 encoder where a PyAV build lacks it.
_H264_ENCODERS = ("libx264", "libopenh264", "h264")


def h264_encoder() -> str:
    """The name of the H.264 encoder this PyAV build has, e.g. ``libx264``.

    Examples:
        >>> av.codec.Codec(h264_encoder(), "w").name in ("libx264", "libopenh264", "h264")
        True
    """
    for name in _H264_ENCODERS:
        try:
            av.codec.Codec(name, "w")
        except ValueError:  # PyAV's UnknownCodecError
            continue
        return name
    raise RuntimeError(f"this PyAV build ({av.__version__}) has no H.264 encoder")


class Mp4Writer:
    """Write RGB frames to an H.264 MP4 file, atomically (a temp file renamed on close).

    The video is H.264 in yuv420p with its index at the front (``+faststart``): what browsers
    play, and start playing before the whole file has arrived. Odd frame sizes are padded by
    one edge pixel, since yuv420p needs even ones.

    Args:
        path: the MP4 to write (its folder is made if missing).
        fps: frames per second (the game's decisions: 10).
        crf: x264's constant rate factor (lower: better and larger; 23 is its default).

    Examples:
        >>> import numpy as np, tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "clip.mp4")
        >>> with Mp4Writer(path, fps=10) as video:
        ...     video.write(np.zeros((288, 384, 3), np.uint8))
        >>> with av.open(path) as f:
        ...     f.streams.video[0].codec_context.name, f.streams.video[0].frames
        ('h264', 1)
    """

    def __init__(self, path: str | os.PathLike, fps: float = 10.0, crf: int = 23) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self.crf = int(crf)
        self._container = None
        self._stream = None
        self._finish: contextlib.ExitStack | None = None  # closes the file, moves it into place
        self._pad: tuple[int, int] = (0, 0)

    def write(self, frame: np.ndarray) -> None:
        """Append one ``uint8`` RGB frame of shape (H, W, 3); every frame has the first's size."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(
                f"expected a uint8 (H, W, 3) RGB frame, got {frame.dtype} {frame.shape}"
            )
        if self._stream is None:
            self._open(*frame.shape[:2])
        if any(self._pad):
            frame = np.pad(frame, ((0, self._pad[0]), (0, self._pad[1]), (0, 0)), mode="edge")
        image = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in self._stream.encode(image):
            self._container.mux(packet)

    def _open(self, height: int, width: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._pad = (height % 2, width % 2)
        with contextlib.ExitStack() as stack:  # on an error: the file closed and removed
            tmp = stack.enter_context(atomic_path(self.path))
            container = av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"})
            stack.callback(container.close)
            encoder = h264_encoder()
            stream = container.add_stream(encoder, rate=Fraction(self.fps).limit_denominator(1001))
            stream.height, stream.width = height + self._pad[0], width + self._pad[1]
            stream.pix_fmt = "yuv420p"
            if encoder == "libx264":
                stream.options = {"crf": str(self.crf)}
            self._finish = stack.pop_all()  # for close()
        self._container, self._stream = container, stream

    def close(self) -> None:
        """Flush the encoder, finish the file and move it into place."""
        if self._container is not None:
            with self._finish:  # closes the container, then renames the file (removes it on error)
                try:
                    for packet in self._stream.encode(None):
                        self._container.mux(packet)
                finally:
                    self._container = self._stream = self._finish = None

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
