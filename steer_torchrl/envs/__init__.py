"""The TorchRL environment: the game's screen in, steering keys out."""

from steer_torchrl.envs.make_env import (
    EnvConfig,
    TruthReader,
    game_env,
    make_env,
    network_input_transforms,
)

__all__ = ["EnvConfig", "TruthReader", "game_env", "make_env", "network_input_transforms"]
