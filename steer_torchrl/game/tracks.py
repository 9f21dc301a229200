"""Closed-loop tracks built with highway-env's road-network API.

A track is a list of segments (straights and arcs) laid end to end, each segment an edge of a
highway-env :class:`~highway_env.road.road.RoadNetwork` holding one lane object per lane, the
way highway-env's own ``racetrack`` env builds its circuit. Two straights of each track are
marked ``None``: their lengths are solved so that the loop closes exactly, which keeps the
track definitions short and lets anyone add a track by listing its corners.

Conventions (screen coordinates, as in highway-env: x right, y down, heading clockwise):

* a *right* turn increases the heading (a clockwise arc in highway-env's terms);
* lanes are numbered here **from the right**: lane 0 is the rightmost lane in the driving
  direction. The paper's designated lane, "the second lane from the right", is lane 1.

Examples:
    >>> from steer_torchrl.game.tracks import build_track
    >>> track = build_track("county")
    >>> track.n_lanes, track.designated_lane
    (4, 1)
    >>> round(track.length) > 800
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.utils import wrap_to_pi as utils_wrap

# A segment: ("S", length or None) or ("R"/"L", radius, degrees).
Segment = tuple


@dataclass(frozen=True)
class TrackSpec:
    """Static description of a track: its corners, lanes and marks."""

    name: str
    segments: tuple[Segment, ...]
    n_lanes: int
    lane_width: float
    inner_marks: bool
    description: str = ""


TRACK_SPECS: dict[str, TrackSpec] = {
    "county": TrackSpec(
        name="county",
        description="Closed four-lane highway loop with lane marks and curves of several radii "
        "(the paper's 'Black Cat County').",
        segments=(
            ("S", 160.0),
            ("R", 90.0, 90),
            ("S", 60.0),
            ("R", 60.0, 60),
            ("L", 110.0, 60),
            ("S", 40.0),
            ("R", 75.0, 90),
            ("S", None),
            ("R", 140.0, 90),
            ("S", None),
            ("R", 55.0, 90),
        ),
        n_lanes=4,
        lane_width=4.0,
        inner_marks=True,
    ),
    "imola": TrackSpec(
        name="imola",
        description="Race circuit without inner lane marks: long straights, a chicane and a "
        "fast sweeper (the paper's 'Imola' stand-in).",
        segments=(
            ("S", 220.0),
            ("R", 45.0, 90),
            ("S", 50.0),
            ("L", 35.0, 40),
            ("R", 35.0, 80),
            ("L", 35.0, 40),
            ("S", None),
            ("R", 120.0, 90),
            ("S", None),
            ("R", 50.0, 90),
            ("S", 250.0),
            ("R", 60.0, 90),
        ),
        n_lanes=2,
        lane_width=6.0,
        inner_marks=False,
    ),
    "nurburgring": TrackSpec(
        name="nurburgring",
        description="Race circuit without inner lane marks: a hairpin, an S-bend and a wide "
        "final corner (the paper's 'Nürburgring GP' stand-in).",
        segments=(
            ("S", 180.0),
            ("R", 40.0, 180),
            ("S", 60.0),
            ("L", 60.0, 90),
            ("R", 45.0, 90),
            ("S", None),
            ("R", 70.0, 90),
            ("S", None),
            ("R", 90.0, 90),
        ),
        n_lanes=2,
        lane_width=6.0,
        inner_marks=False,
    ),
}


@dataclass
class Track:
    """A built track: highway-env's road network plus what the game needs to know about it."""

    spec: TrackSpec
    network: RoadNetwork
    edges: list[tuple[str, str]]
    centerline: np.ndarray  # (N, 2) points every metre, for start positions and the map
    length: float
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the road [m]
    _edge_lanes: list[list[AbstractLane]] = field(default_factory=list, repr=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def n_lanes(self) -> int:
        return self.spec.n_lanes

    @property
    def designated_lane(self) -> int:
        """The paper's designated lane: second from the right (lane 1), or 0 on a 1-lane road."""
        return min(1, self.spec.n_lanes - 1)

    @property
    def road_half_width(self) -> float:
        return self.spec.n_lanes * self.spec.lane_width / 2

    def lanes(self, edge: int) -> list[AbstractLane]:
        """The lanes of segment ``edge`` in highway-env's order (index 0 = leftmost)."""
        return self._edge_lanes[edge]

    def closest_lane(
        self, position: np.ndarray, heading: float | None, hint: int | None = None
    ) -> tuple[tuple[str, str, int], int]:
        """highway-env's closest-lane rule, searched near segment ``hint`` when one is given.

        Returns:
            The lane index ``(from, to, id)`` as highway-env spells it, and the segment number.
        """
        n = len(self.edges)
        if hint is not None:
            # Usually the car is still on segment ``hint``, or has just crossed into a
            # neighbour: search those few lanes first, as highway-env would the whole network.
            for e in (hint, (hint + 1) % n, (hint - 1) % n):
                i, d, s = self._closest_on_edge(e, position, heading)
                lane = self._edge_lanes[e][i]
                if -0.5 <= s <= lane.length + 0.5 and d < self.road_half_width + 10:
                    return (*self.edges[e], i), e
        best, best_d = (0, 0), np.inf
        for e in range(n):
            i, d, _ = self._closest_on_edge(e, position, heading)
            if d < best_d:
                best, best_d = (e, i), d
        e, i = best
        return (*self.edges[e], i), e

    def _closest_on_edge(self, e: int, position: np.ndarray, heading: float | None):
        best_i, best_d, best_s = 0, np.inf, 0.0
        for i, lane in enumerate(self._edge_lanes[e]):
            s, lat = lane.local_coordinates(position)
            # highway-env's AbstractLane.distance_with_heading, with the coordinates kept.
            d = abs(lat) + max(s - lane.length, 0) + max(0 - s, 0)
            if heading is not None:
                d += abs(utils_wrap(heading - lane.heading_at(s)))
            if d < best_d:
                best_i, best_d, best_s = i, d, s
        return best_i, best_d, best_s

    def lane_from_right(self, lane_id: int) -> int:
        """Convert highway-env's lane id (0 = leftmost) to this project's (0 = rightmost)."""
        return self.spec.n_lanes - 1 - lane_id

    def lane_offset(self, lane_id: int) -> float:
        """Lateral offset of a lane's centre from the road's centreline (positive right)."""
        return (lane_id - (self.spec.n_lanes - 1) / 2) * self.spec.lane_width


def _unit(heading: float) -> np.ndarray:
    return np.array([np.cos(heading), np.sin(heading)])


def _displacement(seg: Segment, heading: float) -> tuple[np.ndarray, float]:
    """Displacement of the centreline and heading after a segment (straights of length 1)."""
    kind = seg[0]
    if kind == "S":
        return _unit(heading), heading
    radius, angle = seg[1], np.deg2rad(seg[2])
    sign = 1.0 if kind == "R" else -1.0
    center = radius * _unit(heading + sign * np.pi / 2)
    end_heading = heading + sign * angle
    end = center + radius * _unit(end_heading - sign * np.pi / 2)
    return end, end_heading


def _solve_closure(segments: tuple[Segment, ...]) -> list[Segment]:
    """Fill in the two ``None`` straights so that the loop ends where it started."""
    free = [i for i, s in enumerate(segments) if s[0] == "S" and s[1] is None]
    if len(free) != 2:
        raise ValueError("a track needs exactly two straights of length None to close the loop")
    heading, offset, dirs = 0.0, np.zeros(2), {}
    for i, seg in enumerate(segments):
        d, new_heading = _displacement(seg, heading)
        if i in free:
            dirs[i] = d
        else:
            offset += d * (seg[1] if seg[0] == "S" else 1.0)
        heading = new_heading
    if not np.isclose(np.rad2deg(heading) % 360, 0, atol=1e-6):
        raise ValueError(f"track turns by {np.rad2deg(heading):.1f} deg, not a multiple of 360")
    a = np.stack([dirs[free[0]], dirs[free[1]]], axis=1)
    lengths = np.linalg.solve(a, -offset)
    if (lengths < 1.0).any():
        raise ValueError(f"closing straights would have lengths {lengths}: adjust the corners")
    out = list(segments)
    for i, length in zip(free, lengths):
        out[i] = ("S", float(length))
    return out


def _line_types(i: int, n: int, inner_marks: bool) -> tuple[LineType, LineType]:
    """(left, right) marks of lane i in highway-env order (0 = leftmost)."""
    inner = LineType.STRIPED if inner_marks else LineType.NONE
    left = LineType.CONTINUOUS if i == 0 else LineType.NONE
    right = LineType.CONTINUOUS if i == n - 1 else inner
    return left, right


def build_track(name: str) -> Track:
    """Build the road network of a registered track.

    Args:
        name: one of :data:`TRACK_SPECS` (``county``, ``imola``, ``nurburgring``).

    Returns:
        The :class:`Track`, with one highway-env lane object per lane and segment.
    """
    if name not in TRACK_SPECS:
        raise KeyError(f"unknown track {name!r}; choose one of {sorted(TRACK_SPECS)}")
    spec = TRACK_SPECS[name]
    segments = _solve_closure(spec.segments)
    n, w = spec.n_lanes, spec.lane_width
    # Lateral offsets of the lanes' centres from the centreline, highway-env order (left first).
    offsets = (np.arange(n) - (n - 1) / 2) * w
    net = RoadNetwork()
    pos, heading = np.zeros(2), 0.0
    edges, edge_lanes, points = [], [], []
    for k, seg in enumerate(segments):
        start, end = str(k), str((k + 1) % len(segments))
        lanes: list[AbstractLane] = []
        if seg[0] == "S":
            length = seg[1]
            u, normal = _unit(heading), _unit(heading + np.pi / 2)
            for i, off in enumerate(offsets):
                a = pos + off * normal
                lanes.append(
                    StraightLane(
                        a, a + length * u, width=w, line_types=_line_types(i, n, spec.inner_marks)
                    )
                )
            s = np.arange(0.0, length, 1.0)
            points.append(pos + s[:, None] * u)
            pos, end_heading = pos + length * u, heading
        else:
            radius, angle = seg[1], np.deg2rad(seg[2])
            sign = 1.0 if seg[0] == "R" else -1.0
            center = pos + radius * _unit(heading + sign * np.pi / 2)
            start_phase = heading - sign * np.pi / 2
            end_phase = start_phase + sign * angle
            for i, off in enumerate(offsets):
                # A lane to the right (positive offset) of a right turn has a smaller radius.
                r = radius - sign * off
                lanes.append(
                    CircularLane(
                        center,
                        r,
                        start_phase,
                        end_phase,
                        clockwise=sign > 0,
                        width=w,
                        line_types=_line_types(i, n, spec.inner_marks),
                    )
                )
            s = np.arange(0.0, radius * angle, 1.0)
            phi = start_phase + sign * s / radius
            points.append(center + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1))
            end_heading = heading + sign * angle
            pos = center + radius * _unit(end_phase)
        for lane in lanes:
            net.add_lane(start, end, lane)
        edges.append((start, end))
        edge_lanes.append(lanes)
        heading = end_heading
    centerline = np.concatenate(points)
    margin = n * w / 2 + 2
    bounds = (
        float(centerline[:, 0].min() - margin),
        float(centerline[:, 1].min() - margin),
        float(centerline[:, 0].max() + margin),
        float(centerline[:, 1].max() + margin),
    )
    total = float(sum(lane_list[len(lane_list) // 2].length for lane_list in edge_lanes))
    return Track(spec, net, edges, centerline, total, bounds, edge_lanes)
