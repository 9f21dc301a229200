"""``make_env``: the game as a TorchRL environment, pixels in, keys out."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.libs.gym import _gym_to_torchrl_spec_transform
from torchrl.envs.transforms import Compose

from steer_torchrl.game import GameConfig, SteerGameEnv
from steer_torchrl.game.dynamics import KeyDynamics
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.transforms import (
    CruiseControl,
    FramePair,
    Preprocess,
    RestartDetector,
    SpeedIndicatorMask,
)
from steer_torchrl.transforms.cruise_control import CRUISE_KMH
from steer_torchrl.transforms.restart_detector import STUCK_SECONDS, WRONG_WAY_SECONDS

__all__ = [
    "EnvConfig",
    "SteerGameEnvConfig",
    "TruthReader",
    "game_env",
    "make_env",
    "network_input_transforms",
    "observation_transforms",
    "steer_game_env",
]


@dataclass
class EnvConfig:
    """Everything ``make_env`` builds: the game and the agent-side transforms.

    Attributes:
        game: the game's settings (track, screen size, latency, traffic, ...).
        cruise_kmh: CruiseControl's target speed (paper: 50 km/h; 0: no cruise control).
        restart: end episodes with RestartDetector (stuck or wrong way).
        stuck_seconds, wrong_way_seconds: RestartDetector's patience.
        network_input: also build the network's ``observation`` (Preprocess,
            SpeedIndicatorMask, FramePair): uint8 6x144x192, and ``frame``, the masked
            uint8 3x144x192 screen it pairs.
        frame_gap: FramePair's gap in decisions (paper: 0.5 s = 5 decisions at 10 Hz).
        input_height, input_width: the network's input size (paper: 144 x 192).
        extra_transforms: more transforms appended after these, each a Hydra-instantiable
            mapping (``{"_target_": "my_pkg.MyTransform", ...kwargs}``): how a recipe adds
            a transform through config alone. With ``network_input`` they are the
            observation's transforms (:func:`observation_transforms`): they run on the live
            env's ``observation``, on every recorded dataset's and on every replayed one's.
    """

    game: GameConfig = field(default_factory=GameConfig)
    cruise_kmh: float = ranged(CRUISE_KMH, ge=0.0, what="the cruise speed (0: none)")
    restart: bool = True
    stuck_seconds: float = ranged(
        STUCK_SECONDS, ge=0.0, what="seconds at zero speed before a restart"
    )
    wrong_way_seconds: float = ranged(
        WRONG_WAY_SECONDS, ge=0.0, what="seconds the wrong way before a restart"
    )
    network_input: bool = False
    frame_gap: int = ranged(5, ge=1, what="decisions between the paired frames")
    input_height: int = ranged(144, ge=1, what="the network input's height")
    input_width: int = ranged(192, ge=1, what="the network input's width")
    extra_transforms: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_ranges(self, "env.")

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


class TruthReader(default_info_dict_reader):
    """TorchRL's info-dict reader for the game's truth: ``info["truth"]`` to ``("truth", ...)``.

    The game's observation is the screen alone; its truth travels in ``info["truth"]``, a dict
    of 0-d arrays described by ``SteerGameEnv.truth_space``. This reader puts it back on the
    truth key namespace that instructors and metrics read, with the spec declared up front
    (no dummy rollout to infer it), and the same encoding the observation used to get.

    Args:
        truth_spec: the TorchRL spec of one truth sample (``Composite`` of the truth names).

    Examples:
        >>> from torchrl.envs import GymWrapper
        >>> from steer_torchrl.game import SteerGameEnv
        >>> game = SteerGameEnv()
        >>> env = GymWrapper(game, categorical_action_encoding=False)
        >>> env = env.set_info_dict_reader(TruthReader.for_game(game))
        >>> env.reset()["truth", "on_road"]
        tensor([True])
    """

    def __init__(self, truth_spec: Composite) -> None:
        super().__init__(keys=["truth"], spec=Composite(truth=truth_spec, shape=()))
        self._truth_spec = self._info_spec["truth"]

    @classmethod
    def for_game(cls, game) -> TruthReader:
        """The reader for a :class:`~steer_torchrl.game.SteerGameEnv` (its ``truth_space``)."""
        return cls(_gym_to_torchrl_spec_transform(game.truth_space))

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            truth = info_dict["truth"]
        except KeyError:
            raise KeyError(
                "the game's info has no 'truth' entry; was SteerGameEnv wrapped by something "
                "that drops its info?"
            ) from None
        tensordict.set("truth", self._truth_spec.encode(truth, ignore_device=True))
        return tensordict


def game_env(game: GameConfig | None = None) -> GymWrapper:
    """The bare game as a TorchRL env: ``pixels`` and ``("truth", ...)``, no transforms.

    TorchRL's ``GymWrapper`` over :class:`~steer_torchrl.game.SteerGameEnv` (one-hot actions
    over its two keys), with :class:`TruthReader` registered. :func:`make_env` adds the
    agent-side transforms on top.

    Examples:
        >>> env = game_env()
        >>> sorted(env.observation_spec.keys())
        ['pixels', 'truth']
        >>> env.full_action_spec["action"].shape
        torch.Size([2, 3])
    """
    gym_env = SteerGameEnv(game or GameConfig())
    env = GymWrapper(gym_env, categorical_action_encoding=False)
    return env.set_info_dict_reader(TruthReader.for_game(gym_env))


def network_input_transforms(cfg: EnvConfig | None = None) -> Compose:
    """The screen-to-network chain: Preprocess, SpeedIndicatorMask, FramePair (uint8 out).

    ``pixels`` -> ``frame`` (masked, uint8 3x144x192) -> ``observation`` (uint8 6x144x192).
    Recorded datasets (:class:`~steer_torchrl.data.frames.FrameDataset`) and the replay
    memory keep ``frame`` and pair by the same rule
    (:func:`~steer_torchrl.transforms.earlier_frame`), so a recorded or replayed sample and
    the live one give identical tensors.
    """
    cfg = cfg or EnvConfig()
    return Compose(
        Preprocess(height=cfg.input_height, width=cfg.input_width),
        SpeedIndicatorMask(screen_size=(cfg.game.height, cfg.game.width)),
        FramePair(gap=cfg.frame_gap),
    )


def observation_transforms(cfg: EnvConfig | None = None, offline: bool = False) -> Compose:
    """The recipe's transforms of the observation, ``env.extra_transforms``, built in order.

    One chain for the three paths a network's input takes, so that a transform a recipe adds
    reaches them all alike, float output included (the network divides only uint8 by 255):

    * the live env: :func:`make_env` appends it after :func:`network_input_transforms`;
    * recorded data: :class:`~steer_torchrl.data.frames.FrameDataset` runs it on each batch's
      paired ``observation``;
    * replayed data: the RL stage's replay memory runs it on each sample's ``observation``
      and ``("next", "observation")`` (:class:`~steer_torchrl.rl.replay.RebuildFramePairs`).

    Offline (``offline=True``, the last two) it runs on tensordicts that hold ``observation``
    (and a dataset's recorded keys), batch ``[B]``: a transform for this chain reads and
    writes the observation and keeps no state between steps. A transform whose inputs such a
    batch lacks (one that reads the screen's ``pixels`` to add a feature, say) is skipped
    there, by TorchRL's own ``missing_tolerance``: what it adds exists in the live env only.
    An empty ``Compose`` (the identity) when the recipe adds none.

    Examples:
        >>> cfg = EnvConfig(extra_transforms=[{"_target_": "torchrl.envs.transforms.ObservationNorm",
        ...     "loc": 0.0, "scale": 1 / 255, "in_keys": ["observation"]}])
        >>> type(observation_transforms(cfg)[0]).__name__
        'ObservationNorm'
    """
    cfg = cfg or EnvConfig()
    chain = Compose(*[_instantiate(spec) for spec in cfg.extra_transforms])
    if offline:
        chain.set_missing_tolerance(True)
    return chain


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
        and the ``("truth", ...)`` entries, plus ``frame`` and ``observation`` when
        ``network_input``.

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
    base = game_env(cfg.game)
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
    for t in observation_transforms(cfg):
        env.append_transform(t)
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


def steer_game_env(**game: Any) -> GymWrapper:
    """:func:`game_env` from :class:`~steer_torchrl.game.GameConfig`'s fields as keywords.

    ``keys`` is a mapping of :class:`~steer_torchrl.game.dynamics.KeyDynamics`' fields; an
    unknown name is an error that lists the allowed ones. The target of
    :class:`SteerGameEnvConfig`.

    Examples:
        >>> steer_game_env(track="imola", latency_ms=0.0).full_action_spec["action"].shape
        torch.Size([2, 3])
    """
    return game_env(EnvConfig.from_mapping({"game": game}).game)


@dataclass
class SteerGameEnvConfig(GameConfig):
    """TorchRL config of the game as a bare TorchRL env (``env/steer_game``): :func:`game_env`.

    The fields are :class:`~steer_torchrl.game.GameConfig`'s (``track``, ``latency_ms``,
    ``traffic``, ...; ``keys`` the key dynamics), checked as ``GameConfig`` checks them. The env
    it builds is the game alone: ``pixels`` and ``("truth", ...)`` out, the game's (steering,
    pedal) keys in; the agent's side comes from the transforms' configs
    (``transform/steer_cruise_control`` first, which makes the action the three steering
    keys), in TorchRL's ``env/transformed_env``. A virtual subclass of TorchRL's ``EnvConfig``
    once :func:`steer_torchrl.torchrl_configs.register` has run, so that importing this module
    leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> env = instantiate(SteerGameEnvConfig(track="nurburgring"))
        >>> sorted(env.observation_spec.keys())
        ['pixels', 'truth']
    """

    _partial_: bool = False
    # (the package path: in steer_torchrl.envs, the name make_env is the function)
    _target_: str = "steer_torchrl.envs.steer_game_env"
