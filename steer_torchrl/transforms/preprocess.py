"""Preprocess: the screen as the network sees it (paper section 6, "Image preprocessing")."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import ObservationTransform

from steer_torchrl.transforms._common import ResetCallsCall

__all__ = ["Preprocess", "PreprocessConfig"]


class Preprocess(ResetCallsCall, ObservationTransform):
    """Resize the RGB screen to 192x144, keep colour, channels first; still uint8.

    The paper resized 1024x768 screens to 192x144 "and did not convert to gray scale", with
    pixel values in [0, 1]. TorchRL's ``Resize`` needs torchvision; this transform resizes with
    OpenCV's area interpolation (the right filter for a downscale) on the uint8 frame, so it
    works wherever OpenCV does. The frame stays uint8 (a quarter of float32's bytes) all the
    way to the network, whose first operation divides by 255
    (:func:`steer_torchrl.models.cnn.network_input`): the [0, 1] scaling happens there.

    Keys: reads ``pixels`` (uint8 ``[..., H, W, 3]``), writes ``frame``
    (uint8 ``[..., 3, 144, 192]``). ``pixels`` is kept.

    Args:
        in_keys: the screen key(s). Defaults to ``["pixels"]``.
        out_keys: the output key(s). Defaults to ``["frame"]``.
        height, width: the output size. Defaults to the paper's 144 x 192.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.transforms import Preprocess
        >>> td = TensorDict(pixels=torch.zeros(288, 384, 3, dtype=torch.uint8))
        >>> frame = Preprocess()(td)["frame"]
        >>> frame.shape, frame.dtype
        (torch.Size([3, 144, 192]), torch.uint8)
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        height: int = 144,
        width: int = 192,
    ) -> None:
        in_keys = ["pixels"] if in_keys is None else list(in_keys)
        out_keys = ["frame"] if out_keys is None else list(out_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.height, self.width = int(height), int(width)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.dtype != torch.uint8 or pixels.shape[-1] != 3:
            raise ValueError(
                f"Preprocess expects uint8 RGB frames [..., H, W, 3], got {pixels.dtype} "
                f"{tuple(pixels.shape)}; put it right after the env's 'pixels' output."
            )
        lead, (h, w) = pixels.shape[:-3], pixels.shape[-3:-1]
        frames = pixels.reshape(-1, h, w, 3).cpu().numpy()
        if (h, w) == (self.height, self.width):
            small = frames
        else:
            small = np.stack(
                [
                    cv2.resize(f, (self.width, self.height), interpolation=cv2.INTER_AREA)
                    for f in frames
                ]
            )
        out = torch.from_numpy(small).permute(0, 3, 1, 2).contiguous()
        return out.reshape(*lead, 3, self.height, self.width).to(pixels.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            spec = observation_spec[in_key]
            shape = (*spec.shape[:-3], 3, self.height, self.width)
            observation_spec[out_key] = Bounded(
                0, 255, shape=shape, dtype=torch.uint8, device=spec.device
            )
        return observation_spec


@dataclass
class PreprocessConfig:
    """TorchRL config of :class:`Preprocess` (``transform/steer_preprocess``).

    The constructor's fields. A virtual subclass of TorchRL's
    ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register` has run, so that
    importing this module leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(PreprocessConfig(height=72, width=96)).width
        96
    """

    in_keys: list[str] | None = None
    out_keys: list[str] | None = None
    height: int = 144
    width: int = 192
    _target_: str = "steer_torchrl.transforms.preprocess.Preprocess"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
