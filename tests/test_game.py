"""The game behind the screen: tracks, HUD, key dynamics, off-road ground, truth."""

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import steer_torchrl.game  # noqa: F401  (registers the gymnasium ids)
from steer_torchrl.game import TRACK_SPECS, GameConfig, SteerGameEnv, build_track, env_id
from steer_torchrl.game.dynamics import (
    PEDAL_BRAKE,
    PEDAL_NONE,
    PEDAL_THROTTLE,
    STEER_NONE,
    STEER_RIGHT,
)
from steer_torchrl.game.hud import HudLayout, draw_speed, read_speed, read_wrong_way


@pytest.mark.parametrize("name", sorted(TRACK_SPECS))
def test_tracks_close_and_register(name):
    track = build_track(name)
    # The loop closes: the centreline ends where it began.
    assert np.linalg.norm(track.centerline[-1] - track.centerline[0]) < 1.5
    assert track.length > 600
    assert env_id(name) in gym.registry
    # Consecutive segments join: end of each lane = start of the same lane on the next segment.
    for e in range(len(track.edges)):
        for a, b in zip(track.lanes(e), track.lanes((e + 1) % len(track.edges))):
            assert np.linalg.norm(a.position(a.length, 0) - b.position(0, 0)) < 1e-6


def test_county_is_four_lanes_with_marks_and_circuits_have_no_inner_marks():
    county = build_track("county")
    assert county.n_lanes == 4 and county.designated_lane == 1
    assert county.spec.inner_marks
    radii = {round(s[1]) for s in county.spec.segments if s[0] in "RL"}
    assert len(radii) >= 3  # curves of several radii
    for name in ("imola", "nurburgring"):
        assert not TRACK_SPECS[name].inner_marks
    shapes = {tuple(TRACK_SPECS[n].segments) for n in ("imola", "nurburgring")}
    assert len(shapes) == 2


def test_designated_lane_is_second_from_the_right():
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    _, info = env.reset(seed=0)
    assert info["truth"]["lane_index"] == 1 and info["truth"]["in_designated_lane"]
    # Lane 1 from the right lies right of the centreline on a 4-lane road: +2 m.
    assert info["truth"]["lateral_offset"] == pytest.approx(2.0, abs=1e-4)
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=3))
    _, info = env.reset(seed=0)
    assert info["truth"]["lane_index"] == 3 and not info["truth"]["in_designated_lane"]


def test_hud_digits_read_back_at_several_screen_sizes():
    for h, w in ((288, 384), (768, 1024), (144, 192)):
        layout = HudLayout.for_screen(h, w)
        frame = np.full((h, w, 3), 92, np.uint8)
        for v in range(0, 160):
            draw_speed(frame, v, layout)
            assert read_speed(frame, layout) == v
        assert not read_wrong_way(frame, layout)


def test_keys_ramp_steering_and_release_recentres():
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    env.reset(seed=0)
    angles = []
    for _ in range(3):
        *_, info = env.step((STEER_RIGHT, PEDAL_NONE))
        angles.append(float(info["truth"]["steering"]))
    assert angles[0] > 0 and angles[1] > angles[0] and angles[2] > angles[1]
    *_, info = env.step((STEER_NONE, PEDAL_NONE))
    assert 0 <= info["truth"]["steering"] < angles[-1]


def test_latency_keeps_the_previous_key_pressed():
    fast = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    slow = SteerGameEnv(GameConfig(random_start=False, start_lane=1, latency_ms=70, sim_hz=100))
    fast.reset(seed=0)
    slow.reset(seed=0)
    a = fast.step((STEER_RIGHT, PEDAL_NONE))[-1]["truth"]["steering"]
    b = slow.step((STEER_RIGHT, PEDAL_NONE))[-1]["truth"]["steering"]
    # 70 ms of the 100 ms step still hold the previous key (none): less steering.
    assert slow.latency_substeps == 7  # exactly 70 ms: seven 10 ms physics steps
    assert 0 < b < a


def test_a_latency_that_is_not_whole_physics_steps_is_refused():
    # 70 ms at 50 Hz physics would round to 80 ms: say so instead of running another latency.
    with pytest.raises(ValueError, match="latency_ms=70.*sim_hz=100"):
        GameConfig(latency_ms=70)
    with pytest.raises(ValueError, match="sim_hz=55"):
        GameConfig(sim_hz=55)
    assert GameConfig(latency_ms=60).latency_ms == 60  # three 20 ms steps


