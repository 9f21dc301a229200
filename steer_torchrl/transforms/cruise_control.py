"""CruiseControl: hold a target speed by reading the HUD, as the paper's hand-crafted controller."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs.transforms import Transform

from steer_torchrl.game.dynamics import PEDAL_BRAKE, PEDAL_NONE, PEDAL_THROTTLE
from steer_torchrl.game.hud import read_speed
from steer_torchrl.transforms._common import ResetCallsCall

__all__ = ["CruiseControl", "CruiseControlConfig", "HUD_SPEED_KEY"]

HUD_SPEED_KEY = ("hud", "speed")


#: The speed the paper's cruise control holds, km/h: every default of it is this one.
CRUISE_KMH = 50.0


class CruiseControl(ResetCallsCall, Transform):
    """Press throttle or brake to hold ``target_kmh``, reading the speed off the screen.

    The paper removed the accelerator/brake from the learning problem "by using a cruise
    control behaviour whereby the car's speed was set to 50 km/h ... by extracting the car's
    speed from the game image and applying a simple hand-crafted controller". This transform
    is that controller: after every frame it reads the HUD digits (image processing, never the
    truth) and, when the agent's steering key goes to the game, adds the pedal key.

    The agent's action is a one-hot over the three steering keys (none, left, right); the
    game's action is the pair (steering key, pedal key) as two one-hots ``[..., 2, 3]``.
    As with any TorchRL action transform, the rollout stores the agent's action.

    Keys: reads ``pixels``; writes ``("hud", "speed")`` (float32 ``[..., 1]``, km/h, -1 when
    unreadable); inverse: reads ``action`` (one-hot ``[..., 3]``) and ``("hud", "speed")``,
    writes the game's ``action`` (``[..., 2, 3]``).

    Args:
        target_kmh: the speed to hold (paper: 50 km/h).
        band_kmh: dead band; inside ``target ± band`` no pedal is pressed, above
            ``target + 2 band`` the brake is.
        in_key: the screen key.

    Examples:
        >>> from steer_torchrl.envs import make_env
        >>> env = make_env()  # CruiseControl is part of the default pipeline
        >>> env.action_spec.shape
        torch.Size([3])
    """

    def __init__(
        self, target_kmh: float = CRUISE_KMH, band_kmh: float = 1.0, in_key="pixels"
    ) -> None:
        super().__init__(
            in_keys=[in_key],
            out_keys=[HUD_SPEED_KEY],
            in_keys_inv=["action"],
            out_keys_inv=["action"],
        )
        self.target_kmh = float(target_kmh)
        self.band_kmh = float(band_kmh)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        speed = torch.as_tensor(read_speed(pixels), dtype=torch.float32)
        return speed.unsqueeze(-1).to(pixels.device)

    def pedal(self, speed_kmh: torch.Tensor) -> torch.Tensor:
        """The pedal key (0 none, 1 throttle, 2 brake) for a displayed speed ``[..., 1]``."""
        s = speed_kmh.squeeze(-1)
        pedal = torch.full_like(s, PEDAL_NONE, dtype=torch.long)
        pedal[(s >= 0) & (s < self.target_kmh - self.band_kmh)] = PEDAL_THROTTLE
        pedal[s > self.target_kmh + 2 * self.band_kmh] = PEDAL_BRAKE
        return pedal

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        steer = tensordict.get("action")
        speed = tensordict.get(HUD_SPEED_KEY, None)
        if speed is None:  # no frame seen yet (e.g. a hand-made step): press no pedal
            speed = torch.full((*steer.shape[:-1], 1), -1.0, device=steer.device)
        pedal = torch.nn.functional.one_hot(self.pedal(speed), 3).to(steer.dtype)
        return tensordict.set("action", torch.stack([steer, pedal], dim=-2))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        observation_spec[HUD_SPEED_KEY] = Unbounded(
            shape=(*spec.shape[:-3], 1), dtype=torch.float32, device=spec.device
        )
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        game = input_spec["full_action_spec", "action"]
        if tuple(game.shape[-2:]) != (2, 3):
            raise ValueError(
                f"CruiseControl expects the game's (steering, pedal) action [..., 2, 3], got "
                f"{tuple(game.shape)}; apply it directly on the game env."
            )
        input_spec["full_action_spec", "action"] = OneHot(
            3, shape=(*game.shape[:-2], 3), dtype=game.dtype, device=game.device
        )
        return input_spec


@dataclass
class CruiseControlConfig:
    """TorchRL config of :class:`CruiseControl` (``transform/steer_cruise_control``).

    The constructor's fields. A virtual subclass of TorchRL's
    ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register` has run, so that
    importing this module leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(CruiseControlConfig(target_kmh=40.0)).target_kmh
        40.0
    """

    target_kmh: float = CRUISE_KMH
    band_kmh: float = 1.0
    in_key: str = "pixels"
    _target_: str = "steer_torchrl.transforms.cruise_control.CruiseControl"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
