"""Stage 1, unsupervised features (paper section 1, proposed there and not built): the encoder F0.

A convolutional autoencoder on unlabeled recordings; its encoder has exactly P's convolution
stack, so stage 2 can start from it (``ImitationConfig.encoder_layers``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from steer_torchrl.artifacts import save_network
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig, ConvAutoencoder
from steer_torchrl.stages.fit import TrainConfig, fit, seed_everything, split

__all__ = ["UnsupervisedConfig", "unsupervised"]


@dataclasses.dataclass
class UnsupervisedConfig:
    """Stage 1's settings (the autoencoder's encoder is P's convolutions)."""

    train: TrainConfig = dataclasses.field(
        default_factory=lambda: TrainConfig(epochs=3, select="neg_loss")
    )
    cnn: CNNConfig = dataclasses.field(
        default_factory=lambda: CNNConfig(head="policy", dropout=0.0)
    )


def reconstruction_loss(
    model: torch.nn.Module, batch: TensorDict
) -> tuple[torch.Tensor, dict[str, float]]:
    loss = model.loss(batch["observation"])
    return loss, {"neg_loss": -float(loss.detach())}


def unsupervised(
    cfg: UnsupervisedConfig,
    data: FrameDataset,
    out_dir: str | Path,
    progress: bool = True,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train the autoencoder on any recordings (labels ignored); writes ``out_dir/encoder.pt``
    (``logger``: also log each epoch's metrics there)."""
    out_dir = Path(out_dir)
    seed_everything(cfg.train.seed)
    model = ConvAutoencoder(cfg.cnn)
    train_idx, val_idx = split(data, cfg.train)
    result = fit(
        "unsupervised",
        model,
        data,
        train_idx,
        val_idx,
        reconstruction_loss,
        cfg.train,
        out_dir,
        progress,
        logger=logger,
    )
    metrics = {
        "val_reconstruction_mse": -result["best"]["neg_loss"],
        "best_epoch": result["best_epoch"],
    }
    path = save_network(model, out_dir / "encoder.pt", "unsupervised", metrics)
    return {"artifact": str(path), **metrics}
