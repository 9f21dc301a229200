"""RestartDetector: end the episode when the car is stuck or going the wrong way (from pixels)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from steer_torchrl.game.hud import read_speed, read_wrong_way
from steer_torchrl.transforms._common import reset_mask
from steer_torchrl.transforms.cruise_control import HUD_SPEED_KEY

__all__ = [
    "RestartDetector",
    "RestartDetectorConfig",
    "RESTART_NONE",
    "RESTART_STUCK",
    "RESTART_WRONG_WAY",
]

RESTART_NONE, RESTART_STUCK, RESTART_WRONG_WAY = 0, 1, 2


#: RestartDetector's patience, seconds (every default of it is these).
STUCK_SECONDS = 2.0
WRONG_WAY_SECONDS = 0.5


class RestartDetector(Transform):
    """End the episode when the speedometer reads 0 for a while or WRONG WAY shows.

    The paper restarted the game "when the agent had zero speed (e.g. stuck against some
    obstacle) or when it drove in the wrong direction (both ... detected through simple image
    processing)". Both tests read the screen only: the HUD digits and the banner's colour.

    A restart is the game being restarted from outside, not a state of the MDP with no future:
    by default it is a truncation (``truncated`` and ``done``), so a value target bootstraps from
    the last state. With ``terminal=True`` it is a termination (``terminated`` and ``done``):
    the return ends there, which under a mostly negative learned reward pays an agent to end
    episodes (stall, leave the road, turn around).

    Keys: reads ``pixels`` (and ``("hud", "speed")`` when a CruiseControl before it has
    already read the speedometer, to read it once); sets ``truncated`` (or ``terminated``) and
    ``done`` when it fires and writes ``restart_reason`` (int64 ``[..., 1]``: 0 none, 1 stuck,
    2 wrong way).

    Args:
        stuck_seconds: how long the speedometer must read 0.
        wrong_way_seconds: how long the WRONG WAY banner must show.
        decision_hz: decisions per second of the env (to turn seconds into steps).
        in_key: the screen key.
        speed_key: where an earlier transform may have put the speed read off the screen.
        terminal: a restart terminates the episode instead of truncating it.

    Examples:
        >>> from steer_torchrl.envs import make_env
        >>> env = make_env()  # the default pipeline ends episodes with it
        >>> "restart_reason" in env.observation_spec.keys()
        True
    """

    def __init__(
        self,
        stuck_seconds: float = STUCK_SECONDS,
        wrong_way_seconds: float = WRONG_WAY_SECONDS,
        decision_hz: float = 10.0,
        in_key="pixels",
        speed_key=HUD_SPEED_KEY,
        terminal: bool = False,
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=["restart_reason"])
        self.speed_key = speed_key
        self.terminal = bool(terminal)
        self.stuck_steps = max(1, round(stuck_seconds * decision_hz))
        self.wrong_way_steps = max(1, round(wrong_way_seconds * decision_hz))
        self.register_buffer("_stuck", torch.zeros((), dtype=torch.long))
        self.register_buffer("_wrong", torch.zeros((), dtype=torch.long))

    def _counters(self, batch_size: torch.Size, device) -> None:
        if self._stuck.shape != batch_size:
            self._stuck = torch.zeros(batch_size, dtype=torch.long, device=device)
            self._wrong = torch.zeros(batch_size, dtype=torch.long, device=device)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        bs = tensordict_reset.batch_size
        self._counters(bs, tensordict_reset.device)
        mask = reset_mask(self, tensordict, bs)
        self._stuck[mask] = 0
        self._wrong[mask] = 0
        tensordict_reset.set(
            "restart_reason",
            torch.zeros((*bs, 1), dtype=torch.long, device=tensordict_reset.device),
        )
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        pixels = next_tensordict.get(self.in_keys[0])
        bs = next_tensordict.batch_size
        self._counters(bs, pixels.device)
        speed = next_tensordict.get(self.speed_key, None)
        if speed is None:
            speed = torch.as_tensor(read_speed(pixels), device=pixels.device)
        stopped = (speed == 0).reshape(bs)
        wrong = torch.as_tensor(read_wrong_way(pixels), device=pixels.device).reshape(bs)
        self._stuck = torch.where(stopped, self._stuck + 1, torch.zeros_like(self._stuck))
        self._wrong = torch.where(wrong, self._wrong + 1, torch.zeros_like(self._wrong))
        reason = torch.zeros(bs, dtype=torch.long, device=pixels.device)
        reason[self._stuck >= self.stuck_steps] = RESTART_STUCK
        reason[self._wrong >= self.wrong_way_steps] = RESTART_WRONG_WAY
        fire = (reason > 0).unsqueeze(-1)
        for key in ("terminated" if self.terminal else "truncated", "done"):
            next_tensordict.set(key, next_tensordict.get(key) | fire)
        next_tensordict.set("restart_reason", reason.unsqueeze(-1))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("RestartDetector is stateful: use it inside a TransformedEnv.")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        observation_spec["restart_reason"] = Bounded(
            0, 2, shape=(*spec.shape[:-3], 1), dtype=torch.long, device=spec.device
        )
        return observation_spec


@dataclass
class RestartDetectorConfig:
    """TorchRL config of :class:`RestartDetector` (``transform/steer_restart_detector``).

    The constructor's fields (``speed_key`` keeps its default, CruiseControl's key). A
    virtual subclass of TorchRL's ``TransformConfig`` once
    :func:`steer_torchrl.torchrl_configs.register` has run, so that importing this module
    leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(RestartDetectorConfig(stuck_seconds=1.0)).stuck_steps
        10
    """

    stuck_seconds: float = STUCK_SECONDS
    wrong_way_seconds: float = WRONG_WAY_SECONDS
    decision_hz: float = 10.0
    in_key: str = "pixels"
    terminal: bool = False
    _target_: str = "steer_torchrl.transforms.restart_detector.RestartDetector"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
