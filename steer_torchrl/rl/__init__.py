"""Stage 5, double DQN on the learned reward with the safety module, one module per job:

* :mod:`~steer_torchrl.rl.arms`: the arms table :data:`ARMS`;
* :mod:`~steer_torchrl.rl.config`: :class:`RLConfig`;
* :mod:`~steer_torchrl.rl.agent`: :class:`SafeAgent`, who presses the keys (Q, S, P);
* :mod:`~steer_torchrl.rl.env`: :func:`make_rl_env`, the live env with the network input;
* :mod:`~steer_torchrl.rl.collectors`: TorchRL's collectors, in-process, processes or Ray;
* :mod:`~steer_torchrl.rl.replay`: the replay memory of frame streams;
* :mod:`~steer_torchrl.rl.loss`: the paper's double-DQN loss, the margin, the restart penalty;
* :mod:`~steer_torchrl.rl.metrics`: ``metrics.csv``'s rows and the curves;
* :mod:`~steer_torchrl.rl.loop`: :func:`rl`, the training loop, resumable;
* :mod:`~steer_torchrl.rl.parallel`: :func:`run_arms`, several arms side by side;
* :mod:`~steer_torchrl.rl.trainer`: the same stage as a TorchRL ``Trainer``;
* ``steer-torchrl rl`` (:func:`steer_torchrl.cli.rl_parser`): stage 5 alone from the command
  line.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public names and the module each lives in (loaded on first use: ``steer_torchrl.rl.arms``
#: stays cheap to import, the rest brings torch and TorchRL).
_WHERE = {
    "ARMS": "arms",
    "Arm": "arms",
    "RESTART_MODES": "config",
    "RLConfig": "config",
    "SafeAgent": "agent",
    "set_policy_evaluation": "agent",
    "make_rl_env": "env",
    "rl": "loop",
    "run_arms": "parallel",
    "make_learner": "loss",
    "margin_loss": "loss",
    "restart_penalty": "loss",
    "takeover_cost": "loss",
    "batch_sums": "metrics",
    "epoch_row": "metrics",
    "plot_rl_curves": "metrics",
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
