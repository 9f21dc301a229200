"""A run's metrics in TorchRL's loggers (:mod:`torchrl.record.loggers`): the recipe's ``logger``.

Every stage keeps writing its own ``metrics.csv`` (the report and ``tools/table1.py`` read
those). A recipe run also sends the same scalars to the logger of ``logger.kind``, made with
TorchRL's :func:`~torchrl.record.loggers.get_logger`: each supervised stage's epoch rows
(step = epoch), each stage-5 arm's epoch rows (step = frames), and the report's figures and
the agent's video where the logger takes them.

Where: one experiment per stage directory, named by its path in the run (``imitation``,
``dagger/round1/imitation``, ``rl/il_safety``, ``round_2/rl/il``, ``report``), all under
``<run_dir>/logs/``:

* ``csv`` (default; TorchRL's ``CSVLogger``): ``logs/<experiment>/scalars/<name>.csv``;
* ``tensorboard``: event files in ``logs/<experiment>/``; ``tensorboard --logdir runs/NAME/logs``;
* ``wandb``: project ``steer-torchrl``, one run per experiment, grouped by the run's name,
  its files in ``logs/wandb/`` (``WANDB_MODE=offline`` keeps it off the network);
* ``mlflow``: a file store in ``logs/mlruns`` (MLflow 3: ``MLFLOW_ALLOW_FILE_STORE`` is set
  for it), artifacts in ``logs/mlartifacts``; ``mlflow ui --backend-store-uri runs/NAME/logs/mlruns``.

The optional ones are pip extras (``pip install 'steer-torchrl[tensorboard]'``), found with
:func:`importlib.util.find_spec`: a missing one fails when the recipe loads. Videos need what
TorchRL's ``log_video`` needs for that logger (moviepy or torchcodec, :data:`LOGGERS`) and are
skipped without it. The logger is where numbers go, not how they are made: it is in no
stage's cache hash, so rerunning a finished run with another ``logger.kind`` runs nothing.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from steer_torchrl.loggers import LoggerConfig, close_logger, log_row, make_logger
    >>> run = Path(tempfile.mkdtemp())
    >>> log = make_logger(LoggerConfig("csv", str(run)), run / "imitation", fresh=True)
    >>> log_row(log, {"epoch": 0, "train_loss": 1.5, "val_accuracy": 0.25}, by="epoch")
    >>> close_logger(log)
    >>> (run / "logs/imitation/scalars/train_loss.csv").read_text()
    '0,1.5\\n'
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "LOGGERS",
    "LoggerConfig",
    "close_logger",
    "log_images",
    "log_row",
    "log_video",
    "make_logger",
]


@dataclasses.dataclass(frozen=True)
class Backend:
    """What a logger kind needs and takes: ``module`` (its pip extra has the kind's name;
    None: TorchRL alone), ``video``, the module TorchRL's ``log_video`` needs with it, and
    whether it takes ``images`` (the csv logger has none: the report's PNGs are its figures)."""

    module: str | None
    video: str
    images: bool


#: ``logger.kind`` -> what it needs; the one table the recipe's validation reads.
LOGGERS: dict[str, Backend] = {
    "csv": Backend(None, "torchcodec", images=False),  # MP4s through torchcodec
    "tensorboard": Backend("tensorboard", "moviepy", images=True),  # moviepy 1.x (.editor)
    "wandb": Backend("wandb", "moviepy", images=True),
    "mlflow": Backend("mlflow", "torchcodec", images=True),
}


@dataclasses.dataclass(frozen=True)
class LoggerConfig:
    """Which logger a run's stages write to, and the run it belongs to (picklable: stage 5's
    arms, each in its own process, make their own logger from it).

    Attributes:
        kind: a key of :data:`LOGGERS`.
        run_dir: the run's directory; logs go to ``<run_dir>/logs`` and a stage's experiment
            is its directory's path in the run. Empty: the current directory.
    """

    kind: str = "csv"
    run_dir: str = ""

    def __post_init__(self) -> None:
        if self.kind not in LOGGERS:
            raise ValueError(f"unknown logger kind {self.kind!r}; choose one of {sorted(LOGGERS)}")
        module = LOGGERS[self.kind].module
        if module is not None and importlib.util.find_spec(module) is None:
            raise ValueError(
                f"logger kind {self.kind!r} needs the {module} package: "
                f"pip install 'steer-torchrl[{self.kind}]'"
            )

    @property
    def log_dir(self) -> Path:
        return Path(self.run_dir or ".") / "logs"

    @property
    def takes_video(self) -> bool:
        """Whether TorchRL's ``log_video`` works for this kind here (its encoder installed)."""
        return importlib.util.find_spec(LOGGERS[self.kind].video) is not None

    @property
    def takes_images(self) -> bool:
        return LOGGERS[self.kind].images

    def experiment(self, out_dir: str | Path) -> str:
        """A stage directory's experiment name: its path in the run (else its own name)."""
        out, run = Path(out_dir).resolve(), Path(self.run_dir or ".").resolve()
        return out.relative_to(run).as_posix() if out.is_relative_to(run) else out.name


def _clear(cfg: LoggerConfig, experiment: str) -> None:
    """Remove what an earlier, abandoned attempt of this experiment wrote (csv and
    tensorboard append to their files): a stage run afresh must not show two curves."""
    where = cfg.log_dir / experiment
    if cfg.kind == "csv":
        for sub in ("scalars", "videos", "texts"):
            for f in sorted((where / sub).glob("**/*"), reverse=True):
                f.rmdir() if f.is_dir() else f.unlink()
    elif cfg.kind == "tensorboard":  # its own event files only: nested experiments stay
        for f in where.glob("events.out.tfevents.*"):
            f.unlink()


def make_logger(cfg: LoggerConfig | None, out_dir: str | Path, fresh: bool):
    """TorchRL's logger for the stage writing to ``out_dir`` (None without ``cfg``).

    ``fresh``: the stage starts from scratch (no checkpoint resumed), so what an earlier
    attempt logged to this experiment goes first; a resumed stage appends.
    """
    if cfg is None:
        return None
    from torchrl.record.loggers import get_logger

    experiment = cfg.experiment(out_dir)
    if fresh:
        _clear(cfg, experiment)
    kwargs: dict[str, Any] = {}
    where = cfg.log_dir
    if cfg.kind == "wandb":
        group = Path(cfg.run_dir or ".").resolve().name
        kwargs["wandb_kwargs"] = {"project": "steer-torchrl", "group": group}
    if cfg.kind == "mlflow":  # get_logger's file store: MLflow 3 wants this opt-in for it
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        # The store's every directory is an experiment: the artifacts go beside it.
        where = cfg.log_dir / "mlruns"
        artifacts = (cfg.log_dir / "mlartifacts").resolve().as_uri()
        kwargs["mlflow_kwargs"] = {"artifact_location": artifacts}
    where.mkdir(parents=True, exist_ok=True)
    return get_logger(cfg.kind, str(where), experiment, **kwargs)


def log_row(logger, row: Mapping[str, Any], by: str) -> None:
    """A metrics.csv row's numbers as scalars, at step ``row[by]`` (``epoch``, ``frames``);
    flushed, so a killed run loses nothing it logged."""
    if logger is None:
        return
    step = int(row[by])
    for name, value in row.items():
        if name != by and isinstance(value, int | float):
            logger.log_scalar(name, float(value), step=step)
    logger.flush()


def log_video(logger, name: str, frames: Sequence[np.ndarray], fps: float) -> bool:
    """RGB frames (H x W x 3, uint8) as a video, where the logger takes it; True if logged."""
    kind = _kind(logger)
    if not frames or kind is None or importlib.util.find_spec(LOGGERS[kind].video) is None:
        return False
    import torch

    video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).unsqueeze(0)  # N T C H W
    logger.log_video(name, video.contiguous(), step=0, fps=max(1, math.ceil(fps)))
    logger.flush()
    return True


