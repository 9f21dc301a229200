"""Benchmark: frames per second of ``make_env`` against the raw game in the same run.

Baselines, each stepped with the same scripted keys on the same track:

* ``highway-env``: highway-env's own ``AbstractEnv`` on our track's road network, with its
  own renderer (``render_mode="rgb_array"``) and default Kinematics observation: what a user
  gets from "raw highway-env step+render".
* ``game``: our gymnasium game (``SteerGameEnv``) stepped directly: the floor any wrapper
  adds to.
* ``make_env``: the TorchRL env (GymWrapper + CruiseControl + RestartDetector), stepped
  with ``step_and_maybe_reset`` as a collector does; ``make_env+input`` adds the network
  input chain (Preprocess, SpeedIndicatorMask, FramePair).

Each is timed ``--repeats`` times, interleaved, and the medians are reported with the ratio
to the baselines (the machine is shared; only same-run ratios mean anything).

Usage:
    python tools/bench_env.py --steps 500 --repeats 5 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says

import numpy as np  # noqa: E402
import torch  # noqa: E402
from highway_env.envs.common.abstract import AbstractEnv  # noqa: E402
from highway_env.road.road import Road  # noqa: E402

from steer_torchrl.envs import make_env  # noqa: E402
from steer_torchrl.game import GameConfig, SteerGameEnv, build_track  # noqa: E402


class HighwayEnvTrack(AbstractEnv):
    """highway-env's own env on one of our tracks (its renderer, its observation)."""

    track_name = "county"

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
                "simulation_frequency": 50,
                "policy_frequency": 10,
                "screen_width": 384,
                "screen_height": 288,
                "centering_position": [0.5, 0.7],
                "scaling": 4.0,
            }
        )
        return config

    def _reset(self) -> None:
        track = build_track(self.track_name)
        self.road = Road(network=track.network, np_random=self.np_random, record_history=False)
        lane = track.lanes(0)[2]
        car = self.action_type.vehicle_class(
            self.road, lane.position(10, 0), lane.heading_at(10), 13.9
        )
        self.road.vehicles.append(car)
        self.vehicle = car

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False


def time_highway_env(steps: int) -> float:
    env = HighwayEnvTrack(render_mode="rgb_array")
    env.reset(seed=0)
    t0 = time.perf_counter()
    for i in range(steps):
        env.step(np.array([0.0, 0.05 * np.sin(i / 10)], np.float32))
        env.render()
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def time_game(steps: int) -> float:
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    env.reset(seed=0)
    t0 = time.perf_counter()
    for i in range(steps):
        env.step(((i // 10) % 3 if i % 20 < 6 else 0, 0))
    return steps / (time.perf_counter() - t0)


def time_make_env(steps: int, network_input: bool) -> float:
    env = make_env(game=GameConfig(random_start=False, start_lane=1), network_input=network_input)
    td = env.reset()
    keys = torch.eye(3, dtype=torch.long)
    t0 = time.perf_counter()
    for i in range(steps):
        td["action"] = keys[(i // 10) % 3 if i % 20 < 6 else 0]
        _, td = env.step_and_maybe_reset(td)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=500, help="steps per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per variant (median)")
    parser.add_argument("--json", type=str, default=None, help="write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    variants = {
        "highway-env": lambda: time_highway_env(args.steps),
        "game": lambda: time_game(args.steps),
        "make_env": lambda: time_make_env(args.steps, False),
        "make_env+input": lambda: time_make_env(args.steps, True),
    }
    fps: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():
            fps[name].append(fn())
    med = {k: statistics.median(v) for k, v in fps.items()}
    print(f"{'variant':<16} {'median fps':>11} {'vs highway-env':>15} {'vs game':>8}")
    for k, v in med.items():
        print(f"{k:<16} {v:11.1f} {v / med['highway-env']:15.2f} {v / med['game']:8.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"steps": args.steps, "repeats": args.repeats, "fps": fps, "median": med},
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
