"""The game: highway-env behind a screen, as a gymnasium environment.

The player's view of the game is all the agent gets: an RGB screen with a HUD, and keys. So the
observation is the screen alone, and any gymnasium learner (Stable-Baselines3's ``CnnPolicy``,
say) trains on pixels. The game also reports *truth* (lane, on-road, heading error, ...) in
``info["truth"]``, outside the observation space; only instructors (stand-ins for the human)
and evaluation metrics may read it.

* Observation: the screen, ``Box(0, 255, (H, W, 3), uint8)``.
* Info: ``{"truth": {name: 0-d array}}``, at reset and at every step, each entry in
  :attr:`SteerGameEnv.truth_space`. Truth: ``lane_index`` (0 = rightmost lane), ``on_road``,
  ``heading_error`` (rad, car minus road), ``lateral_offset`` (m from the road's centreline,
  positive right), ``steering`` (rad, the wheel angle the held keys produced), ``speed``
  (km/h), ``off_road_event`` and ``crash_event`` (True on the step it happened),
  ``wrong_way`` (heading error beyond 90 degrees), ``in_designated_lane`` (on the road, in the
  second lane from the right). TorchRL's side (:func:`steer_torchrl.envs.make_env`) reads it
  into ``("truth", ...)`` with an info-dict reader.
* Action: ``MultiDiscrete([3, 3])``: the steering key (none, left, right) and the pedal key
  (none, throttle, brake) held until the next decision.
* Reward: always 0. The game has no reward; the agent learns one (paper section 4).
* Episodes never terminate on their own (a real game does not); they are truncated after
  ``duration`` seconds of game time (0 disables it). Restarts come from the agent's side
  (:class:`~steer_torchrl.transforms.RestartDetector`), from pixels, as in the paper.

The ids are registered by importing :mod:`steer_torchrl.game` (or anything that imports it);
``gymnasium.make("steer_torchrl.game:steer_torchrl/county-v0")`` imports it for you.

Examples:
    >>> import gymnasium as gym
    >>> import steer_torchrl.game  # registers the tracks
    >>> env = gym.make("steer_torchrl/county-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype
    ((288, 384, 3), dtype('uint8'))
    >>> obs, reward, terminated, truncated, info = env.step([0, 1])
    >>> sorted(info["truth"])[:3]
    ['crash_event', 'heading_error', 'in_designated_lane']
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.road.road import Road
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.behavior import IDMVehicle

from steer_torchrl.game import hud
from steer_torchrl.game.dynamics import STEER_NONE, KeyboardCar, KeyDynamics
from steer_torchrl.game.screen import Screen
from steer_torchrl.game.tracks import Track, build_track
from steer_torchrl.ranges import check_ranges, ranged

TRUTH_KEYS = (
    "lane_index",
    "on_road",
    "heading_error",
    "lateral_offset",
    "steering",
    "speed",
    "off_road_event",
    "crash_event",
    "wrong_way",
    "in_designated_lane",
)


@dataclass
class GameConfig:
    """Settings of the game (the defaults are the paper's where it has one).

    Attributes:
        track: ``county``, ``imola`` or ``nurburgring``.
        height, width: native screen size (the network input 144x192 is a downscale of it).
        decision_hz: decisions per second (paper: a screen every 0.1 s).
        sim_hz: physics steps per second (latency resolution is ``1 / sim_hz``; it must be a
            multiple of ``decision_hz``).
        latency_ms: the previous key stays pressed for the first ``latency_ms`` of each step
            (paper: 70 ms; 0 disables it). It must be a whole number of physics steps, so that
            the latency is exactly what is asked: 70 ms needs ``sim_hz`` 100 (10 ms steps).
        duration: episode truncation in seconds of game time (0: never).
        traffic: number of other vehicles (paper: none).
        start_speed_kmh: speed at reset.
        random_start: start anywhere on the track (else at the start line).
        start_lane: lane at reset, numbered from the right; -1 picks one at random.
        start_heading_deg: heading at reset relative to the road (180 starts turned around).
        view_width_m: metres visible across the screen.
        keys: the key-press dynamics.
    """

    track: str = "county"
    height: int = ranged(288, ge=1, what="the screen's height in pixels")
    width: int = ranged(384, ge=1, what="the screen's width in pixels")
    decision_hz: float = ranged(10.0, gt=0.0, what="decisions per second")
    sim_hz: float = ranged(50.0, gt=0.0, what="physics steps per second")
    latency_ms: float = ranged(0.0, ge=0.0, what="the action latency")
    duration: float = ranged(600.0, ge=0.0, what="seconds per episode (0: never ends)")
    traffic: int = ranged(0, ge=0, what="other vehicles")
    start_speed_kmh: float = ranged(50.0, ge=0.0, what="the speed at reset")
    random_start: bool = True
    start_lane: int = ranged(-1, ge=-1, what="the lane at reset (-1: random)")
    start_heading_deg: float = ranged(0.0, ge=-180.0, le=180.0, what="the heading at reset")
    view_width_m: float = ranged(96.0, gt=0.0, what="metres across the screen")
    keys: KeyDynamics = field(default_factory=KeyDynamics)

    def __post_init__(self) -> None:
        check_ranges(self, "env.game.")
        substeps = self.sim_hz / self.decision_hz
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(
                f"env.game.sim_hz={self.sim_hz} is not a multiple of decision_hz="
                f"{self.decision_hz}; pick a physics rate the decisions divide"
            )
        steps = self.latency_ms * self.sim_hz / 1000
        if abs(steps - round(steps)) > 1e-6 or not 0 <= self.latency_ms <= 1000 / self.decision_hz:
            raise ValueError(
                f"env.game.latency_ms={self.latency_ms} is not a whole number of physics steps "
                f"of {1000 / self.sim_hz:g} ms within one decision; set env.game.sim_hz so that "
                f"it is (70 ms: sim_hz=100)"
            )


class SteerGameEnv(gym.Env):
    """A car on a highway-env track, seen only through its screen and driven only by keys."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: GameConfig | dict | None = None,
        render_mode: str | None = "rgb_array",
        **kwargs,
    ):
        if isinstance(config, dict):
            config = {**config, **kwargs}
            keys = config.pop("keys", {})
            config = GameConfig(
                **config, keys=KeyDynamics(**keys) if isinstance(keys, dict) else keys
            )
        elif config is None:
            keys = kwargs.pop("keys", {})
            config = GameConfig(
                **kwargs, keys=KeyDynamics(**keys) if isinstance(keys, dict) else keys
            )
        self.config = config
        self.render_mode = render_mode
        self.track: Track = build_track(config.track)
        self.screen = Screen(self.track, config.height, config.width, config.view_width_m)
        self.layout = hud.HudLayout.for_screen(config.height, config.width)
        self.substeps = max(1, round(config.sim_hz / config.decision_hz))
        self.latency_substeps = min(self.substeps, round(config.latency_ms * config.sim_hz / 1000))
        self.action_space = spaces.MultiDiscrete([3, 3])
        f32, inf = np.float32, np.inf
        # The observation is the screen: a player sees nothing else.
        self.observation_space = spaces.Box(0, 255, (config.height, config.width, 3), np.uint8)
        # What ``info["truth"]`` holds; not part of the observation.
        self.truth_space = spaces.Dict(
            {
                "lane_index": spaces.Box(0, self.track.n_lanes - 1, (), np.int64),
                "on_road": spaces.Box(0, 1, (), bool),
                "heading_error": spaces.Box(-np.pi, np.pi, (), f32),
                "lateral_offset": spaces.Box(-inf, inf, (), f32),
                "steering": spaces.Box(-inf, inf, (), f32),
                "speed": spaces.Box(0, inf, (), f32),
                "off_road_event": spaces.Box(0, 1, (), bool),
                "crash_event": spaces.Box(0, 1, (), bool),
                "wrong_way": spaces.Box(0, 1, (), bool),
                "in_designated_lane": spaces.Box(0, 1, (), bool),
            }
        )
        self.road: Road | None = None
        self.car: KeyboardCar | None = None
        self.steer = 0.0
        self.prev_steer_key = STEER_NONE
        self.time = 0.0
        self._frame: np.ndarray | None = None

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        track = self.track
        self.road = Road(network=track.network, np_random=rng, record_history=False)
        e = int(rng.integers(len(track.edges))) if self.config.random_start else 0
        lane_r = self.config.start_lane
        if lane_r < 0:
            lane_r = int(rng.integers(track.n_lanes))
        lane_id = track.n_lanes - 1 - min(lane_r, track.n_lanes - 1)
        lane = track.lanes(e)[lane_id]
        s = float(rng.uniform(0, lane.length)) if self.config.random_start else 0.0
        self.car = KeyboardCar(
            self.road,
            lane.position(s, 0.0),
            lane.heading_at(s) + np.deg2rad(self.config.start_heading_deg),
            self.config.start_speed_kmh / 3.6,
            track=track,
        )
        self.car.action = {"steering": 0.0, "acceleration": 0.0}
        self.road.vehicles.append(self.car)
        self._add_traffic(rng, e)
        self.steer, self.prev_steer_key, self.time = 0.0, STEER_NONE, 0.0
        self._was_on_road, self._was_crashed = True, False
        truth = self._truth()
        return self._observe(truth), {"truth": truth}

    def step(self, action):
        steer_key, pedal_key = int(action[0]), int(action[1])
        dt = 1.0 / self.config.sim_hz
        dyn = self.config.keys
        car = self.car
        on_road_before = self._on_road()
        for k in range(self.substeps):
            key = self.prev_steer_key if k < self.latency_substeps else steer_key
            self.steer = dyn.steer_update(self.steer, key, dt)
            on_road = self._on_road()
            car.action = {
                "steering": self.steer,
                "acceleration": dyn.acceleration(pedal_key, car.speed, on_road),
            }
            self.road.act()
            self.road.step(dt)
        self.prev_steer_key = steer_key
        self.time += self.substeps * dt
        self._was_on_road = on_road_before
        truth = self._truth()
        truncated = bool(self.config.duration) and self.time >= self.config.duration - 1e-9
        return self._observe(truth), 0.0, False, truncated, {"truth": truth}

    def render(self) -> np.ndarray | None:
        return None if self._frame is None else self._frame.copy()

    # -- internals -----------------------------------------------------------------------------
    def _add_traffic(self, rng, start_edge: int) -> None:
        track = self.track
        for j in range(self.config.traffic):
            e = (
                start_edge + 1 + j * max(1, len(track.edges) // max(1, self.config.traffic))
            ) % len(track.edges)
            lane_id = int(rng.integers(track.n_lanes))
            lane = track.lanes(e)[lane_id]
            s = float(rng.uniform(0, lane.length))
            v = IDMVehicle(
                self.road,
                lane.position(s, 0.0),
                lane.heading_at(s),
                float(rng.uniform(8, 14)),
                target_speed=float(rng.uniform(9, 13)),
            )
            v.target_lane_index = v.lane_index
            self.road.vehicles.append(v)

    def _lane_coords(self) -> tuple[int, float, float]:
        car = self.car
        lane = car.lane
        s, lat = lane.local_coordinates(car.position)
        return car.lane_index[2], s, lat

    def _on_road(self) -> bool:
        lane_id, _, lat = self._lane_coords()
        return abs(self.track.lane_offset(lane_id) + lat) <= self.track.road_half_width

    def _truth(self) -> dict:
        car = self.car
        lane_id, s, lat = self._lane_coords()
        on_road = abs(self.track.lane_offset(lane_id) + lat) <= self.track.road_half_width
        heading_error = float(wrap_to_pi(car.heading - car.lane.heading_at(s)))
        lane = self.track.lane_from_right(lane_id)
        # 0-d arrays, as gymnasium's Box spaces of shape () expect.
        truth = {
            "lane_index": np.array(lane, np.int64),
            "on_road": np.array(on_road, bool),
            "heading_error": np.array(heading_error, np.float32),
            "lateral_offset": np.array(self.track.lane_offset(lane_id) + lat, np.float32),
            "steering": np.array(self.steer, np.float32),
            "speed": np.array(car.speed * 3.6, np.float32),
            "off_road_event": np.array(self._was_on_road and not on_road, bool),
            "crash_event": np.array(car.crashed and not self._was_crashed, bool),
            "wrong_way": np.array(abs(heading_error) > np.pi / 2, bool),
            "in_designated_lane": np.array(on_road and lane == self.track.designated_lane, bool),
        }
        self._was_crashed = bool(car.crashed)
        return truth

    def _observe(self, truth: dict) -> np.ndarray:
        car = self.car
        others = [
            (v.position, v.heading, v.LENGTH, v.WIDTH) for v in self.road.vehicles if v is not car
        ]
        frame = self.screen.render(car.position, car.heading, others, (car.LENGTH, car.WIDTH))
        hud.draw_speed(frame, truth["speed"], self.layout)
        if truth["wrong_way"]:
            hud.draw_wrong_way(frame, self.layout)
        self._frame = frame
        return frame

    def config_dict(self) -> dict:
        return asdict(self.config)
