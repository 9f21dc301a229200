"""Instructors: stand-ins for the human. They may read truth; they produce only keys and labels.

Every instructor is a TorchRL-style policy for one (unbatched) env: ``instructor(td)`` writes
``action`` (one-hot over none/left/right) and, for labellers, ``label`` (+1 / -1).
"""

from steer_torchrl.instructors.corrections import Corrector
from steer_torchrl.instructors.labellers import (
    RewardLabeller,
    SafetyDriver,
    reward_label,
    safety_label,
)
from steer_torchrl.instructors.scripted import DriverConfig, ScriptedDriver

__all__ = [
    "Corrector",
    "DriverConfig",
    "RewardLabeller",
    "SafetyDriver",
    "ScriptedDriver",
    "reward_label",
    "safety_label",
]
