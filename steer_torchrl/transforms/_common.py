"""Shared pieces of the project's transforms."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms.utils import _get_reset, _set_missing_tolerance

__all__ = ["ResetCallsCall", "reset_mask"]


class ResetCallsCall:
    """Mixin: a stateless observation transform also transforms the reset observation.

    TorchRL's ``Transform._reset`` is a no-op by default; observation transforms such as
    ``ToTensorImage`` override it to call ``_call`` on the reset data, and so do ours.
    """

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)


def reset_mask(
    transform, tensordict: TensorDictBase | None, batch_size: torch.Size
) -> torch.Tensor:
    """The partial-reset mask (shape ``batch_size``) of a reset call, all True if none given."""
    if tensordict is None:
        return torch.ones(batch_size, dtype=torch.bool)
    parent = transform.parent
    key = parent.reset_keys[0] if parent is not None and parent.reset_keys else "_reset"
    mask = _get_reset(key, tensordict)
    return (
        mask.reshape(batch_size) if mask.numel() == batch_size.numel() else mask.expand(batch_size)
    )
