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

``threshold_rule`` = ``"prevention"`` (not the paper's, which says only "a predefined
threshold") calibrates for acting in time instead: the threshold reaches ``unsafe_recall`` of
the *pre-accident* states, the instructor's safe-labelled states within ``pre_accident``
decisions before an unsafe label (:func:`pre_accident_states`: the car about to leave the road),
lowered where it would take over on more than ``false_takeover_cap`` of safe driving (the other
safe-labelled states). The labels S trains on stay as they were; the pre-accident states come
from the recording's own labels, not from ``lookahead``'s. Both rules' test figures are
reported whichever one chooses: ``test_pre_accident_recall`` and ``test_false_takeovers``.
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

__all__ = [
    "SafetyConfig",
    "THRESHOLD_RULES",
    "calibrate",
    "choose_threshold",
    "lookahead_labels",
    "pre_accident_states",
    "prevention_threshold",
    "safety",
    "training_labels",
    "wilson_interval",
]

#: how the threshold is chosen: recall of unsafe-labelled states (the paper's labels), or of
#: the states just before the car leaves the road with a cap on false takeovers
THRESHOLD_RULES = ("unsafe", "prevention")


@dataclasses.dataclass
class SafetyConfig(RewardConfig):
    """Stage 4's settings: stage 3's, plus the threshold rule.

    Attributes:
        unsafe_recall: fraction of unsafe validation states that must fall below the threshold.
        required_accuracy: the accuracy the 95% interval's lower bound must clear.
        lookahead: decisions ahead an unsafe label reaches back (:func:`lookahead_labels`);
            0 is the paper's labels.
        threshold_rule: ``"unsafe"`` (``unsafe_recall`` of the unsafe-labelled states) or
            ``"prevention"`` (``unsafe_recall`` of the pre-accident states, capped by
            ``false_takeover_cap``; :func:`prevention_threshold`).
        pre_accident: the decisions before an unsafe label that count as pre-accident.
        false_takeover_cap: the most of safe driving the prevention threshold may take over.
    """

    cnn: CNNConfig = dataclasses.field(default_factory=lambda: CNNConfig(head="safety"))
    unsafe_recall: float = ranged(0.95, ge=0.0, le=1.0, what="a fraction of unsafe states")
    required_accuracy: float = ranged(0.9, ge=0.0, le=1.0, what="an accuracy")
    lookahead: int = ranged(0, ge=0, what="decisions")
    threshold_rule: str = "unsafe"
    pre_accident: int = ranged(5, ge=1, what="decisions")
    false_takeover_cap: float = ranged(0.05, ge=0.0, le=1.0, what="a fraction of safe states")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.threshold_rule not in THRESHOLD_RULES:
            raise ValueError(
                f"stage.safety_threshold_rule must be one of {list(THRESHOLD_RULES)}, "
                f"got {self.threshold_rule!r}"
            )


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


def pre_accident_states(
    label: torch.Tensor, has_label: torch.Tensor, episode: torch.Tensor, k: int
) -> torch.Tensor:
    """Where the car is about to leave the road: the safe-labelled states (+1, in recording
    order) with an unsafe label within ``k`` decisions ahead in the same ``episode``.

    Examples:
        >>> label = torch.tensor([1, 1, 1, -1, -1, 1, 1, -1])
        >>> episode = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1])
        >>> has = torch.ones(8, dtype=torch.bool)
        >>> pre_accident_states(label, has, episode, 2).int().tolist()
        [0, 1, 1, 0, 0, 0, 1, 0]
    """
    return has_label & (label > 0) & (lookahead_labels(label, has_label, episode, k) < 0)


def prevention_threshold(
    scores: torch.Tensor, pre_accident: torch.Tensor, safe: torch.Tensor, recall: float, cap: float
) -> float:
    """The lowest threshold with P(S < t | pre-accident) >= ``recall``, lowered where more than
    ``cap`` of the ``safe`` states would fall below it (the cap wins). Without a pre-accident
    state the recall is of nothing: only the cap sets it.

    Examples:
        >>> s = torch.tensor([-0.9, -0.4, -0.1, 0.2, 0.5, 0.6, 0.8, 0.9])
        >>> pre = torch.tensor([0, 1, 1, 0, 0, 0, 0, 0], dtype=torch.bool)
        >>> safe = torch.tensor([0, 0, 0, 1, 1, 1, 1, 1], dtype=torch.bool)
        >>> round(prevention_threshold(s, pre, safe, recall=1.0, cap=0.0), 3)  # both warned
        -0.1
        >>> prevention_threshold(s, pre, safe, recall=1.0, cap=0.0) > -0.1
        True
        >>> s[3] = -0.3  # a safe state scored between them, and no false takeover allowed:
        >>> round(prevention_threshold(s, pre, safe, recall=1.0, cap=0.0), 3)
        -0.3
    """
    n_pre = int(pre_accident.sum())
    t = choose_threshold(scores[pre_accident], -torch.ones(n_pre), recall) if n_pre else math.inf
    ok = scores[safe].sort().values
    m = math.floor(cap * len(ok))  # at most m safe states strictly below ok[m]
    if m < len(ok):
        t = min(t, float(ok[m]))
    return t if math.isfinite(t) else 1.0 + 1e-6  # nothing caps it: every score is below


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


def training_labels(data: FrameDataset, cfg: SafetyConfig) -> FrameDataset:
    """``data`` with the labels S trains on: :func:`lookahead_labels` where ``cfg.lookahead``
    is set (a shallow copy: the caller's dataset keeps its labels), else ``data`` itself."""
    if not cfg.lookahead:
        return data
    meta = data.meta
    data = copy.copy(data)
    data.meta = meta.clone(recurse=False)
    data.meta["label"] = lookahead_labels(
        meta["label"], meta["has_label"], meta["episode"], cfg.lookahead
    )
    return data


def calibrate(
    model: torch.nn.Module,
    data: FrameDataset,
    labelled: FrameDataset,
    val_idx: torch.Tensor,
    cfg: SafetyConfig,
) -> tuple[float, dict[str, Any]]:
    """S's threshold by ``cfg.threshold_rule`` on alternate validation blocks of ``val_idx``, and
    its figures on the others: :func:`classification_report` against ``data``'s labels (the
    ones S trained on), and, against ``labelled``'s (the recording's own), the pre-accident
    states warned and the safe driving taken over. Stage 4 ends with it; so does a
    recalibration of a trained S (``tools/safety_threshold.py``)."""
    meta = labelled.meta
    pre = pre_accident_states(meta["label"], meta["has_label"], meta["episode"], cfg.pre_accident)
    safe = meta["has_label"] & (meta["label"] > 0) & ~pre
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
    if cfg.threshold_rule == "prevention":
        threshold = prevention_threshold(
            s_cal, pre[calib], safe[calib], cfg.unsafe_recall, cfg.false_takeover_cap
        )
    else:
        threshold = choose_threshold(s_cal, data.meta["label"][calib], cfg.unsafe_recall)
    report: dict[str, Any] = classification_report(s_test, data.meta["label"][test], threshold)
    report["accepted"] = report["accuracy_ci95_low"] >= cfg.required_accuracy
    below, pre_t, safe_t = s_test < threshold, pre[test], safe[test]
    report["pre_accident_recall"] = float(below[pre_t].float().mean()) if pre_t.any() else 0.0
    report["false_takeovers"] = float(below[safe_t].float().mean()) if safe_t.any() else 0.0
    report["pre_accident_states"] = int(pre_t.sum())
    return threshold, report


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
    labelled, data = data, training_labels(data, cfg)  # pre-accident states: the recording's
    model, metrics, val_idx = train_label_network(
        "safety", "safety", cfg, data, out_dir, policy, progress, logger
    )
    threshold, report = calibrate(model, data, labelled, val_idx, cfg)
    metrics = {
        **metrics, "threshold": threshold, "threshold_rule": cfg.threshold_rule,
        **{f"test_{k}": v for k, v in report.items()},
    }  # fmt: skip
    path = save_network(
        model, out_dir / "safety.pt", "safety", metrics, extra={"threshold": threshold}
    )
    return {"artifact": str(path), **metrics}
