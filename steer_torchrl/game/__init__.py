"""The game behind the screen: highway-env tracks, a HUD, keyboard dynamics and truth.

Importing this package registers one gymnasium environment per track,
``steer_torchrl/<track>-v0`` (``county``, ``imola``, ``nurburgring``). Until it is imported,
``gymnasium.make("steer_torchrl/county-v0")`` raises ``NamespaceNotFound``; so import it
first, or spell the id with its module prefix, ``"steer_torchrl.game:steer_torchrl/county-v0"``,
and gymnasium imports it itself. The observation is the screen alone (uint8 HxWx3); the truth
is in ``info["truth"]`` (see :mod:`steer_torchrl.game.env`). Nothing here imports TorchRL: the
game knows nothing of the learner.

Examples:
    >>> import gymnasium as gym
    >>> env = gym.make("steer_torchrl.game:steer_torchrl/county-v0")
    >>> obs, info = env.reset(seed=0)
    >>> env.observation_space
    Box(0, 255, (288, 384, 3), uint8)
    >>> bool(info["truth"]["on_road"])
    True
"""

from __future__ import annotations

import gymnasium as gym

from steer_torchrl.game.dynamics import PEDAL_KEYS, STEER_KEYS, KeyDynamics
from steer_torchrl.game.env import TRUTH_KEYS, GameConfig, SteerGameEnv
from steer_torchrl.game.hud import HudLayout, read_speed, read_wrong_way
from steer_torchrl.game.tracks import TRACK_SPECS, Track, build_track

__all__ = [
    "GameConfig",
    "HudLayout",
    "KeyDynamics",
    "PEDAL_KEYS",
    "STEER_KEYS",
    "SteerGameEnv",
    "TRACK_SPECS",
    "TRUTH_KEYS",
    "Track",
    "build_track",
    "env_id",
    "read_speed",
    "read_wrong_way",
]


def env_id(track: str) -> str:
    """The gymnasium id of a track's game, e.g. ``steer_torchrl/county-v0``."""
    return f"steer_torchrl/{track}-v0"


for _name in TRACK_SPECS:
    if env_id(_name) not in gym.registry:
        gym.register(
            id=env_id(_name),
            entry_point="steer_torchrl.game.env:SteerGameEnv",
            kwargs={"track": _name},
        )
