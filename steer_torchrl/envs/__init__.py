"""The TorchRL environment: the game's screen in, steering keys out."""

from steer_torchrl.envs.make_env import EnvConfig, make_env, network_input_transforms

__all__ = ["EnvConfig", "make_env", "network_input_transforms"]
