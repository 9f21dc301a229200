"""The agent's side of the screen: TorchRL transforms, each usable alone in any pipeline.

=====================  ===========================  ===========================================
transform              reads                        writes
=====================  ===========================  ===========================================
CruiseControl          ``pixels``; inv ``action``   ``("hud", "speed")``; inv game ``action``
RestartDetector        ``pixels``                   ``truncated``, ``done``, ``restart_reason``
Preprocess             ``pixels``                   ``observation`` (3x144x192, [0, 1])
SpeedIndicatorMask     ``observation``              ``observation``
FramePair              ``observation``              ``observation`` (6x144x192)
=====================  ===========================  ===========================================

Each transform has a config beside it (``CruiseControlConfig``, ...): TorchRL config-store
entries ``transform/steer_<name>`` once :func:`steer_torchrl.torchrl_configs.register` has run.
"""

from steer_torchrl.transforms.cruise_control import (
    HUD_SPEED_KEY,
    CruiseControl,
    CruiseControlConfig,
)
from steer_torchrl.transforms.frame_pair import (
    FramePair,
    FramePairConfig,
    earlier_frame,
    pair_indices,
)
from steer_torchrl.transforms.preprocess import Preprocess, PreprocessConfig
from steer_torchrl.transforms.restart_detector import (
    RESTART_NONE,
    RESTART_STUCK,
    RESTART_WRONG_WAY,
    RestartDetector,
    RestartDetectorConfig,
)
from steer_torchrl.transforms.speed_indicator_mask import (
    SpeedIndicatorMask,
    SpeedIndicatorMaskConfig,
)

__all__ = [
    "CruiseControl",
    "CruiseControlConfig",
    "FramePair",
    "FramePairConfig",
    "HUD_SPEED_KEY",
    "Preprocess",
    "PreprocessConfig",
    "RESTART_NONE",
    "RESTART_STUCK",
    "RESTART_WRONG_WAY",
    "RestartDetector",
    "RestartDetectorConfig",
    "SpeedIndicatorMask",
    "SpeedIndicatorMaskConfig",
    "earlier_frame",
    "pair_indices",
]

# Stage 5, RL: LearnedReward reads ``observation``, writes ``("next", "reward")`` = R(s_t);
# SafetyArbiter reads ``observation``, writes ``("safety", "score" | "takeover")``, inv ``action``.
from steer_torchrl.transforms.learned_reward import LearnedReward, LearnedRewardConfig  # noqa: E402
from steer_torchrl.transforms.safety_arbiter import SafetyArbiter, SafetyArbiterConfig  # noqa: E402

__all__ += ["LearnedReward", "LearnedRewardConfig", "SafetyArbiter", "SafetyArbiterConfig"]
