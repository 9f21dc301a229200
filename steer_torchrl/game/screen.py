"""The game's screen: an ego-centred, heading-up, top-down view of the track.

highway-env's viewer draws every lane of the network on every frame, world-aligned. For a
closed track of 50+ lanes that costs more than the whole simulation step, and a world-aligned
view makes the task rotation-dependent in a way no driving game is. So the track is painted
once into a large map image (from highway-env's lane geometry), and each frame is a single
``cv2.warpAffine`` crop of that map around the car, rotated so the car points up, like a chase
camera seen from above. Vehicles and the HUD are drawn on top.

Examples:
    >>> from steer_torchrl.game.tracks import build_track
    >>> from steer_torchrl.game.screen import Screen
    >>> import numpy as np
    >>> screen = Screen(build_track("county"), height=288, width=384)
    >>> frame = screen.render(np.array([0.0, 0.0]), 0.0, [])
    >>> frame.shape, frame.dtype
    ((288, 384, 3), dtype('uint8'))
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from highway_env.road.lane import LineType

from steer_torchrl.game.tracks import Track, build_track

GRASS = (56, 128, 40)
ASPHALT = (92, 92, 96)
MARK = (235, 235, 235)
EGO = (40, 90, 230)
OTHER = (230, 200, 40)
STRIPE_LENGTH, STRIPE_SPACING = 3.0, 6.0  # [m], lane dashes


def _points(lane, lateral: float, step: float = 1.0) -> np.ndarray:
    s = np.append(np.arange(0.0, lane.length, step), lane.length)
    return np.array([lane.position(x, lateral) for x in s])


def paint_map(track: Track, px_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Paint the whole track once: grass, asphalt, continuous edges, dashed inner marks.

    Returns:
        The map image (H, W, 3) uint8 and its world origin (the world point of pixel 0, 0).
    """
    xmin, ymin, xmax, ymax = track.bounds
    origin = np.array([xmin, ymin]) - 20.0
    size = ((np.array([xmax, ymax]) + 20.0 - origin) * px_per_m).astype(int)
    img = np.empty((size[1], size[0], 3), np.uint8)
    img[:] = GRASS
    shift = 4  # sub-pixel precision for cv2 drawing
    to_px = lambda p: np.round((p - origin) * px_per_m * (1 << shift)).astype(np.int32)  # noqa: E731
    w = track.spec.lane_width
    line_px = max(1, round(0.3 * px_per_m))
    for e in range(len(track.edges)):
        lanes = track.lanes(e)
        left, right = lanes[0], lanes[-1]  # highway-env order: 0 is the leftmost lane
        poly = np.concatenate([_points(left, -w / 2), _points(right, w / 2)[::-1]])
        cv2.fillPoly(img, [to_px(poly)], ASPHALT, cv2.LINE_AA, shift)
    for e in range(len(track.edges)):
        lanes = track.lanes(e)
        for lane in lanes:
            for side, lat in ((0, -w / 2), (1, w / 2)):
                kind = lane.line_types[side]
                if kind == LineType.CONTINUOUS:
                    pts = to_px(_points(lane, lat))
                    cv2.polylines(img, [pts], False, MARK, line_px, cv2.LINE_AA, shift)
                elif kind == LineType.STRIPED:
                    for s0 in np.arange(0.0, lane.length - 0.5, STRIPE_SPACING):
                        s1 = min(s0 + STRIPE_LENGTH, lane.length)
                        pts = to_px(np.array([lane.position(s0, lat), lane.position(s1, lat)]))
                        cv2.polylines(img, [pts], False, MARK, line_px, cv2.LINE_AA, shift)
    return img, origin


