"""Stage 3, reward induction (paper section 3): R(s) in [-1, 1] from the instructor's labels.

R has P's architecture with one tanh output and starts from P's trunk ("the reward function
learning process utilizes the learned representation F1(s)"); MSE against the +1 / -1 labels;
accuracy is the agreement of R's sign with the label. ``data_fraction`` reproduces the paper's
experiment with 20% of the labels (66% validation accuracy there).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network, save_network
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.errors import UserError
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig, PaperCNN, init_from
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.stages.fit import TrainConfig, fit, seed_everything, split
from steer_torchrl.stages.imitation import subsample_blocks

__all__ = ["RewardConfig", "label_loss", "labelled_split", "reward_induction"]


@dataclasses.dataclass
class RewardConfig:
    """Stage 3's settings (stage 4 uses the same, on safety labels).

    Attributes:
        train: optimisation.
        cnn: the network (one tanh output).
        data_fraction: fraction of the training blocks used (paper's ablation: 0.2).
        init_layers: what R copies from P.
    """

    train: TrainConfig = dataclasses.field(default_factory=lambda: TrainConfig(epochs=6))
    cnn: CNNConfig = dataclasses.field(default_factory=lambda: CNNConfig(head="reward"))
    data_fraction: float = ranged(1.0, gt=0.0, le=1.0, what="the fraction of training blocks")
    init_layers: tuple[str, ...] = ("features", "fc")

    def __post_init__(self) -> None:
        check_ranges(self)


def label_loss(model: torch.nn.Module, batch: TensorDict) -> tuple[torch.Tensor, dict[str, float]]:
    """MSE of the tanh output against the +1 / -1 labels, and the sign accuracy."""
    out = model(batch["observation"]).squeeze(-1)
    label = batch["label"].float()
    loss = torch.mean((label - out) ** 2)
    acc = ((out >= 0) == (label > 0)).float().mean()
    return loss, {"accuracy": float(acc)}


class LabelError(UserError, ValueError):
    """The recordings hold too few labels for a training and a validation split."""


def labelled_split(data: FrameDataset, cfg: RewardConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Block split of the samples, keeping the labelled ones."""
    train_idx, val_idx = split(data, cfg.train)
    train_idx = subsample_blocks(train_idx, cfg.data_fraction, cfg.train.block_len, cfg.train.seed)
    has = data.meta["has_label"]
    train_idx, val_idx = train_idx[has[train_idx]], val_idx[has[val_idx]]
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise LabelError(
            f"{int(has.sum())} of {len(has)} samples are labelled, too few to train and validate "
            "on: record more reward or safety labels (at the keyboard: hold G or B while "
            "labelling)"
        )
    return train_idx, val_idx


def train_label_network(
    stage: str,
    head: str,
    cfg: RewardConfig,
    data: FrameDataset,
    out_dir: Path,
    policy: str | Path | None,
    progress: bool,
    logger: LoggerConfig | None = None,
) -> tuple[PaperCNN, dict[str, Any], torch.Tensor]:
    """Shared by stages 3 and 4: init from P, fit on labels, keep the best validation sign accuracy."""
    seed_everything(cfg.train.seed)
    model = PaperCNN(dataclasses.replace(cfg.cnn, head=head))
    if policy is not None:
        p, _ = load_network(policy, head="policy", what="policy")
        init_from(model, p, cfg.init_layers)
    train_idx, val_idx = labelled_split(data, cfg)
    result = fit(
        stage,
        model,
        data,
        train_idx,
        val_idx,
        label_loss,
        cfg.train,
        out_dir,
        progress,
        logger=logger,
    )
    labels = data.meta["label"][train_idx]
    metrics = {
        **result["best"],
        "best_epoch": result["best_epoch"],
        "train_samples": len(train_idx),
        "val_samples": len(val_idx),
        "train_fraction_pos": round(float((labels > 0).float().mean()), 4),
        "initialised_from_policy": policy is not None,
    }
    return model, metrics, val_idx


def reward_induction(
    cfg: RewardConfig,
    data: FrameDataset,
    out_dir: str | Path,
    policy: str | Path | None = None,
    progress: bool = True,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train R on reward labels; writes ``out_dir/reward.pt``.

    Args:
        cfg: the stage's settings.
        data: labelled samples (:class:`FrameDataset` of reward-label recordings).
        out_dir: the stage's directory.
        policy: P's ``policy.pt`` to initialise R's trunk from.
        progress: show a progress bar.
        logger: also log each epoch's metrics there (:mod:`steer_torchrl.loggers`).
    """
    out_dir = Path(out_dir)
    model, metrics, _ = train_label_network(
        "reward_induction", "reward", cfg, data, out_dir, policy, progress, logger
    )
    path = save_network(model, out_dir / "reward.pt", "reward_induction", metrics)
    return {"artifact": str(path), **metrics}
