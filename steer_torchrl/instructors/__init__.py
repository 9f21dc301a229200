"""Instructors: stand-ins for the human. They may read truth; they produce only keys and labels.

Every instructor is a TorchRL-style policy for one (unbatched) env: ``instructor(td)`` writes
``action`` (one-hot over none/left/right) and, for labellers, ``label`` (+1 / -1). The kinds of
instructor a recipe names are in :mod:`~steer_torchrl.instructors.kinds`.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public names and the module each lives in (loaded on first use:
#: ``steer_torchrl.instructors.kinds`` stays cheap to import, the rest brings the game).
_WHERE = {
    "Corrector": "corrections",
    "DriverConfig": "scripted",
    "INSTRUCTORS": "kinds",
    "RewardLabeller": "labellers",
    "SafetyDriver": "labellers",
    "ScriptedDriver": "scripted",
    "by_a_person": "kinds",
    "reward_label": "labellers",
    "safety_label": "labellers",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
