"""SpeedIndicatorMask: hide the speedometer from the network (paper section 6)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import ObservationTransform

from steer_torchrl.game.hud import HudLayout
from steer_torchrl.transforms._common import ResetCallsCall

__all__ = ["SpeedIndicatorMask", "SpeedIndicatorMaskConfig"]


class SpeedIndicatorMask(ResetCallsCall, ObservationTransform):
    """Set the speedometer's pixels to zero in the network input.

    The paper zeroed "pixels corresponding to the speed indicator ... to guarantee that the
    agent doesn't use the speed information". The box is the HUD's speedometer box on the
    native screen, mapped onto the input's resolution and widened to whole pixels plus a
    one-pixel margin, so that no pixel a resize blended from the digits survives. Nothing
    outside that box changes.

    Keys: reads and writes ``frame`` (``[..., C, h, w]``, channels first, any dtype).

    Args:
        screen_size: the native screen's (height, width), where the HUD was drawn.
        in_keys, out_keys: defaults to ``["frame"]``.
        margin: extra pixels around the mapped box.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.transforms import SpeedIndicatorMask
        >>> mask = SpeedIndicatorMask(screen_size=(288, 384))
        >>> frame = torch.full((3, 144, 192), 200, dtype=torch.uint8)
        >>> frame = mask(TensorDict(frame=frame))["frame"]
        >>> frame[:, 5, 5].tolist(), frame[:, 100, 100].tolist()
        ([0, 0, 0], [200, 200, 200])
    """

    def __init__(
        self,
        screen_size: tuple[int, int] = (288, 384),
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        margin: int = 1,
    ) -> None:
        in_keys = ["frame"] if in_keys is None else list(in_keys)
        out_keys = in_keys if out_keys is None else list(out_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.screen_size = (int(screen_size[0]), int(screen_size[1]))
        self.margin = int(margin)

    def box(self, height: int, width: int) -> tuple[int, int, int, int]:
        """The masked box (x0, y0, x1, y1, exclusive) at an input of ``height`` x ``width``."""
        sh, sw = self.screen_size
        x0, y0, x1, y1 = HudLayout.for_screen(sh, sw).speed_box
        sx, sy = width / sw, height / sh
        m = self.margin
        return (
            max(0, math.floor(x0 * sx) - m),
            max(0, math.floor(y0 * sy) - m),
            min(width, math.ceil(x1 * sx) + m),
            min(height, math.ceil(y1 * sy) + m),
        )

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        x0, y0, x1, y1 = self.box(obs.shape[-2], obs.shape[-1])
        obs = obs.clone()
        obs[..., y0:y1, x0:x1] = 0
        return obs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            observation_spec[out_key] = observation_spec[in_key].clone()
        return observation_spec


@dataclass
class SpeedIndicatorMaskConfig:
    """TorchRL config of :class:`SpeedIndicatorMask` (``transform/steer_speed_indicator_mask``).

    The constructor's fields; ``screen_size`` is ``[height, width]``. A virtual subclass of
    TorchRL's ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register` has run,
    so that importing this module leaves TorchRL's config package and Hydra's ConfigStore
    alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(SpeedIndicatorMaskConfig()).box(144, 192)
        (2, 2, 28, 17)
    """

    screen_size: list[int] = field(default_factory=lambda: [288, 384])
    in_keys: list[str] | None = None
    out_keys: list[str] | None = None
    margin: int = 1
    _target_: str = "steer_torchrl.transforms.speed_indicator_mask.SpeedIndicatorMask"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
