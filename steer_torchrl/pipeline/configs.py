"""A resolved recipe's typed configs: one builder for each config a stage takes.

The stages take their own dataclasses, never a recipe; these functions build them from a
resolved recipe (a ``DictConfig`` of :class:`~steer_torchrl.pipeline.schema.RunSchema`). The
runner's nodes build them here to run a stage, and :func:`stage_configs` builds every one when a
recipe loads, so a bad setting fails then, by the same code, rather than when its stage starts.
Each config's ``__post_init__`` checks its values, and fixed choices come from one table each
(the collector's ``BACKENDS``, the RL stage's ``ARMS``, the CNN's ``CONV_DTYPES``, the loggers'
``LOGGERS``): nothing here repeats a check.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig
from steer_torchrl.pipeline.paths import run_dir_of
from steer_torchrl.pipeline.schema import RL_STAGE_ONLY
from steer_torchrl.rl.collectors import CollectorConfig
from steer_torchrl.session import RecordConfig
from steer_torchrl.stages import ImitationConfig, RewardConfig, SafetyConfig, UnsupervisedConfig
from steer_torchrl.stages.dagger import DAggerConfig
from steer_torchrl.stages.fit import TrainConfig
from steer_torchrl.stages.recording import RecordingConfig

__all__ = [
    "cnn_of",
    "dagger_config_of",
    "env_of",
    "imitation_config_of",
    "logger_of",
    "record_config_of",
    "recording_config_of",
    "reward_config_of",
    "rl_config",
    "rl_configs",
    "safety_config_of",
    "stage5_seed",
    "stage_configs",
    "train_of",
    "unsupervised_config_of",
]


def env_of(cfg: DictConfig) -> EnvConfig:
    """The env every stage runs (``env``), whole."""
    return EnvConfig.from_mapping(OmegaConf.to_container(cfg.env, resolve=True))


def record_config_of(cfg: DictConfig) -> RecordConfig:
    """The instructors' :class:`~steer_torchrl.session.RecordConfig`: the recipe's ``record``
    section (its schema is derived from that class), labelling at the env's cruise speed."""
    given = {f.name: cfg.record[f.name] for f in dataclasses.fields(RecordConfig)
             if f.name in cfg.record}  # fmt: skip
    return RecordConfig(**{**given, "label_kmh": cfg.env.cruise_kmh})


def recording_config_of(cfg: DictConfig) -> RecordingConfig:
    """The recording stages' settings: ``record``, the env, the seed and the instructor."""
    return RecordingConfig(record=record_config_of(cfg), env=env_of(cfg), seed=cfg.seed,
                           instructor=cfg.instructor.kind, scale=cfg.instructor.scale)  # fmt: skip


def cnn_of(cfg: DictConfig, head: str) -> CNNConfig:
    """The paper's CNN with ``head`` and the recipe's ``model`` settings."""
    return CNNConfig(head=head, dropout=cfg.model.dropout)


def train_of(cfg: DictConfig, stage: str) -> TrainConfig:
    """``stage.<stage>``'s optimisation, with the run's seed and device."""
    node = OmegaConf.to_container(cfg.stage[stage], resolve=True)
    return TrainConfig(**{**node, "seed": cfg.seed, "device": cfg.device})


def logger_of(cfg: DictConfig) -> LoggerConfig:
    """The run's TorchRL logger settings (``logger``): where the stages log, in no cache hash."""
    return LoggerConfig(kind=cfg.logger.kind, run_dir=str(run_dir_of(cfg)))


def unsupervised_config_of(cfg: DictConfig) -> UnsupervisedConfig:
    return UnsupervisedConfig(train_of(cfg, "unsupervised"), cnn_of(cfg, "policy"))


def imitation_config_of(cfg: DictConfig) -> ImitationConfig:
    return ImitationConfig(train=train_of(cfg, "imitation"), cnn=cnn_of(cfg, "policy"))


def reward_config_of(cfg: DictConfig, data_fraction: float = 1.0) -> RewardConfig:
    """Stage 3's settings; ``data_fraction``: the labels' fraction (the ablation's)."""
    return RewardConfig(
        train=train_of(cfg, "reward"), cnn=cnn_of(cfg, "reward"), data_fraction=data_fraction
    )


