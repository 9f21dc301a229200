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
"""

from steer_torchrl.transforms.cruise_control import HUD_SPEED_KEY, CruiseControl
from steer_torchrl.transforms.frame_pair import FramePair, pair_indices
from steer_torchrl.transforms.preprocess import Preprocess
from steer_torchrl.transforms.restart_detector import (
    RESTART_NONE,
    RESTART_STUCK,
    RESTART_WRONG_WAY,
    RestartDetector,
)
from steer_torchrl.transforms.speed_indicator_mask import SpeedIndicatorMask

__all__ = [
    "CruiseControl",
    "FramePair",
    "HUD_SPEED_KEY",
    "Preprocess",
    "RESTART_NONE",
    "RESTART_STUCK",
    "RESTART_WRONG_WAY",
    "RestartDetector",
    "SpeedIndicatorMask",
    "pair_indices",
]

# RL stage (issue 5): LearnedReward reads ``observation``, writes ``("next", "reward")`` = R(s_t);
# SafetyArbiter reads ``observation``, writes ``("safety", "score" | "takeover")``, inv ``action``.
from steer_torchrl.transforms.learned_reward import LearnedReward  # noqa: E402
from steer_torchrl.transforms.safety_arbiter import SafetyArbiter  # noqa: E402

__all__ += ["LearnedReward", "SafetyArbiter"]