def log_images(logger, pngs: Sequence[str | Path], step: int = 0) -> list[str]:
    """PNG figures to loggers that take images (tensorboard, wandb, mlflow; the csv logger
    has no images: the PNGs beside it are the figures). Returns the names logged."""
    kind = _kind(logger)
    if kind is None or not LOGGERS[kind].images:
        return []
    import cv2

    names = []
    for png in map(Path, pngs):
        if kind == "mlflow":
            import mlflow

            mlflow.log_artifact(str(png), artifact_path="figures")
        else:
            image = cv2.imread(str(png), cv2.IMREAD_COLOR)[..., ::-1].copy()  # RGB
            if kind == "tensorboard":
                logger.experiment.add_image(png.stem, image, global_step=step, dataformats="HWC")
            else:
                import wandb

                logger.experiment.log({png.stem: wandb.Image(image)})
        names.append(png.stem)
    logger.flush()
    return names


def close_logger(logger) -> None:
    """Flush and close (wandb: finish the run; mlflow: end it)."""
    if logger is None:
        return
    logger.shutdown()
    if _kind(logger) == "mlflow":
        import mlflow

        mlflow.end_run()


def _kind(logger) -> str | None:
    from torchrl.record.loggers import CSVLogger, MLFlowLogger, TensorboardLogger, WandbLogger

    for kind, cls in (("csv", CSVLogger), ("tensorboard", TensorboardLogger),
                      ("wandb", WandbLogger), ("mlflow", MLFlowLogger)):  # fmt: skip
        if isinstance(logger, cls):
            return kind
    return None
