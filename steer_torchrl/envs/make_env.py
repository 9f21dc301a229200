"""``make_env``: the game as a TorchRL environment, pixels in, keys out."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.transforms import Compose

from steer_torchrl.game import GameConfig, SteerGameEnv
from steer_torchrl.game.dynamics import KeyDynamics
from steer_torchrl.transforms import (
    CruiseControl,
    FramePair,
    Preprocess,
    RestartDetector,
    SpeedIndicatorMask,
)

__all__ = ["EnvConfig", "make_env", "network_input_transforms"]


@dataclass
class EnvConfig:
    """Everything ``make_env`` builds: the game and the agent-side transforms.

    Attributes:
        game: the game's settings (track, screen size, latency, traffic, ...).
        cruise_kmh: CruiseControl's target speed (paper: 50 km/h).
        restart: end episodes with RestartDetector (stuck or wrong way).
        stuck_seconds, wrong_way_seconds: RestartDetector's patience.
        network_input: also build the network's ``observation`` (Preprocess,
            SpeedIndicatorMask, FramePair): 6x144x192 floats in [0, 1].
        frame_gap: FramePair's gap in decisions (paper: 0.5 s = 5 decisions at 10 Hz).
        input_height, input_width: the network's input size (paper: 144 x 192).
        extra_transforms: more transforms appended after these, each a Hydra-instantiable
            mapping (``{"_target_": "my_pkg.MyTransform", ...kwargs}``): how a recipe adds
            a transform through config alone.
    """

    game: GameConfig = field(default_factory=GameConfig)
    cruise_kmh: float = 50.0
    restart: bool = True
    stuck_seconds: float = 2.0
    wrong_way_seconds: float = 0.5
    network_input: bool = False
    frame_gap: int = 5
    input_height: int = 144
    input_width: int = 192
    extra_transforms: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any]) -> EnvConfig:
        """Build from a (possibly nested, possibly OmegaConf) mapping; unknown keys are errors."""
        cfg = dict(cfg)
        game = dict(cfg.pop("game", {}) or {})
        keys = dict(game.pop("keys", {}) or {})
        _check_keys(KeyDynamics, keys, "env.game.keys")
        _check_keys(GameConfig, game, "env.game")
        _check_keys(cls, cfg, "env")
        return cls(game=GameConfig(**game, keys=KeyDynamics(**keys)), **cfg)


def _check_keys(cls, given: Mapping, where: str) -> None:
    allowed = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(given) - allowed)
    if unknown:
        raise KeyError(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")


def network_input_transforms(cfg: EnvConfig | None = None) -> Compose:
    """The screen-to-network chain: Preprocess, SpeedIndicatorMask, FramePair.

    The same chain runs on recorded datasets, so a recorded sample and the live sample give
    identical tensors.
    """
    cfg = cfg or EnvConfig()
    return Compose(
        Preprocess(height=cfg.input_height, width=cfg.input_width),
        SpeedIndicatorMask(screen_size=(cfg.game.height, cfg.game.width)),
        FramePair(gap=cfg.frame_gap),
    )


def make_env(cfg: EnvConfig | Mapping[str, Any] | None = None, **overrides: Any) -> TransformedEnv:
    """The game as a TorchRL env: the screen and truth out, one of three steering keys in.

    Args:
        cfg: an :class:`EnvConfig`, a mapping with the same fields (e.g. Hydra's ``cfg.env``),
            or ``None`` for the built-in default (the county track).
        **overrides: top-level fields of :class:`EnvConfig` to replace.

    Returns:
        A ``TransformedEnv`` over TorchRL's ``GymWrapper`` of the game, with CruiseControl
        (so the action is a one-hot over none/left/right) and RestartDetector. Its
        observation holds ``pixels`` (uint8 HxWx3), ``("hud", "speed")``, ``restart_reason``
        and the ``("truth", ...)`` entries, plus ``observation`` when ``network_input``.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from steer_torchrl.envs import make_env
        >>> env = make_env()
        >>> check_env_specs(env)
        >>> env.rollout(3)["pixels"].shape
        torch.Size([3, 288, 384, 3])
    """
    if cfg is None:
        cfg = EnvConfig()
    elif not isinstance(cfg, EnvConfig):
        cfg = EnvConfig.from_mapping(cfg)
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    base = GymWrapper(SteerGameEnv(cfg.game), categorical_action_encoding=False)
    transforms = []
    if cfg.cruise_kmh:
        transforms.append(CruiseControl(target_kmh=cfg.cruise_kmh))
    if cfg.restart:
        transforms.append(
            RestartDetector(cfg.stuck_seconds, cfg.wrong_way_seconds, cfg.game.decision_hz)
        )
    env = TransformedEnv(base, Compose(*transforms))
    if cfg.network_input:
        for t in network_input_transforms(cfg):
            env.append_transform(t)
    for spec in cfg.extra_transforms:
        env.append_transform(_instantiate(spec))
    return env


def _instantiate(spec: Mapping[str, Any]):
    """A transform from its Hydra spec; a wrong target is a one-line error."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    if "_target_" not in spec:
        raise KeyError(f"env.extra_transforms entry {dict(spec)} needs a _target_ (a class path)")
    try:
        return instantiate(dict(spec))
    except InstantiationException as err:
        first = str(err).strip().splitlines()[0]
        raise ValueError(f"cannot build transform {spec['_target_']!r}: {first}") from None
