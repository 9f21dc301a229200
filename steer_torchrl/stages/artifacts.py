"""Saving and loading the stages' networks: ``encoder.pt``, ``policy.pt``, ``reward.pt``, ...

An artifact is a plain dict (tensors, numbers, strings) so ``torch.load(weights_only=True)``
reads it: ``{"stage", "state_dict", "cnn" (CNNConfig fields), "metrics", "extra"}``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from torch import nn

from steer_torchrl.checkpoint import ArtifactError, load_artifact, save_atomic
from steer_torchrl.models import CNNConfig, ConvAutoencoder, PaperCNN

__all__ = ["cnn_config_dict", "load_network", "save_network"]


def cnn_config_dict(cfg: CNNConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["head"] = cfg.head.value if hasattr(cfg.head, "value") else str(cfg.head)
    d["conv_channels"] = list(cfg.conv_channels)
    return d


def save_network(
    model: nn.Module,
    path: str | Path,
    stage: str,
    metrics: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a network artifact atomically."""
    return save_atomic(
        {
            "stage": stage,
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "cnn": cnn_config_dict(model.cfg),
            "metrics": metrics or {},
            "extra": extra or {},
        },
        path,
    )


def load_network(
    path: str | Path, head: str | None = None, what: str = "network"
) -> tuple[nn.Module, dict]:
    """Rebuild a network from its artifact; ``head`` checks it is the expected kind.

    Returns:
        The network (in eval mode) and the artifact dict (metrics, extra).
    """
    art = load_artifact(path, what)
    try:
        cfg = CNNConfig(**{**art["cnn"], "conv_channels": tuple(art["cnn"]["conv_channels"])})
        model = ConvAutoencoder(cfg) if art.get("stage") == "unsupervised" else PaperCNN(cfg)
        model.load_state_dict(art["state_dict"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise ArtifactError(
            f"{path}: not a steer-torchrl {what} ({err}); re-run its stage"
        ) from None
    if head is not None and art["cnn"]["head"] != head and art.get("stage") != "unsupervised":
        raise ArtifactError(f"{path}: a {art['cnn']['head']} network, expected a {head} network")
    return model.eval(), art