def test_throttle_brake_and_off_road_ground_stops_the_car():
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1, start_speed_kmh=30))
    env.reset(seed=0)
    v0 = env.step((STEER_NONE, PEDAL_THROTTLE))[-1]["truth"]["speed"]
    v1 = env.step((STEER_NONE, PEDAL_THROTTLE))[-1]["truth"]["speed"]
    v2 = env.step((STEER_NONE, PEDAL_BRAKE))[-1]["truth"]["speed"]
    assert v1 > v0 > 30 and v2 < v1
    # Hold right with full throttle: the car leaves the road, and the ground stops it anyway.
    events, speeds, on_road = 0, [], []
    for _ in range(200):
        obs, *_, info = env.step((STEER_RIGHT if len(speeds) < 15 else STEER_NONE, PEDAL_THROTTLE))
        events += int(info["truth"]["off_road_event"])
        speeds.append(float(info["truth"]["speed"]))
        on_road.append(bool(info["truth"]["on_road"]))
    assert events >= 1 and not on_road[-1]
    assert speeds[-1] == 0.0
    assert read_speed(obs) == 0  # and it shows on the speedometer


def test_wrong_way_banner_and_truth():
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1, start_heading_deg=180))
    obs, info = env.reset(seed=0)
    assert info["truth"]["wrong_way"]
    assert read_wrong_way(obs)
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    obs, info = env.reset(seed=0)
    assert not info["truth"]["wrong_way"] and not read_wrong_way(obs)


def test_traffic_option_adds_vehicles_that_can_crash():
    env = SteerGameEnv(GameConfig(traffic=3, random_start=False, start_lane=1))
    env.reset(seed=0)
    assert len(env.road.vehicles) == 4
    # Put a stopped car right ahead in our lane: driving on, we hit it.
    other = env.road.vehicles[1]
    other.position = env.car.position + 12 * np.array(
        [np.cos(env.car.heading), np.sin(env.car.heading)]
    )
    other.heading, other.speed, other.target_speed = env.car.heading, 0.0, 0.0
    crashed = False
    for _ in range(40):
        *_, info = env.step((STEER_NONE, PEDAL_THROTTLE))
        crashed |= bool(info["truth"]["crash_event"])
    assert crashed


def test_gymnasium_observation_is_the_screen_and_truth_is_in_info():
    # A gymnasium learner (SB3, say) gets pixels only: the first rule, outside TorchRL too.
    env = gym.make(env_id("imola"))
    obs, info = env.reset(seed=3)
    assert env.observation_space == gym.spaces.Box(0, 255, (288, 384, 3), np.uint8)
    assert obs.shape == (288, 384, 3) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert read_speed(obs) == 50  # the HUD is on the screen
    truth_space = env.unwrapped.truth_space
    for out in (info, env.step([STEER_NONE, PEDAL_NONE])[-1]):
        assert set(out["truth"]) == set(steer_torchrl.game.TRUTH_KEYS) == set(truth_space)
        assert truth_space.contains(out["truth"])


@pytest.mark.parametrize("name", sorted(TRACK_SPECS))
def test_gymnasium_check_env_passes_without_warnings(name):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id(name))  # with its spec, so check_env also tries the render modes
        env.reset(seed=0)  # gymnasium.make's passive checker looks at the first reset and step
        env.step(env.action_space.sample())
        check_env(env.unwrapped)
    # Infinite bounds (the truth's, when it sat in the observation) would warn here.
    assert [str(w.message) for w in caught] == []


_FRESH = """
import gymnasium as gym
try:
    gym.make("steer_torchrl/county-v0")
except gym.error.NamespaceNotFound:
    print("not registered")
env = gym.make("steer_torchrl.game:steer_torchrl/county-v0")
obs, info = env.reset(seed=0)
print(env.spec.id, obs.shape, sorted(info["truth"])[0])
import steer_torchrl.game
print(gym.make("steer_torchrl/nurburgring-v0").spec.id)
"""


def test_fresh_interpreter_registers_the_ids_by_import_or_module_prefix():
    # What docs/game.md tells a gymnasium user: nothing is registered until steer_torchrl.game
    # is imported, and "steer_torchrl.game:<id>" makes gymnasium import it.
    env = {**os.environ, "SDL_VIDEODRIVER": "offscreen"}
    out = subprocess.run(
        [sys.executable, "-c", _FRESH], capture_output=True, text=True, env=env, check=True
    ).stdout.splitlines()
    assert out == [
        "not registered",
        "steer_torchrl/county-v0 (288, 384, 3) crash_event",
        "steer_torchrl/nurburgring-v0",
    ]
