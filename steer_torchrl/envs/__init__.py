"""The TorchRL environment: the game's screen in, steering keys out."""

from steer_torchrl.envs.make_env import (
    EnvConfig,
    SteerGameEnvConfig,
    TruthReader,
    game_env,
    make_env,
    network_input_transforms,
    observation_transforms,
    steer_game_env,
)

__all__ = [
    "EnvConfig",
    "SteerGameEnvConfig",
    "TruthReader",
    "game_env",
    "make_env",
    "network_input_transforms",
    "observation_transforms",
    "steer_game_env",
]
