"""MP4 writing with OpenCV (TorchRL's video writers need torchvision/torchcodec)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Mp4Writer"]


class Mp4Writer:
    """Write RGB frames to an MP4 file, atomically (a temp file renamed on close).

    Examples:
        >>> import numpy as np, tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "clip.mp4")
        >>> with Mp4Writer(path, fps=10) as video:
        ...     video.write(np.zeros((288, 384, 3), np.uint8))
        >>> os.path.getsize(path) > 0
        True
    """

    def __init__(self, path: str | os.PathLike, fps: float = 10.0) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.stem + ".part.mp4")
        self.fps = float(fps)
        self._writer: cv2.VideoWriter | None = None

    def write(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(
                str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h)
            )
            if not self._writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write MP4 to {self.tmp}")
        self._writer.write(np.ascontiguousarray(frame[..., ::-1]))  # OpenCV wants BGR

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            os.replace(self.tmp, self.path)

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
