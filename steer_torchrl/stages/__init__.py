"""The paper's stages, one file each: each a function of (config, inputs) -> artifact + metrics."""

from steer_torchrl.stages.fit import TrainConfig
from steer_torchrl.stages.imitation import ImitationConfig, imitation
from steer_torchrl.stages.reward_induction import RewardConfig, reward_induction
from steer_torchrl.stages.safety import SafetyConfig, safety
from steer_torchrl.stages.unsupervised import UnsupervisedConfig, unsupervised

__all__ = [
    "ImitationConfig",
    "RewardConfig",
    "SafetyConfig",
    "TrainConfig",
    "UnsupervisedConfig",
    "imitation",
    "reward_induction",
    "safety",
    "unsupervised",
]