@lru_cache(maxsize=8)
def _cached_map(track_name: str, px_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    img, origin = paint_map(build_track(track_name), px_per_m)
    img.setflags(write=False)
    return img, origin


class Screen:
    """Renders frames of a track from the car's point of view.

    Args:
        track: the track to draw.
        height, width: the native screen size in pixels.
        view_width_m: metres of road visible across the screen (sets the zoom).
        car_y: vertical position of the car on screen, as a fraction of the height (it looks
            ahead more than behind).
    """

    def __init__(
        self,
        track: Track,
        height: int = 288,
        width: int = 384,
        view_width_m: float = 96.0,
        car_y: float = 0.7,
    ) -> None:
        self.height, self.width = int(height), int(width)
        self.px_per_m = self.width / view_width_m
        self.map, self.origin = _cached_map(track.name, round(self.px_per_m, 4))
        self.car_px = np.array([self.width / 2, car_y * self.height])

    def render(
        self,
        position: np.ndarray,
        heading: float,
        others: list[tuple[np.ndarray, float, float, float]],
        ego_size: tuple[float, float] = (5.0, 2.0),
    ) -> np.ndarray:
        """One frame: the map around the car, the other vehicles, the ego car.

        Args:
            position, heading: the ego car's world pose.
            others: (position, heading, length, width) of the other vehicles.
            ego_size: the ego car's (length, width) in metres.
        """
        m = self._screen_to_map(position, heading)
        frame = cv2.warpAffine(
            self.map,
            m,
            (self.width, self.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=GRASS,
        )
        for pos, hdg, length, width in others:
            self._draw_car(
                frame, self.to_screen(pos, position, heading), hdg - heading, length, width, OTHER
            )
        self._draw_car(frame, self.car_px, 0.0, ego_size[0], ego_size[1], EGO)
        return frame

    def _screen_to_map(self, position: np.ndarray, heading: float) -> np.ndarray:
        # map_px = m + (u - cx) * r + (cy - v) * f
        f = np.array([np.cos(heading), np.sin(heading)])
        r = np.array([-np.sin(heading), np.cos(heading)])
        m = (np.asarray(position, float) - self.origin) * self.px_per_m
        cx, cy = self.car_px
        return np.array(
            [
                [r[0], -f[0], m[0] - cx * r[0] + cy * f[0]],
                [r[1], -f[1], m[1] - cx * r[1] + cy * f[1]],
            ]
        )

    def to_screen(self, world: np.ndarray, position: np.ndarray, heading: float) -> np.ndarray:
        """Screen pixel of a world point for a car at ``position``, ``heading``."""
        d = (np.asarray(world, float) - np.asarray(position, float)) * self.px_per_m
        f = np.array([np.cos(heading), np.sin(heading)])
        r = np.array([-np.sin(heading), np.cos(heading)])
        return self.car_px + np.array([d @ r, -(d @ f)])

    def _draw_car(self, frame, center, rel_heading, length, width, color) -> None:
        # rel_heading 0 points up the screen.
        fwd = np.array([np.sin(rel_heading), -np.cos(rel_heading)])
        side = np.array([np.cos(rel_heading), np.sin(rel_heading)])
        hl, hw = length * self.px_per_m / 2, width * self.px_per_m / 2
        c = np.asarray(center)
        corners = np.array(
            [
                c + fwd * hl + side * hw,
                c + fwd * hl - side * hw,
                c - fwd * hl - side * hw,
                c - fwd * hl + side * hw,
            ]
        )
        cv2.fillPoly(frame, [np.round(corners * 16).astype(np.int32)], color, cv2.LINE_AA, 4)
        # A dark windscreen so the car's front is visible.
        wind = np.array(
            [
                c + fwd * hl * 0.55 + side * hw * 0.8,
                c + fwd * hl * 0.55 - side * hw * 0.8,
                c + fwd * hl * 0.2 - side * hw * 0.8,
                c + fwd * hl * 0.2 + side * hw * 0.8,
            ]
        )
        cv2.fillPoly(frame, [np.round(wind * 16).astype(np.int32)], (20, 20, 30), cv2.LINE_AA, 4)
