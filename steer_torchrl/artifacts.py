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
from steer_torchrl.transforms import LearnedReward, SafetyArbiter

__all__ = [
    "cnn_config_dict",
    "learned_reward_from_artifact",
    "load_network",
    "random_networks",
    "safety_arbiter_from_artifacts",
    "safety_threshold",
    "save_network",
]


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


def safety_threshold(art: dict, override: float | None = None, path: str | Path = "") -> float:
    """The safety module's threshold: ``override`` where one is given, else the one stage 4
    chose (``safety.pt``'s ``extra``, ``art`` as :func:`load_network` returns it).

    Examples:
        >>> safety_threshold({"extra": {"threshold": 0.1}}), safety_threshold({}, 0.5)
        (0.1, 0.5)
    """
    if override is not None:
        return float(override)
    if "threshold" not in art.get("extra", {}):
        raise ArtifactError(
            f"{path or 'the safety network'}: no threshold in the safety network's artifact; "
            "give one (threshold=...) or re-run stage 4, which stores it"
        )
    return float(art["extra"]["threshold"])


def learned_reward_from_artifact(
    path: str | Path, in_key: str = "observation", out_key: str = "reward"
) -> LearnedReward:
    """:class:`~steer_torchrl.transforms.LearnedReward` with R read from ``reward.pt`` (stage 3).

    The target of :class:`~steer_torchrl.transforms.learned_reward.LearnedRewardConfig`.

    Examples:
        >>> import tempfile
        >>> from steer_torchrl.models import PaperCNN
        >>> path = save_network(PaperCNN(head="reward"), tempfile.mkdtemp() + "/r.pt", "reward")
        >>> learned_reward_from_artifact(path).out_keys
        ['reward']
    """
    net, _ = load_network(path, head="reward", what="reward network")
    return LearnedReward(net, in_key=in_key, out_key=out_key)


def safety_arbiter_from_artifacts(
    safety: str | Path,
    policy: str | Path,
    threshold: float | None = None,
    hold: int = 0,
    in_key: str = "observation",
    action_key: str = "action",
) -> SafetyArbiter:
    """:class:`~steer_torchrl.transforms.SafetyArbiter` with S from ``safety.pt`` and P from
    ``policy.pt``; ``threshold=None`` takes the one stage 4 chose (``safety.pt``'s ``extra``).

    The target of :class:`~steer_torchrl.transforms.safety_arbiter.SafetyArbiterConfig`.

    Examples:
        >>> import tempfile
        >>> from steer_torchrl.models import PaperCNN
        >>> d = tempfile.mkdtemp()
        >>> s = save_network(PaperCNN(head="safety"), d + "/s.pt", "safety", {}, {"threshold": 0.1})
        >>> p = save_network(PaperCNN(head="policy"), d + "/p.pt", "imitation")
        >>> safety_arbiter_from_artifacts(s, p).threshold  # stage 4's
        0.1
        >>> safety_arbiter_from_artifacts(s, p, threshold=0.5).threshold
        0.5
    """
    s, art = load_network(safety, head="safety", what="safety network")
    p, _ = load_network(policy, head="policy", what="policy network")
    threshold = safety_threshold(art, threshold, safety)
    return SafetyArbiter(s, p, threshold, hold=hold, in_key=in_key, action_key=action_key)


def random_networks(directory: str | Path, threshold: float, seed: int = 3) -> dict[str, str]:
    """Randomly initialised P, R and S artifacts in ``directory`` (torch seed ``seed``), S's
    stored threshold ``threshold``: stage 5 without training stages 1-4, for tests and benches
    (2 makes every state unsafe; 0.05 splits S's random scores). Returns their paths by name.

    Examples:
        >>> import tempfile
        >>> sorted(random_networks(tempfile.mkdtemp(), threshold=0.05))
        ['policy', 'reward', 'safety']
    """
    import torch

    torch.manual_seed(seed)
    directory = Path(directory)
    return {
        name: str(save_network(PaperCNN(head=head), directory / f"{name}.pt", stage, extra=extra))
        for name, head, stage, extra in (
            ("policy", "policy", "imitation", {}),
            ("reward", "reward", "reward_induction", {}),
            ("safety", "safety", "safety", {"threshold": threshold}),
        )
    }
