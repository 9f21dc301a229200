"""Synthetic recordings for tests, benchmarks and examples (no game needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .recording.recorder import Recorder


def road_frame(i: int, height: int = 288, width: int = 384) -> np.ndarray:
    """A deterministic top-down road render for sample ``i``, RGB uint8 H x W x 3.

    Flat grass, a grey four-lane road that scrolls and slowly bends, dashed white lane lines,
    a red car, a speed read-out; anti-aliased edges, like the game's screen. It compresses like
    the real screen, which is what the encoding benchmark needs.

    Examples:
        >>> road_frame(0).shape
        (288, 384, 3)
    """
    img = np.empty((height, width, 3), np.uint8)
    img[:] = (76, 140, 60)
    lanes, lane_w = 4, width // 8
    ys = np.arange(-40, height + 40, 8)
    shift = (i * 7) % 40  # the road scrolls down as the car drives
    bend = 60.0 * np.sin(i / 50.0)  # and bends slowly left and right
    xc = width / 2 + bend * ((ys + shift) / height - 0.5) ** 2 * 4
    left = np.stack([xc - lanes * lane_w / 2, ys], 1).astype(np.int32)
    right = np.stack([xc + lanes * lane_w / 2, ys], 1).astype(np.int32)
    cv2.fillPoly(img, [np.concatenate([left, right[::-1]])], (100, 100, 100), cv2.LINE_AA)
    for k in range(lanes + 1):
        pts = np.stack([xc - lanes * lane_w / 2 + k * lane_w, ys + shift], 1).astype(np.int32)
        if k in (0, lanes):
            cv2.polylines(img, [pts], False, (240, 240, 240), 2, cv2.LINE_AA)
        else:
            for j in range(0, len(pts) - 2, 5):
                cv2.polylines(img, [pts[j : j + 3]], False, (240, 240, 240), 2, cv2.LINE_AA)
    cx = int(width / 2 + lane_w * (0.5 + 0.3 * np.sin(i / 17.0)))
    cv2.rectangle(img, (cx - 8, height - 90), (cx + 8, height - 60), (200, 40, 40), -1)
    cv2.putText(img, f"{40 + i % 20} km/h", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                (255, 255, 255), 2, cv2.LINE_AA)  # fmt: skip
    return img


def noise_frame(i: int, height: int = 48, width: int = 64) -> np.ndarray:
    """Deterministic random pixels for sample ``i``: any byte lost or moved shows."""
    return np.random.default_rng(i).integers(0, 256, (height, width, 3), dtype=np.uint8)


def synthetic_sample(i: int) -> dict[str, Any]:
    """Keys, label and truth of sample ``i`` of :func:`write_synthetic`, varied and deterministic."""
    truth: dict[str, Any] = {
        "lane_index": i % 4,
        "on_road": i % 7 != 0,
        "heading_error": 0.01 * (i % 11) - 0.05,
        "lateral_offset": 0.25 * (i % 5),
        "speed": 50.0 + (i % 13) / 4,
        "off_road_event": i % 7 == 1,
        "crash_event": i % 29 == 3,
        "wrong_way": False,
    }
    return {
        "steer": i % 3,
        "pedal": (i // 3) % 3,
        "label": None if i % 4 == 0 else (1 if i % 3 else -1),
        "truth": truth,
    }


def write_synthetic(
    path: str | Path,
    n: int,
    *,
    episode_len: int = 20,
    frame=noise_frame,
    kind: str = "reward-labels",
    **recorder_kwargs: Any,
) -> Path:
    """Record ``n`` synthetic samples (``frame(i)``, :func:`synthetic_sample`) to ``path``.

    Examples:
        >>> import tempfile
        >>> p = write_synthetic(tempfile.mkdtemp() + "/s.mcap", 30)
    """
    with Recorder(path, kind=kind, **recorder_kwargs) as rec:
        for i in range(n):
            if i % episode_len == 0:
                rec.begin_episode(track=f"track{i // episode_len % 2}")
            s = synthetic_sample(i)
            if kind == "demos":
                s["label"] = None
            rec.add(frame(i), **s)
    return Path(path)
