"""Keyboard dynamics: what holding a key does to highway-env's kinematic car.

A player does not command a steering angle, they hold keys. Holding left/right ramps the
steering angle at ``steer_rate`` up to ``max_steer``; releasing both re-centres it at
``recenter_rate``. The throttle and brake keys set the longitudinal acceleration. A key stays
pressed until the next decision. Off the road the ground slows the car until it stops whatever
the throttle does, so "stuck" really happens (and shows on the speedometer).

The car itself is highway-env's :class:`~highway_env.vehicle.kinematics.Vehicle` (a kinematic
bicycle model). :class:`KeyboardCar` extends it only to look up its lane among the neighbouring
segments instead of the whole network: highway-env's global search over every lane costs more
than the rest of the step on a 40-segment track.

Examples:
    >>> from steer_torchrl.game.dynamics import KeyDynamics, STEER_RIGHT, PEDAL_NONE
    >>> dyn = KeyDynamics()
    >>> steer = 0.0
    >>> for _ in range(5):
    ...     steer = dyn.steer_update(steer, STEER_RIGHT, 0.02)
    >>> round(steer, 3)
    0.08
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from steer_torchrl.ranges import check_ranges, ranged

STEER_NONE, STEER_LEFT, STEER_RIGHT = 0, 1, 2
PEDAL_NONE, PEDAL_THROTTLE, PEDAL_BRAKE = 0, 1, 2
STEER_KEYS = ("none", "left", "right")
PEDAL_KEYS = ("none", "throttle", "brake")


@dataclass
class KeyDynamics:
    """Rates of the key-press dynamics (SI units: rad, rad/s, m/s^2, 1/s)."""

    steer_rate: float = ranged(0.8, ge=0.0)
    recenter_rate: float = ranged(1.0, ge=0.0)
    max_steer: float = ranged(0.35, gt=0.0)
    throttle: float = ranged(3.0, ge=0.0)
    brake: float = ranged(6.0, ge=0.0)
    drag: float = ranged(0.3, ge=0.0)
    offroad_decel: float = ranged(1.5, ge=0.0)
    offroad_drag: float = ranged(1.5, ge=0.0)

    def __post_init__(self) -> None:
        check_ranges(self, "env.game.keys.")

    def steer_update(self, steer: float, key: int, dt: float) -> float:
        """The steering angle after holding ``key`` for ``dt`` seconds."""
        if key == STEER_LEFT:
            steer -= self.steer_rate * dt
        elif key == STEER_RIGHT:
            steer += self.steer_rate * dt
        else:
            steer -= np.sign(steer) * min(abs(steer), self.recenter_rate * dt)
        return float(np.clip(steer, -self.max_steer, self.max_steer))

    def acceleration(self, pedal: int, speed: float, on_road: bool) -> float:
        """Longitudinal acceleration for a pedal key; off-road ground brakes the car to a stop."""
        a = {PEDAL_THROTTLE: self.throttle, PEDAL_BRAKE: -self.brake}.get(pedal, -self.drag)
        if not on_road:
            a = min(a, 0.0) - self.offroad_decel - self.offroad_drag * speed
        return a


class KeyboardCar(Vehicle):
    """highway-env's kinematic car, whose lane lookup searches the neighbouring segments only.

    Args:
        track: the :class:`~steer_torchrl.game.tracks.Track` it drives on (for the neighbours).
        Others as :class:`highway_env.vehicle.kinematics.Vehicle`.
    """

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, track=None):
        self.track = track
        self._edge = None
        super().__init__(road, position, heading, speed)

    def on_state_update(self) -> None:
        if self.road is None or self.track is None:
            return super().on_state_update()
        self.lane_index, self._edge = self.track.closest_lane(
            self.position, self.heading, self._edge
        )
        self.lane = self.road.network.get_lane(self.lane_index)

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:  # no reverse gear: braking stops the car
            self.speed = 0.0
