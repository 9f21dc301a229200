"""Scripted instructors: stand-ins for the human, allowed to read truth, producing only keys.

A human driver knows where the car is on the road and how the keys feel; the scripted driver
reads the same from truth (lateral offset, heading error, the wheel angle its keys produced)
and picks, each decision, the key whose effect on the wheel comes closest to a PD steering
target. Inconsistency, as in any human demonstration, comes from key noise and a reaction
delay.

Examples:
    >>> from steer_torchrl.envs import make_env
    >>> from steer_torchrl.instructors import ScriptedDriver
    >>> env = make_env()
    >>> driver = ScriptedDriver(env, seed=0)
    >>> rollout = env.rollout(50, driver)
    >>> bool(rollout["next", "truth", "on_road"].all())
    True
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from steer_torchrl.game.dynamics import STEER_LEFT, STEER_NONE, STEER_RIGHT, KeyDynamics
from steer_torchrl.game.tracks import TRACK_SPECS

__all__ = ["DriverConfig", "ScriptedDriver"]


@dataclass
class DriverConfig:
    """How the scripted driver steers.

    Attributes:
        target_lane: lane to hold, from the right (the paper's designated lane is 1); ``None``
            drives a wandering "racing" line across the whole road, ignoring lane marks.
        k_offset: steering per metre of lateral error [rad/m].
        k_heading: steering per radian of heading error.
        wander_std: spread of the racing line's target offset, as a fraction of the road half
            width it may use.
        wander_tau: correlation time of the racing line in decisions.
        key_noise: probability of pressing a random key instead.
        reaction_delay: decisions between seeing the state and pressing the key.
        burst_prob: probability per decision of a lapse: holding one random steering key for
            ``burst_len`` decisions. The recovery that follows is what an imitator needs to
            see: demonstrations that never leave the centre line teach nothing about coming
            back to it (the covariate shift of behavioural cloning). Not acted on yet:
            ``act`` never starts a lapse, so the setting changes nothing (DAgger's ``lapses``
            does act).
        burst_len: (min, max) decisions of a lapse (not acted on yet, as ``burst_prob``).
    """

    target_lane: int | None = None
    k_offset: float = 0.04
    k_heading: float = 0.7
    wander_std: float = 0.6
    wander_tau: float = 60.0
    key_noise: float = 0.0
    reaction_delay: int = 0
    burst_prob: float = 0.0
    burst_len: tuple[int, int] = (3, 8)


class ScriptedDriver:
    """A truth-reading driver usable as a TorchRL policy: ``driver(td)`` writes ``action``.

    Args:
        env: the env it drives (for the track's geometry and the key dynamics), or ``None``
            with ``track`` given.
        config: a :class:`DriverConfig`; keyword arguments override its fields.
        seed: seeds the noise and the racing line.
        track: the track name when no env is given.
        keys: the key dynamics when no env is given.
    """

    def __init__(
        self,
        env=None,
        config: DriverConfig | None = None,
        seed: int = 0,
        track=None,
        keys=None,
        **kwargs,
    ):
        self.config = config or DriverConfig()
        for k, v in kwargs.items():
            if not hasattr(self.config, k):
                raise TypeError(f"unknown driver setting {k!r}")
            setattr(self.config, k, v)
        game = _game_of(env)
        name = game.config.track if game is not None else track
        self.keys: KeyDynamics = game.config.keys if game is not None else (keys or KeyDynamics())
        self.dt = 1.0 / (game.config.decision_hz if game is not None else 10.0)
        spec = TRACK_SPECS[name]
        self.half_width = spec.n_lanes * spec.lane_width / 2
        self.lane_width, self.n_lanes = spec.lane_width, spec.n_lanes
        self.rng = np.random.default_rng(seed)
        self._wander = 0.0
        self._queue: deque = deque()
        self._burst, self._burst_key = 0, STEER_NONE

    def reset(self) -> None:
        self._wander = 0.0
        self._queue.clear()
        self._burst = 0

    def target_offset(self) -> float:
        """The lateral offset (m from the centreline, positive right) the driver aims for."""
        c = self.config
        if c.target_lane is not None:
            lane_id = self.n_lanes - 1 - c.target_lane
            return (lane_id - (self.n_lanes - 1) / 2) * self.lane_width
        a = np.exp(-1.0 / c.wander_tau)
        self._wander = a * self._wander + np.sqrt(1 - a * a) * self.rng.normal()
        usable = max(0.0, self.half_width - 2.5)  # the car is 2 m wide; keep a margin
        return float(np.clip(self._wander * c.wander_std * usable, -usable, usable))

    def steer_key(self, offset: float, heading_error: float, steering: float) -> int:
        """The key whose effect on the wheel comes closest to the PD target."""
        c = self.config
        target = -c.k_offset * (offset - self.target_offset()) - c.k_heading * heading_error
        target = float(np.clip(target, -self.keys.max_steer, self.keys.max_steer))
        outcomes = [
            self.keys.steer_update(steering, k, self.dt)
            for k in (STEER_NONE, STEER_LEFT, STEER_RIGHT)
        ]
        key = int(np.argmin([abs(o - target) for o in outcomes]))
        if c.key_noise and self.rng.random() < c.key_noise:
            key = int(self.rng.integers(3))
        return key

    def act(self, truth) -> int:
        """The key to press given the truth of the current state (a mapping of scalars)."""
        key = self.steer_key(
            float(truth["lateral_offset"]), float(truth["heading_error"]), float(truth["steering"])
        )
        self._queue.append(key)
        return (
            self._queue.popleft() if len(self._queue) > self.config.reaction_delay else STEER_NONE
        )

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError("ScriptedDriver drives one env: use it on an unbatched env")
        if tensordict.get("is_init", torch.zeros(1, dtype=torch.bool)).any():
            self.reset()
        key = self.act(tensordict.get("truth"))
        tensordict.set("action", torch.nn.functional.one_hot(torch.tensor(key), 3))
        return tensordict


def _game_of(env):
    """The SteerGameEnv under a TorchRL env (or None)."""
    if env is None:
        return None
    base = getattr(env, "base_env", env)
    return getattr(base, "_env", None)
