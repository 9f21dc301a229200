"""Stage 5's arms, one table: what each starts from, whether the safety module drives, its label.

A module of its own, importing nothing heavy, so that tables and tools read it cheaply.
"""

from __future__ import annotations

import dataclasses

__all__ = ["ARMS", "Arm"]


@dataclasses.dataclass(frozen=True)
class Arm:
    """One of stage 5's arms (the paper's curves).

    Attributes:
        init: how Q starts: ``"random"``, or ``"policy"`` (IL initialisation: P's layers, a
            fresh head, then policy evaluation while P drives).
        safety: whether the safety module drives beside Q (P takes over where S is low).
        label: its name in tables and plots.
    """

    init: str
    safety: bool
    label: str


#: The arms, by name: the one table that the recipes' default, the stage, the report and the
#: tools read (a new arm is a row here).
ARMS: dict[str, Arm] = {
    "random": Arm(init="random", safety=False, label="Random"),
    "il": Arm(init="policy", safety=False, label="IL"),
    "il_safety": Arm(init="policy", safety=True, label="IL + Safety"),
    "random_safety": Arm(init="random", safety=True, label="Random + Safety"),
}
