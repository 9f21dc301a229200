"""The ``device`` setting: where the networks run (``auto``, ``cpu`` or ``cuda``).

One setting for every stage that runs a network: the supervised stages' training
(:class:`~steer_torchrl.stages.fit.TrainConfig`), and stage 5's learner, batched R and acting
policy (:class:`~steer_torchrl.rl.RLConfig`); a recipe sets it once (``device=cuda``). The
env and the replay memory stay on the CPU (the game renders there); what crosses is moved
with non-blocking copies from pinned memory where a GPU is the target. Artifacts are always
saved from the CPU, so a network trained on a GPU loads anywhere.

Examples:
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> import torch
    >>> resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    True
"""

from __future__ import annotations

import torch
from torch import nn

from steer_torchrl.errors import UserError

__all__ = [
    "DEVICES",
    "DeviceError",
    "check_device",
    "module_device",
    "resolve_device",
    "to_device",
]

#: The values of the ``device`` setting (``cuda:N`` picks a GPU by index).
DEVICES = ("auto", "cpu", "cuda")


class DeviceError(UserError, ValueError):
    """A ``device`` this machine does not have, or a name that is not a device."""


def check_device(name: str) -> str:
    """``name`` if it is a ``device`` setting (``auto``, ``cpu``, ``cuda``, ``cuda:N``), else a
    :class:`DeviceError` naming the choices. Whether the machine has it is checked when used."""
    base, _, index = str(name).partition(":")
    if base not in DEVICES or (index and (base != "cuda" or not index.isdigit())):
        raise DeviceError(f"device must be one of {list(DEVICES)} (or cuda:N), got {name!r}")
    return str(name)


def resolve_device(name: str) -> torch.device:
    """The ``torch.device`` of a ``device`` setting: ``auto`` is the GPU where there is one.

    Raises:
        DeviceError: ``cuda`` asked for on a machine whose torch sees no GPU.
    """
    check_device(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(
            f"device={name} but this torch sees no GPU (torch {torch.__version__}, "
            f"torch.cuda.is_available() is False): use device=auto or device=cpu"
        )
    device = torch.device(name)
    if (
        device.type == "cuda"
        and device.index is not None
        and device.index >= torch.cuda.device_count()
    ):
        raise DeviceError(
            f"device={name} but this machine has {torch.cuda.device_count()} GPU(s): "
            "use device=cuda (the first) or a smaller index"
        )
    return device


def module_device(net: nn.Module, default: torch.device | None = None) -> torch.device:
    """The device of ``net``'s parameters (``default``, else the CPU, for one without any)."""
    for p in net.parameters():
        return p.device
    return default if default is not None else torch.device("cpu")


def to_device(td, device: torch.device):
    """``td`` (a tensor or TensorDict) on ``device``: as it is on its own device, otherwise a
    non-blocking copy, from pinned memory when ``device`` is a GPU."""
    if td.device == device:
        return td
    if device.type == "cuda":
        td = td.pin_memory()
    return td.to(device, non_blocking=True)
