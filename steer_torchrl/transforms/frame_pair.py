"""FramePair: the observation is the frame now and the frame 0.5 s ago (paper section 6)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import ObservationTransform

from steer_torchrl.transforms._common import reset_mask

__all__ = ["FramePair", "FramePairConfig", "earlier_frame", "pair_indices"]


def earlier_frame(t: torch.Tensor, episode_start: torch.Tensor, gap: int) -> torch.Tensor:
    """The pairing rule: frame ``t``'s partner is ``max(t - gap, start of t's episode)``.

    The one rule every path pairs by: :class:`FramePair` online (its ring, filled with an
    episode's first frame at a reset, holds exactly this frame), :func:`pair_indices` for a
    recorded dataset, and the replay memory's sampler
    (:class:`~steer_torchrl.rl.replay.FramePairSampler`) for the stored stream.

    Examples:
        >>> import torch
        >>> earlier_frame(torch.tensor([3, 7, 9]), torch.tensor([0, 5, 5]), gap=5).tolist()
        [0, 5, 5]
    """
    return torch.maximum(t - gap, episode_start)


def pair_indices(is_init: torch.Tensor, gap: int) -> torch.Tensor:
    """For a time-ordered sequence, the index of the frame ``gap`` steps earlier in its episode.

    Args:
        is_init: bool ``[T]``, True at each episode's first step (TorchRL's convention).
        gap: the distance in steps.

    Returns:
        int64 ``[T]``: ``max(t - gap, start of t's episode)``.

    Examples:
        >>> import torch
        >>> is_init = torch.tensor([True, False, False, False, True, False, False])
        >>> pair_indices(is_init, gap=2).tolist()  # a new episode starts at step 4
        [0, 0, 0, 1, 4, 4, 4]
    """
    t = torch.arange(is_init.shape[0], device=is_init.device)
    starts = torch.where(is_init, t, torch.zeros_like(t))
    starts = torch.cummax(starts, dim=0).values
    return earlier_frame(t, starts, gap)


class FramePair(ObservationTransform):
    """Stack the frames at ``t`` and ``t - gap`` on the channel dimension.

    The paper's input "consisted of two sequential images with a 0.5-second gap between them",
    sampled every 0.1 s: ``gap=5`` decisions. Channels ``0:C`` hold the frame at ``t`` and
    ``C:2C`` the frame at ``t - gap``. After a reset the first frame stands in for the missing
    history. Unlike TorchRL's ``CatFrames`` (which keeps every frame of the window), only the
    two ends reach the network.

    In an env, the transform keeps a ring of the last ``gap + 1`` frames per env. Offline
    (a dataset or a replay-buffer sample ordered in time, ``forward``), it looks the earlier
    frame up within each episode, using ``is_init``.

    Keys: reads ``frame`` (``[..., C, h, w]``), writes ``observation``
    (``[..., 2C, h, w]``, the frame's dtype: uint8 from :class:`Preprocess`). ``frame`` is
    kept: the replay memory stores it, once a screen.

    Args:
        gap: steps between the two frames.
        in_keys: default ``["frame"]``.
        out_keys: default ``["observation"]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.transforms import FramePair
        >>> frames = torch.arange(8, dtype=torch.uint8).view(8, 1, 1, 1).expand(8, 3, 2, 2)
        >>> is_init = torch.zeros(8, dtype=torch.bool); is_init[0] = True
        >>> out = FramePair(gap=5)(TensorDict(frame=frames, is_init=is_init, batch_size=[8]))
        >>> out["observation"][:, 3, 0, 0].tolist()  # the earlier frame of each pair
        [0, 0, 0, 0, 0, 0, 1, 2]
    """

    def __init__(
        self,
        gap: int = 5,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        in_keys = ["frame"] if in_keys is None else list(in_keys)
        out_keys = ["observation"] if out_keys is None else list(out_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.gap = int(gap)
        self._buffers: dict[int, torch.Tensor] = {}
        self._pos = 0  # the ring slot of the latest frame

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        bs = tensordict_reset.batch_size
        mask = reset_mask(self, tensordict, bs)
        for i, (in_key, out_key) in enumerate(zip(self.in_keys, self.out_keys)):
            frame = tensordict_reset.get(in_key)
            ring = self._buffers.get(i)
            if ring is None or ring.shape[: len(bs)] != bs or ring.shape[-3:] != frame.shape[-3:]:
                ring = frame.unsqueeze(-4).repeat_interleave(self.gap + 1, dim=-4).clone()
            else:
                ring[mask] = frame[mask].unsqueeze(-4).expand_as(ring[mask])
            self._buffers[i] = ring
            old = ring[..., (self._pos + 1) % (self.gap + 1), :, :, :]  # see _call
            tensordict_reset.set(out_key, torch.cat([frame, old], dim=-3))
        return tensordict_reset

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # The ring is circular: slot t % (gap + 1) takes frame t in place and slot
        # (t + 1) % (gap + 1) still holds frame t - gap. (Shifting the ring with a cat
        # copied gap + 1 frames a step, a sizeable part of a decision.) Every env of a batch
        # steps together, so one position serves them all; a reset fills every slot.
        self._pos = (self._pos + 1) % (self.gap + 1)
        for i, (in_key, out_key) in enumerate(zip(self.in_keys, self.out_keys)):
            frame = next_tensordict.get(in_key)
            ring = self._buffers[i]
            ring[..., self._pos, :, :, :] = frame
            old = ring[..., (self._pos + 1) % (self.gap + 1), :, :, :]
            next_tensordict.set(out_key, torch.cat([frame, old], dim=-3))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Pair frames of a time-ordered tensordict (batch ``[T]``), episode by episode."""
        if tensordict.batch_dims != 1:
            raise ValueError(
                f"FramePair.forward expects a time-ordered batch [T], got {tuple(tensordict.batch_size)}"
            )
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            is_init = torch.zeros(tensordict.shape, dtype=torch.bool, device=tensordict.device)
            is_init[0] = True
        prev = pair_indices(is_init.reshape(-1), self.gap)
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            frames = tensordict.get(in_key)
            tensordict.set(out_key, torch.cat([frames, frames[prev]], dim=-3))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            spec = observation_spec[in_key]
            shape = (*spec.shape[:-3], 2 * spec.shape[-3], *spec.shape[-2:])
            if isinstance(spec, Bounded):
                low, high = spec.space.low.min(), spec.space.high.max()
                new = Bounded(low, high, shape=shape, dtype=spec.dtype, device=spec.device)
            else:
                new = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
            observation_spec[out_key] = new
        return observation_spec


@dataclass
class FramePairConfig:
    """TorchRL config of :class:`FramePair` (``transform/steer_frame_pair``).

    The constructor's fields. A virtual subclass of TorchRL's
    ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register` has run, so that
    importing this module leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(FramePairConfig(gap=3)).gap
        3
    """

    gap: int = 5
    in_keys: list[str] | None = None
    out_keys: list[str] | None = None
    _target_: str = "steer_torchrl.transforms.frame_pair.FramePair"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
