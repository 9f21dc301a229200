"""Our parts in TorchRL's config language: :func:`register` puts them in Hydra's ConfigStore.

TorchRL 0.14's ``torchrl.trainers.algorithms.configs`` is a Hydra config system (envs,
transforms, replay buffers, collectors, losses, trainers), registered in Hydra's ConfigStore
under groups such as ``env``, ``transform``, ``replay_buffer``, ``model`` and ``hook``. After
:func:`register`, a TorchRL YAML names our parts in those groups (all prefixed ``steer_``, so
that no TorchRL name is shadowed now or later):

==========================================  =============================================
group / name                                builds
==========================================  =============================================
``env/steer_game``                          the game as a bare TorchRL env (``track``, ...)
``transform/steer_cruise_control``          ``CruiseControl``
``transform/steer_restart_detector``        ``RestartDetector``
``transform/steer_preprocess``              ``Preprocess``
``transform/steer_speed_indicator_mask``    ``SpeedIndicatorMask``
``transform/steer_frame_pair``              ``FramePair``
``transform/steer_learned_reward``          ``LearnedReward``, R from ``reward.pt``'s path
``transform/steer_safety_arbiter``          ``SafetyArbiter``, S and P from their paths
``replay_buffer/steer_frame_pair``          ``FramePairReplayBuffer``, one uint8 screen a slot
``model/steer_paper_q``                     Q, ``paper_q_actor`` (IL-initialised from P)
``hook/steer_score_reward``                 R(s_t) of each collected batch
``hook/steer_policy_evaluation``            the paper's policy-evaluation phase
``hook/steer_stage5_metrics``               our stage 5's ``metrics.csv`` and ``q.pt``
==========================================  =============================================

Each config is a dataclass beside what it builds (``CruiseControlConfig`` in
``transforms/cruise_control.py``, ...). They are plain dataclasses of TorchRL's shape, made
virtual subclasses of TorchRL's bases (``TransformConfig``, ``EnvConfig``, ...) here, with
``abc.ABCMeta.register``: TorchRL's structured configs type some fields with those bases
(``CollectorConfig.create_env_fn: ConfigBase``) and OmegaConf checks ``issubclass``. Why not
real subclasses: importing TorchRL's config package registers its ~200 entries in Hydra's
one, process-wide ConfigStore (and is slow to import), and our transforms are imported by every
stage and worker; a user's own Hydra app with a ``logger/csv.yaml`` would then be validated
against TorchRL's schema merely because it imported a transform. So nothing happens until
:func:`register` is called; our recipes compose against their own store either way
(:mod:`steer_torchrl.pipeline.loading`).

Examples:
    >>> from hydra.core.config_store import ConfigStore
    >>> register()
    >>> "steer_cruise_control.yaml" in ConfigStore.instance().repo["transform"]
    True
    >>> from torchrl.trainers.algorithms.configs import TransformConfig
    >>> from steer_torchrl.transforms import CruiseControlConfig
    >>> isinstance(CruiseControlConfig(), TransformConfig)
    True
"""

from __future__ import annotations

import importlib

from steer_torchrl.envs import SteerGameEnvConfig
from steer_torchrl.rl.replay import FramePairReplayConfig
from steer_torchrl.rl.trainer import (
    PaperQValueConfig,
    PolicyEvaluationConfig,
    ScoreRewardConfig,
    Stage5MetricsConfig,
)
from steer_torchrl.transforms import (
    CruiseControlConfig,
    FramePairConfig,
    LearnedRewardConfig,
    PreprocessConfig,
    RestartDetectorConfig,
    SafetyArbiterConfig,
    SpeedIndicatorMaskConfig,
)

__all__ = ["ENTRIES", "register"]

_TORCHRL = "torchrl.trainers.algorithms.configs"

#: (group, name, config, its TorchRL base as ``module.Class`` under :data:`_TORCHRL`).
ENTRIES: tuple[tuple[str, str, type, str], ...] = (
    ("env", "steer_game", SteerGameEnvConfig, "envs.EnvConfig"),
    ("transform", "steer_cruise_control", CruiseControlConfig, "transforms.TransformConfig"),
    ("transform", "steer_restart_detector", RestartDetectorConfig, "transforms.TransformConfig"),
    ("transform", "steer_preprocess", PreprocessConfig, "transforms.TransformConfig"),
    (
        "transform",
        "steer_speed_indicator_mask",
        SpeedIndicatorMaskConfig,
        "transforms.TransformConfig",
    ),
    ("transform", "steer_frame_pair", FramePairConfig, "transforms.TransformConfig"),
    ("transform", "steer_learned_reward", LearnedRewardConfig, "transforms.TransformConfig"),
    ("transform", "steer_safety_arbiter", SafetyArbiterConfig, "transforms.TransformConfig"),
    ("replay_buffer", "steer_frame_pair", FramePairReplayConfig, "data.ReplayBufferBaseConfig"),
    ("model", "steer_paper_q", PaperQValueConfig, "modules.ModelConfig"),
    ("hook", "steer_score_reward", ScoreRewardConfig, "hooks.HookConfig"),
    ("hook", "steer_policy_evaluation", PolicyEvaluationConfig, "hooks.HookConfig"),
    ("hook", "steer_stage5_metrics", Stage5MetricsConfig, "hooks.HookConfig"),
)


def register() -> None:
    """Register our configs in Hydra's ConfigStore under TorchRL's groups (idempotent).

    Imports TorchRL's config package first, which registers TorchRL's own entries, as
    ``from torchrl.trainers.algorithms.configs import *`` in a TorchRL ``train.py`` does; then
    stores each of :data:`ENTRIES` the way TorchRL stores its own
    (``cs.store(group=..., name=..., node=...)``) and makes it a virtual subclass of its
    TorchRL base. Our recipes are unaffected: they compose against their own store.
    """
    from hydra.core.config_store import ConfigStore

    importlib.import_module(_TORCHRL)  # TorchRL's own entries first
    store = ConfigStore.instance()
    for group, name, node, base in ENTRIES:
        module, cls = base.rsplit(".", 1)
        base_cls = getattr(importlib.import_module(f"{_TORCHRL}.{module}"), cls)
        base_cls.register(node)  # abc: issubclass(node, base_cls) from now on
        store.store(group=group, name=name, node=node)
