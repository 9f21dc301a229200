"""The weak-supervision instructors: the reward labeller and the safety driver (paper 4, 5.1).

Both are TorchRL-style policies over an unbatched env: ``instructor(td)`` writes ``action``
(one-hot over none/left/right) and ``label`` (+1 good / -1 bad), reading truth as a human
would read the scene.

Examples:
    >>> from steer_torchrl.envs import make_env
    >>> from steer_torchrl.instructors import SafetyDriver
    >>> env = make_env()
    >>> rollout = env.rollout(20, SafetyDriver(env, seed=0))
    >>> sorted(set(rollout["label"].tolist())) in ([1], [-1, 1])
    True
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from steer_torchrl.instructors.scripted import DriverConfig, ScriptedDriver

__all__ = ["RewardLabeller", "SafetyDriver", "reward_label", "safety_label"]


def reward_label(truth) -> int:
    """The paper's lane reward: +1 in the designated lane (second from the right), -1 elsewhere."""
    return 1 if bool(truth["in_designated_lane"]) else -1


def safety_label(truth) -> int:
    """The paper's safety label: +1 on the road facing the right way, -1 otherwise."""
    return 1 if bool(truth["on_road"]) and not bool(truth["wrong_way"]) else -1


def _one_hot(key: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.tensor(int(key)), 3)


class RewardLabeller:
    """Watch a policy drive and label every state +1 in the designated lane, -1 elsewhere.

    The paper's instructor labelled states "while observing the agent operating ... using the
    initial IL policy". So that other lanes get visited, the watched policy is perturbed:
    with probability ``explore`` per decision a random key is held for ``explore_hold``
    decisions (lane changes happen; a plain epsilon would only jitter).

    Args:
        env: the env being driven.
        policy: the driving policy, a callable ``td -> td`` writing ``action`` (e.g. the
            imitation policy's TensorDictModule). ``None`` uses a scripted driver whose
            racing line wanders across all lanes.
        explore: probability per decision of starting a random-key burst.
        explore_hold: decisions a burst lasts.
        label_noise: probability of a wrong label (a tired human).
        seed: seeds exploration and noise.
    """

    def __init__(
        self,
        env,
        policy=None,
        explore: float = 0.03,
        explore_hold: int = 4,
        label_noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.policy = policy if policy is not None else ScriptedDriver(env, seed=seed)
        self.explore, self.explore_hold, self.label_noise = explore, explore_hold, label_noise
        self.rng = np.random.default_rng(seed + 1)
        self._burst, self._burst_key = 0, 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        if self._burst == 0 and self.rng.random() < self.explore:
            self._burst, self._burst_key = self.explore_hold, int(self.rng.integers(1, 3))
        if self._burst > 0:
            self._burst -= 1
            tensordict.set("action", _one_hot(self._burst_key).to(tensordict.get("action").dtype))
        label = reward_label(tensordict.get("truth"))
        if self.label_noise and self.rng.random() < self.label_noise:
            label = -label
        tensordict.set("label", torch.tensor(label))
        return tensordict


class SafetyDriver:
    """Alternate deliberate edge conditions with safe driving, labelling safety (paper 5.1).

    "A human instructor drove the car while intentionally alternating between edge
    conditions (i.e., driving on, or even outside road boundaries) and safe driving." The
    driver cycles through phases: safe driving on a wandering line; aiming at a point on or
    beyond a road edge; and, now and then, turning the car around. RestartDetector ends the
    episodes it gets stuck in or turned around, as the game would be restarted.

    Args:
        env: the env being driven.
        safe_seconds: (min, max) duration of a safe phase.
        edge_seconds: (min, max) duration of an edge phase.
        beyond_m: (min, max) metres beyond the road edge an edge phase aims at (negative
            values aim just inside the edge).
        turn_around: probability that an edge phase is a turn-around instead.
        seed: seeds the schedule.
    """

    def __init__(
        self,
        env,
        safe_seconds: tuple[float, float] = (3.0, 8.0),
        edge_seconds: tuple[float, float] = (1.5, 4.0),
        beyond_m: tuple[float, float] = (-1.0, 5.0),
        turn_around: float = 0.15,
        seed: int = 0,
    ) -> None:
        self.driver = ScriptedDriver(env, DriverConfig(), seed=seed)
        self.hz = 1.0 / self.driver.dt
        self.safe_seconds, self.edge_seconds = safe_seconds, edge_seconds
        self.beyond_m, self.turn_around = beyond_m, turn_around
        self.rng = np.random.default_rng(seed + 2)
        self._new_phase("safe")

    def _new_phase(self, phase: str) -> None:
        lo, hi = self.safe_seconds if phase == "safe" else self.edge_seconds
        self.phase, self.left = phase, int(self.rng.uniform(lo, hi) * self.hz)
        if phase == "edge":
            side = self.rng.choice([-1.0, 1.0])
            self.edge_target = side * (self.driver.half_width + self.rng.uniform(*self.beyond_m))
            self.turn_key = int(self.rng.integers(1, 3))
            if self.rng.random() < self.turn_around:
                self.phase = "turn"

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.get("is_init", torch.zeros(1, dtype=torch.bool)).any():
            self.driver.reset()
            self._new_phase("safe")
        truth = tensordict.get("truth")
        if self.phase == "turn":
            key = self.turn_key  # hold one key: the car spins off the line and turns around
        elif self.phase == "edge":
            target = self.edge_target
            key = self.driver.steer_key(
                float(truth["lateral_offset"]) - target,
                float(truth["heading_error"]),
                float(truth["steering"]),
            )
        else:
            key = self.driver.act(truth)
        self.left -= 1
        if self.left <= 0:
            self._new_phase("edge" if self.phase == "safe" else "safe")
        tensordict.set("action", _one_hot(key))
        tensordict.set("label", torch.tensor(safety_label(truth)))
        return tensordict
