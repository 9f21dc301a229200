"""Stage 4, the safety module (paper section 5.1): S(s) in [-1, 1] and its threshold.

S is trained like R, on safety labels (+1 on the road facing the right way, -1 otherwise).
The threshold below which the safe policy (P) takes over is chosen on half of the validation
blocks to reach a configured recall of unsafe states; precision, recall, accuracy and a 95%
Wilson interval of the accuracy are reported on the other half.

``lookahead`` = N > 0 (not the paper's: its labels are the state's own) relabels a state unsafe
when an unsafe-labelled state follows it within N decisions of the same episode, from the
instructor's own labels shifted back in time: S then learns to fire before the car leaves
the road, where the safe policy can still keep it on (off the road this game's ground stops
the car within a second, and no key brings it back). The paper trained S "until a
statistical test indicates that this network provides accurate results over test data": here
the module is ``accepted`` when the interval's lower bound clears ``required_accuracy``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import torch

from steer_torchrl.artifacts import save_network
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig
from steer_torchrl.ranges import ranged
from steer_torchrl.stages.reward_induction import RewardConfig, train_label_network

__all__ = ["SafetyConfig", "choose_threshold", "lookahead_labels", "safety", "wilson_interval"]


@dataclasses.dataclass
class SafetyConfig(RewardConfig):
    """Stage 4's settings: stage 3's, plus the threshold rule.

    Attributes:
        unsafe_recall: fraction of unsafe validation states that must fall below the threshold.
        required_accuracy: the accuracy the 95% interval's lower bound must clear.
        lookahead: decisions ahead an unsafe label reaches back (:func:`lookahead_labels`);
            0 is the paper's labels.
    """

    cnn: CNNConfig = dataclasses.field(default_factory=lambda: CNNConfig(head="safety"))
    unsafe_recall: float = ranged(0.95, ge=0.0, le=1.0, what="a fraction of unsafe states")
    required_accuracy: float = ranged(0.9, ge=0.0, le=1.0, what="an accuracy")
    lookahead: int = ranged(0, ge=0, what="decisions")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def lookahead_labels(
    label: torch.Tensor, has_label: torch.Tensor, episode: torch.Tensor, n: int
) -> torch.Tensor:
    """``label`` (+1 / -1, in recording order) with every labelled state made -1 where a
    labelled -1 follows within ``n`` decisions in the same ``episode``.

    Examples:
        >>> label = torch.tensor([1, 1, 1, -1, 1, 1, 1, -1])
        >>> episode = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1])
        >>> has = torch.ones(8, dtype=torch.bool)
        >>> lookahead_labels(label, has, episode, 2).tolist()  # not across episode 0's end
        [1, -1, -1, -1, 1, 1, -1, -1]
        >>> has[2] = False  # an unlabelled state keeps its (unused) label
        >>> lookahead_labels(label, has, episode, 2).tolist()
        [1, -1, 1, -1, 1, 1, -1, -1]
    """
    out = label.clone()
    unsafe = (label < 0) & has_label
    for k in range(1, min(n, len(label) - 1) + 1):
        ahead = torch.zeros_like(unsafe)
        ahead[:-k] = unsafe[k:] & (episode[k:] == episode[:-k])
        out[ahead & has_label] = -1
    return out


def choose_threshold(scores: torch.Tensor, labels: torch.Tensor, recall: float) -> float:
    """The lowest threshold t with P(S < t | unsafe) >= ``recall`` (unsafe: label -1)."""
    unsafe = scores[labels < 0].sort().values
    if len(unsafe) == 0:
        return 0.0
    k = min(len(unsafe) - 1, max(0, math.ceil(recall * len(unsafe)) - 1))
    return float(unsafe[k]) + 1e-6


def classification_report(
    scores: torch.Tensor, labels: torch.Tensor, threshold: float
) -> dict[str, float]:
    """Unsafe-class precision and recall, accuracy and its 95% interval at ``threshold``."""
    pred_unsafe, unsafe = scores < threshold, labels < 0
    tp = int((pred_unsafe & unsafe).sum())
    correct = int((pred_unsafe == unsafe).sum())
    n = len(labels)
    lo, hi = wilson_interval(correct, n)
    return {
        "accuracy": correct / max(1, n),
        "accuracy_ci95_low": lo,
        "accuracy_ci95_high": hi,
        "unsafe_precision": tp / max(1, int(pred_unsafe.sum())),
        "unsafe_recall": tp / max(1, int(unsafe.sum())),
        "takeover_fraction": float(pred_unsafe.float().mean()),
        "samples": n,
    }


def safety(
    cfg: SafetyConfig,
    data: FrameDataset,
    out_dir: str | Path,
    policy: str | Path | None = None,
    progress: bool = True,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train S on safety labels and choose its threshold; writes ``out_dir/safety.pt``
    (``logger``: also log each epoch's metrics there)."""
    out_dir = Path(out_dir)
    if cfg.lookahead:
        meta = data.meta
        data = copy.copy(data)  # the caller's dataset keeps its labels
        data.meta = meta.clone(recurse=False)
        data.meta["label"] = lookahead_labels(
            meta["label"], meta["has_label"], meta["episode"], cfg.lookahead
        )
    model, metrics, val_idx = train_label_network(
        "safety", "safety", cfg, data, out_dir, policy, progress, logger
    )
    # Threshold on alternate validation blocks, report on the others.
    blocks = torch.split(val_idx, cfg.train.block_len)
    calib = torch.cat(blocks[0::2])
    test = torch.cat(blocks[1::2]) if len(blocks) > 1 else calib
    with torch.no_grad():

        def scores(idx):
            return torch.cat(
                [
                    model(data.observation(idx[i : i + 128])).squeeze(-1)
                    for i in range(0, len(idx), 128)
                ]
            )

        s_cal, s_test = scores(calib), scores(test)
    threshold = choose_threshold(s_cal, data.meta["label"][calib], cfg.unsafe_recall)
    report = classification_report(s_test, data.meta["label"][test], threshold)
    report["accepted"] = report["accuracy_ci95_low"] >= cfg.required_accuracy
    metrics = {**metrics, "threshold": threshold, **{f"test_{k}": v for k, v in report.items()}}
    path = save_network(
        model, out_dir / "safety.pt", "safety", metrics, extra={"threshold": threshold}
    )
    return {"artifact": str(path), **metrics}
