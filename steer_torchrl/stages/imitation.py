"""Stage 2, imitation learning (paper section 2): the policy P from demonstrations.

NLL of the demonstrator's key under P's softmax, Adam, dropout, an 80/20 split by blocks of
consecutive frames, and the parameters with the best validation accuracy kept. With an
encoder from stage 1, P's convolutions start from it (the paper's F0). With ``init``, P starts
from a previous policy (DAgger's next round, retrained on demonstrations + corrections).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network, save_network
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig, PaperCNN, init_from
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.stages.fit import TrainConfig, fit, seed_everything, split

__all__ = ["ImitationConfig", "imitation", "policy_loss", "subsample_blocks"]


@dataclasses.dataclass
class ImitationConfig:
    """Stage 2's settings.

    Attributes:
        train: optimisation (paper: Adam, dropout, 80/20, best validation accuracy).
        cnn: the network (paper's defaults).
        data_fraction: use this fraction of the training blocks (the data-needed study).
        encoder_layers: what to copy from a stage-1 encoder when one is given.
    """

    train: TrainConfig = dataclasses.field(default_factory=lambda: TrainConfig(epochs=6))
    cnn: CNNConfig = dataclasses.field(default_factory=lambda: CNNConfig(head="policy"))
    data_fraction: float = ranged(1.0, gt=0.0, le=1.0, what="the fraction of training blocks")
    encoder_layers: tuple[str, ...] = ("features",)

    def __post_init__(self) -> None:
        check_ranges(self)


def policy_loss(model: torch.nn.Module, batch: TensorDict) -> tuple[torch.Tensor, dict[str, float]]:
    """NLL of the recorded key (cross-entropy of P's logits) and the key accuracy."""
    logits = model(batch["observation"])
    target = batch["action"].float().argmax(-1)
    loss = F.cross_entropy(logits, target)
    acc = (logits.argmax(-1) == target).float().mean()
    return loss, {"accuracy": float(acc)}


def subsample_blocks(idx: torch.Tensor, fraction: float, block_len: int, seed: int) -> torch.Tensor:
    """Keep a seeded random ``fraction`` of ``idx``'s blocks of ``block_len`` samples."""
    if fraction >= 1.0:
        return idx
    blocks = torch.split(idx, block_len)
    g = torch.Generator().manual_seed(seed + 7)
    keep = max(1, round(len(blocks) * fraction))
    chosen = torch.randperm(len(blocks), generator=g)[:keep].sort().values
    return torch.cat([blocks[i] for i in chosen.tolist()])


def imitation(
    cfg: ImitationConfig,
    data: FrameDataset,
    out_dir: str | Path,
    encoder: str | Path | None = None,
    progress: bool = True,
    init: str | Path | None = None,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train P on demonstrations; writes ``out_dir/policy.pt`` and the stage's metrics.

    Args:
        cfg: the stage's settings.
        data: the demonstrations as network input (:class:`FrameDataset`).
        out_dir: the stage's directory.
        encoder: a stage-1 ``encoder.pt`` to initialise P's convolutions from.
        progress: show a progress bar.
        init: a ``policy.pt`` to start from (all its parameters; e.g. the previous DAgger
            round's P). Its network shape must match ``cfg.cnn``.
        logger: also log each epoch's metrics there (:mod:`steer_torchrl.loggers`).

    Returns:
        The validation metrics of the kept parameters, the split sizes and the artifact path.
    """
    out_dir = Path(out_dir)
    seed_everything(cfg.train.seed)
    model = PaperCNN(dataclasses.replace(cfg.cnn, head="policy"))
    copied: list[str] = []
    if encoder is not None:
        enc, _ = load_network(encoder, what="encoder")
        copied = init_from(model, enc, cfg.encoder_layers)
    if init is not None:
        start, _ = load_network(init, head="policy", what="policy")
        model.load_state_dict(start.state_dict())
    train_idx, val_idx = split(data, cfg.train)
    train_idx = subsample_blocks(train_idx, cfg.data_fraction, cfg.train.block_len, cfg.train.seed)
    result = fit(
        "imitation",
        model,
        data,
        train_idx,
        val_idx,
        policy_loss,
        cfg.train,
        out_dir,
        progress,
        logger=logger,
    )
    metrics = {
        **result["best"],
        "best_epoch": result["best_epoch"],
        "train_samples": len(train_idx),
        "val_samples": len(val_idx),
        "initialised_from_encoder": bool(copied),
        "initialised_from_policy": init is not None,
    }
    path = save_network(model, out_dir / "policy.pt", "imitation", metrics)
    return {"artifact": str(path), **metrics}
