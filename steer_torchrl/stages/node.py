"""A stage as a node of the recipe's graph, and the adapters from a resolved recipe to a stage.

Each stage module declares its own node (``NODE``, or ``NODES`` for several): the function
that runs it from a resolved recipe (``DictConfig``, :class:`steer_torchrl.recipes.RunSchema`),
the artifacts it needs and makes, and the recipe settings its cache key hashes.
:mod:`steer_torchrl.stage_graph` collects them; the helpers below turn a recipe into the
stages' own configs, one place for each.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.training import TrainConfig

__all__ = ["StageDef", "cnn_of", "env_of", "frames_of", "logger_of", "record_config_of",
           "recordings", "train_of"]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class StageDef:
    """A node of the graph: its function, what it needs, what it makes, which settings it
    depends on (dotted paths into the recipe, hashed into its cache key) and a line of help.

    In ``inputs`` a trailing ``?`` marks an input used only if the recipe makes it, ``<`` the
    previous round's artifact and ``*`` every round's up to this one.
    """

    fn: Callable[[DictConfig, Path, dict[str, Path], bool], dict[str, Any]]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    settings: tuple[str, ...]
    help: str


def env_of(cfg: DictConfig) -> EnvConfig:
    return EnvConfig.from_mapping(OmegaConf.to_container(cfg.env, resolve=True))


def record_config_of(cfg: DictConfig):
    """The instructors' :class:`~steer_torchrl.record.RecordConfig`: the recipe's ``record``
    section (its schema is derived from that class), labelling at the env's cruise speed."""
    from steer_torchrl.record import RecordConfig

    given = {f.name: cfg.record[f.name] for f in dataclasses.fields(RecordConfig)
             if f.name in cfg.record}  # fmt: skip
    return RecordConfig(**{**given, "label_kmh": cfg.env.cruise_kmh})


def recordings(artifact: Path | list[Path]) -> list[Path]:
    """The MCAP files of a recording stage's artifact (its directory: one file per track), or of
    a list of such artifacts (rounds), in a fixed order."""
    if isinstance(artifact, list | tuple):
        return [f for a in artifact for f in recordings(a)]
    artifact = Path(artifact)
    return sorted(artifact.glob("*.mcap")) if artifact.is_dir() else [artifact]


def frames_of(cfg: DictConfig, artifact: Path | list[Path], progress: bool):
    from steer_torchrl.data.frames import FrameDataset

    files = recordings(artifact)
    return FrameDataset.from_recordings(
        files, env_of(cfg), progress=progress, scratch_dir=files[0].parent
    )


def cnn_of(cfg: DictConfig, head: str):
    from steer_torchrl.models import CNNConfig

    return CNNConfig(head=head, dropout=cfg.model.dropout)


def train_of(cfg: DictConfig, stage: str) -> TrainConfig:
    """``stage.<stage>``'s optimisation, with the run's seed and device."""
    node = OmegaConf.to_container(cfg.stage[stage], resolve=True)
    return TrainConfig(**{**node, "seed": cfg.seed, "device": cfg.device})


def logger_of(cfg: DictConfig):
    """The run's TorchRL logger settings (``logger``): where the stages log, in no cache hash."""
    from steer_torchrl.loggers import LoggerConfig
    from steer_torchrl.recipes import run_dir_of

    return LoggerConfig(kind=cfg.logger.kind, run_dir=str(run_dir_of(cfg)))
