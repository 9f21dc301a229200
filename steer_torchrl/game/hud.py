"""The head-up display drawn on every frame, and reading it back from pixels.

The game draws two things a player sees on any driving game's screen:

* a **speedometer**: the speed in km/h as three seven-segment digits, white on black, in a
  fixed box in the top-left corner;
* a **WRONG WAY banner**: a red box with white text at the top centre, shown while the car
  heads against the track direction by more than 90 degrees.

The agent's side reads both back *from pixels only* (:func:`read_speed`, :func:`read_wrong_way`),
the way the paper's cruise control and restart detection used "simple image processing". The
layout scales with the screen width so any native size works.

Examples:
    >>> import numpy as np
    >>> from steer_torchrl.game.hud import HudLayout, draw_speed, read_speed
    >>> layout = HudLayout.for_screen(288, 384)
    >>> frame = np.zeros((288, 384, 3), np.uint8)
    >>> draw_speed(frame, 57, layout)
    >>> int(read_speed(frame, layout))
    57
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

# Segment order: a (top), b (top right), c (bottom right), d (bottom), e (bottom left),
# f (top left), g (middle).
_DIGIT_SEGMENTS = {
    0: "abcdef",
    1: "bc",
    2: "abdeg",
    3: "abcdg",
    4: "bcfg",
    5: "acdfg",
    6: "acdefg",
    7: "abc",
    8: "abcdefg",
    9: "abcdfg",
}
_SEGMENTS = "abcdefg"
UNREADABLE = -1  # read_speed's value when the digits do not form a number

BANNER_RGB = (220, 20, 20)
_DIGIT_RGB = (255, 255, 255)


@dataclass(frozen=True)
class HudLayout:
    """Pixel geometry of the HUD for one screen size (all boxes are x0, y0, x1, y1, exclusive)."""

    height: int
    width: int
    digit_w: int
    digit_h: int
    thick: int
    gap: int
    speed_box: tuple[int, int, int, int]
    banner_box: tuple[int, int, int, int]

    @staticmethod
    @lru_cache(maxsize=16)
    def for_screen(height: int, width: int) -> HudLayout:
        """The layout for a ``height`` x ``width`` screen (designed at 384 px wide)."""
        k = width / 384
        digit_w, digit_h = max(6, round(12 * k)), max(10, round(20 * k))
        thick, gap = max(2, round(3 * k)), max(2, round(3 * k))
        x0 = y0 = round(6 * k)
        speed_box = (x0, y0, x0 + 3 * (digit_w + gap) + gap, y0 + digit_h + 2 * gap)
        bw, bh = round(150 * k), round(24 * k)
        bx = (width - bw) // 2
        banner_box = (bx, y0, bx + bw, y0 + bh)
        return HudLayout(height, width, digit_w, digit_h, thick, gap, speed_box, banner_box)

    def digit_origin(self, i: int) -> tuple[int, int]:
        x0, y0 = self.speed_box[:2]
        return x0 + self.gap + i * (self.digit_w + self.gap), y0 + self.gap

    def segment_rects(self, i: int) -> dict[str, tuple[int, int, int, int]]:
        """Filled rectangles (x0, y0, x1, y1 inclusive) of the seven segments of digit ``i``."""
        x, y = self.digit_origin(i)
        w, h, t = self.digit_w, self.digit_h, self.thick
        mid = y + (h - t) // 2
        return {
            "a": (x, y, x + w - 1, y + t - 1),
            "b": (x + w - t, y, x + w - 1, y + h // 2),
            "c": (x + w - t, y + h // 2, x + w - 1, y + h - 1),
            "d": (x, y + h - t, x + w - 1, y + h - 1),
            "e": (x, y + h // 2, x + t - 1, y + h - 1),
            "f": (x, y, x + t - 1, y + h // 2),
            "g": (x, mid, x + w - 1, mid + t - 1),
        }

    def segment_probes(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (ys, xs) of shape (3, 7): one probe inside each segment, away from the others."""
        ys, xs = np.zeros((3, 7), np.int64), np.zeros((3, 7), np.int64)
        w, h, t = self.digit_w, self.digit_h, self.thick
        for i in range(3):
            x, y = self.digit_origin(i)
            probes = {
                "a": (y + t // 2, x + w // 2),
                "b": (y + h // 4 + 1, x + w - 1 - t // 2),
                "c": (y + 3 * h // 4, x + w - 1 - t // 2),
                "d": (y + h - 1 - t // 2, x + w // 2),
                "e": (y + 3 * h // 4, x + t // 2),
                "f": (y + h // 4 + 1, x + t // 2),
                "g": (y + (h - t) // 2 + t // 2, x + w // 2),
            }
            for j, s in enumerate(_SEGMENTS):
                ys[i, j], xs[i, j] = probes[s]
        return ys, xs

    def banner_probes(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixels along the banner's top and bottom margins, where no text is drawn."""
        x0, y0, x1, y1 = self.banner_box
        xs = np.linspace(x0 + 2, x1 - 3, 8).round().astype(np.int64)
        ys = np.array([y0 + 1] * 8 + [y1 - 2] * 8, np.int64)
        return ys, np.concatenate([xs, xs])


def _code_table() -> np.ndarray:
    """Seven-bit segment pattern -> digit (10 means blank, -1 an unreadable pattern)."""
    table = np.full(128, -1, np.int64)
    table[0] = 10
    for digit, segs in _DIGIT_SEGMENTS.items():
        table[sum(1 << _SEGMENTS.index(s) for s in segs)] = digit
    return table


_CODE_TABLE = _code_table()
_BITS = 1 << np.arange(7)


def draw_speed(frame: np.ndarray, speed_kmh: float, layout: HudLayout) -> None:
    """Draw the speedometer (rounded km/h, 0-999, blank leading zeros) on ``frame`` in place."""
    x0, y0, x1, y1 = layout.speed_box
    frame[y0:y1, x0:x1] = 0
    value = int(min(999, max(0, round(float(speed_kmh)))))
    text = f"{value:3d}"
    for i, ch in enumerate(text):
        if ch == " ":
            continue
        rects = layout.segment_rects(i)
        for s in _DIGIT_SEGMENTS[int(ch)]:
            a, b, c, d = rects[s]
            frame[b : d + 1, a : c + 1] = _DIGIT_RGB


def draw_wrong_way(frame: np.ndarray, layout: HudLayout) -> None:
    """Draw the WRONG WAY banner on ``frame`` in place."""
    x0, y0, x1, y1 = layout.banner_box
    frame[y0:y1, x0:x1] = BANNER_RGB
    scale = (y1 - y0) / 34
    thickness = max(1, round(scale * 2))
    (tw, th), _ = cv2.getTextSize("WRONG WAY", cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    org = (x0 + (x1 - x0 - tw) // 2, y0 + (y1 - y0 + th) // 2)
    cv2.putText(
        frame, "WRONG WAY", org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness
    )
    # Keep the margins pure banner colour: the reader probes them.
    frame[y0 : y0 + 3, x0:x1] = BANNER_RGB
    frame[y1 - 3 : y1, x0:x1] = BANNER_RGB


def _probe(pixels, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """pixels[..., ys, xs, :] for numpy arrays or torch tensors, as a numpy array."""
    if isinstance(pixels, np.ndarray):
        return pixels[..., ys, xs, :]
    import torch  # only reached with tensors; the game itself does not need torch

    return pixels[..., torch.as_tensor(ys), torch.as_tensor(xs), :].cpu().numpy()


def read_speed(pixels, layout: HudLayout | None = None) -> np.ndarray:
    """Read the speedometer of one or many frames (``[..., H, W, 3]`` uint8, numpy or torch).

    Returns:
        int64 array of shape ``[...]``: the displayed km/h, or :data:`UNREADABLE` (-1).
    """
    if layout is None:
        layout = HudLayout.for_screen(pixels.shape[-3], pixels.shape[-2])
    ys, xs = layout.segment_probes()
    on = _probe(pixels, ys, xs).min(axis=-1) > 127  # white segments: all channels bright
    digits = _CODE_TABLE[(on * _BITS).sum(axis=-1)]  # [..., 3]
    blank = digits == 10
    # Leading blanks only: "  5", " 50", "150"; a blank after a digit is unreadable.
    seen = np.cumsum(~blank, axis=-1) > 0
    bad = (digits < 0).any(axis=-1) | (blank & seen).any(axis=-1) | blank.all(axis=-1)
    value = (np.where(blank, 0, digits) * np.array([100, 10, 1])).sum(axis=-1)
    return np.where(bad, UNREADABLE, value)


def read_wrong_way(pixels, layout: HudLayout | None = None) -> np.ndarray:
    """Whether the WRONG WAY banner shows on one or many frames (bool array of shape ``[...]``)."""
    if layout is None:
        layout = HudLayout.for_screen(pixels.shape[-3], pixels.shape[-2])
    ys, xs = layout.banner_probes()
    p = _probe(pixels, ys, xs).astype(np.int64)
    red = (p[..., 0] > 150) & (p[..., 1] < 90) & (p[..., 2] < 90)
    return red.all(axis=-1)
