"""Stage 5's metrics: each batch's sums, an epoch's ``metrics.csv`` row, the curves' figure.

Truth is read here, for the metrics only: nothing that learns or acts sees it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from steer_torchrl.atomic import atomic_path
from steer_torchrl.devices import module_device
from steer_torchrl.transforms.restart_detector import RESTART_STUCK, RESTART_WRONG_WAY
from steer_torchrl.transforms.safety_arbiter import greedy_keys

__all__ = ["CURVES", "LIVE", "batch_sums", "epoch_row", "plot_rl_curves"]


def batch_sums(
    b, evaluating: bool, p_net: nn.Module | None = None, p_features: int = 0
) -> dict[str, float]:
    """A batch's share of the epoch's figures. Truth is read here, for the curves only.

    With ``p_net``, P's greedy key on the batch's states (batched, on the learner side, a
    fraction of a batch-1 pass per state) is compared with Q's greedy key at decision time
    (``q_p_agreement``): how far Q's policy has moved from P's (at the hand-off after policy
    evaluation, how much of P an IL arm keeps). With ``p_features`` = k > 0, P's first k
    conv blocks are the frozen trunk whose ``features`` the batch carries: P's key from them.
    """
    r, lane = b["next", "reward"].reshape(-1), b["truth", "in_designated_lane"].reshape(-1)
    truth = b["next", "truth"]
    extra = {}
    if p_net is not None:  # while P drives (policy evaluation) its greedy key is the action
        if evaluating:
            keys = b["action"]
        elif p_features:
            with torch.no_grad():
                keys = p_net.from_features(b["features"].to(module_device(p_net)), p_features)
        else:
            keys = greedy_keys(p_net, b["observation"], torch.long)
        agree = b["action_value"].argmax(-1) == keys.argmax(-1).to(b["action_value"].device)
        extra["q_p_agree"] = int(agree.sum())
    return extra | {
        "frames": b.numel(),
        "evaluating": b.numel() * evaluating,
        "reward": float(r.sum()),  # R(s_t) of the states visited
        "judge_reward": float(b.get(("next", "judge_reward"), b["next", "reward"]).sum()),
        "action_value": float(b["action_value"].max(-1).values.sum()),
        "off_road": int(truth["off_road_event"].sum()),
        "crashes": int(truth["crash_event"].sum()),
        "takeovers": int(b.get(("safety", "takeover"), torch.zeros(1)).sum()),
        "restarts": int((b["next", "restart_reason"] > 0).sum()),
        "restarts_stuck": int((b["next", "restart_reason"] == RESTART_STUCK).sum()),
        "restarts_wrong_way": int((b["next", "restart_reason"] == RESTART_WRONG_WAY).sum()),
        "in_lane": int(lane.sum()),
        "agree": int(((r > 0) == lane).sum()),  # R's sign vs the truth's lane label
        "agree_in_lane": int(((r > 0) & lane).sum()),  # R says good where the truth does
        "agree_out_of_lane": int(((r <= 0) & ~lane).sum()),  # R says bad where the truth does
    }


def epoch_row(sums: dict[str, float], epoch: int, frames: int, updates: int) -> dict[str, Any]:
    """The metrics.csv row of an epoch from its sums."""
    n = max(1, sums.get("frames", 0))

    def per(key: str, d: float = n) -> float:
        return round(sums.get(key, 0) / d, 6) if d else float("nan")

    # R's sign recall on each truth class (nan where the epoch has none of it) and their mean:
    # unlike the agreement, an R that says "bad" everywhere scores 0.5, whatever the lane share.
    in_lane = sums.get("in_lane", 0)
    in_recall = per("agree_in_lane", in_lane)
    out_recall = per("agree_out_of_lane", sums.get("frames", 0) - in_lane)
    balanced = round((in_recall + out_recall) / 2, 6)
    return {
        "epoch": epoch,
        "frames": frames,
        "avg_reward": per("reward"),
        "avg_judge_reward": per("judge_reward"),
        "avg_action_value": per("action_value"),
        "accidents": int(sums.get("off_road", 0) + sums.get("crashes", 0)),
        "off_road_events": int(sums.get("off_road", 0)),
        "crash_events": int(sums.get("crashes", 0)),
        "takeover_fraction": per("takeovers"),
        "restarts": int(sums.get("restarts", 0)),
        "restarts_stuck": int(sums.get("restarts_stuck", 0)),
        "restarts_wrong_way": int(sums.get("restarts_wrong_way", 0)),
        "lane_fraction": per("in_lane"),
        "reward_lane_agreement": per("agree"),
        "reward_recall_in_lane": in_recall,
        "reward_recall_out_of_lane": out_recall,
        "reward_lane_balanced": balanced,
        "q_p_agreement": per("q_p_agree") if "q_p_agree" in sums else float("nan"),
        "td_loss": per("loss", sums.get("updates", 0)),
        "updates": updates,
        "policy_evaluation_fraction": per("evaluating"),
        "seconds_per_frame": per("seconds"),
    }


LIVE = ("epoch", "avg_reward", "avg_action_value", "accidents", "takeover_fraction")
CURVES = ("avg_reward", "avg_action_value", "accidents", "takeover_fraction", "restarts",
          "lane_fraction", "reward_lane_balanced", "q_p_agreement", "td_loss")  # fmt: skip


def plot_rl_curves(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """One panel per curve of the paper's RL figures (and the truth-based ones), per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(12, 8))
    epochs = [int(r["epoch"]) for r in rows]
    for ax, key in zip(axes.flat, CURVES):
        ax.plot(epochs, [float(r[key]) for r in rows], "o-", ms=3)
        ax.set_title(key.replace("_", " "), fontsize=9)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