def safety_config_of(cfg: DictConfig) -> SafetyConfig:
    return SafetyConfig(
        train=train_of(cfg, "safety"), cnn=cnn_of(cfg, "safety"),
        unsafe_recall=cfg.stage.unsafe_recall, required_accuracy=cfg.stage.required_accuracy,
        lookahead=cfg.stage.safety_lookahead, threshold_rule=cfg.stage.safety_threshold_rule,
        pre_accident=cfg.stage.safety_pre_accident,
        false_takeover_cap=cfg.stage.safety_false_takeover_cap,
    )  # fmt: skip


def dagger_config_of(cfg: DictConfig) -> DAggerConfig:
    """The stage's :class:`~steer_torchrl.stages.dagger.DAggerConfig`: the recipe's ``dagger``
    section (the schema derived from that class), retraining with ``stage.imitation`` for
    ``dagger.epochs`` epochs, the recipe's instructor settings and seed."""
    d = cfg.dagger
    train = dataclasses.replace(train_of(cfg, "imitation"), epochs=d.epochs, threads=1)
    cnn = CNNConfig(head="policy", dropout=cfg.model.dropout, channels_last=True)
    own = {f.name: d[f.name] for f in dataclasses.fields(DAggerConfig) if f.name in d}
    return DAggerConfig(**own, imitation=ImitationConfig(train=train, cnn=cnn),
                        record=record_config_of(cfg), seed=cfg.seed)  # fmt: skip


def stage5_seed(cfg: DictConfig) -> int:
    """Stage 5's seed: ``rl.seed``, else the run's ``seed``; the rounds after it take it too."""
    return int(cfg.seed if cfg.rl.get("seed") is None else cfg.rl.seed)


def rl_config(cfg: DictConfig, arm: str, seed: int | None = None, **overrides: Any):
    """Stage 5's :class:`~steer_torchrl.rl.RLConfig` of ``arm`` in a resolved recipe
    (``rl``, ``env``, ``collector`` and ``device``; ``seed`` defaults to ``rl.seed``, else the
    run's), with ``overrides``."""
    from steer_torchrl.rl import RLConfig

    settings = OmegaConf.to_container(cfg.rl, resolve=True)
    for extra in RL_STAGE_ONLY:
        settings.pop(extra, None)
    return RLConfig(
        **(settings | overrides), arm=arm, env=env_of(cfg),
        collector=CollectorConfig.from_mapping(cfg.collector),
        seed=stage5_seed(cfg) if seed is None else seed, device=cfg.device,
    )  # fmt: skip


def rl_configs(cfg: DictConfig) -> dict[str, Any]:
    """Stage 5's :class:`~steer_torchrl.rl.RLConfig` for each arm a recipe trains
    (``rl.arms``, then ``rl.ablation_arm``)."""
    arms = list(cfg.rl.arms) + ([cfg.rl.ablation_arm] if cfg.rl.ablation_arm else [])
    return {arm: rl_config(cfg, arm) for arm in arms}


def stage_configs(cfg: DictConfig) -> dict[str, Any]:
    """Config section -> a call building the configs the stages take from it (the builders
    above). Every section is built whether or not the recipe runs its stage: a bad value is a
    mistake either way."""
    return {
        "'env'": lambda: env_of(cfg),
        "'record'": lambda: record_config_of(cfg),
        "'model'": lambda: [cnn_of(cfg, head) for head in ("policy", "reward", "safety")],
        "'stage.unsupervised'": lambda: unsupervised_config_of(cfg),
        "'stage.imitation'": lambda: imitation_config_of(cfg),
        "'stage.reward'": lambda: reward_config_of(cfg, cfg.stage.reward_ablation_fraction),
        "'stage.safety'": lambda: safety_config_of(cfg),
        "'dagger'": lambda: dagger_config_of(cfg),
        "'collector'": lambda: CollectorConfig.from_mapping(cfg.collector),
        "'rl'": lambda: rl_configs(cfg),
        "'logger'": lambda: LoggerConfig(kind=cfg.logger.kind),
    }
