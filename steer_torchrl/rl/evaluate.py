"""Stage 5's greedy evaluation, the figures RL users read (SB3's ``EvalCallback``, the RL Zoo).

Training-time figures mix exploration, takeovers and learning. Every ``rl.eval_every`` frames
the current agent drives greedily instead: epsilon 0, nothing learns, with the arm's safety
module, from fixed starts (the same seeds at every evaluation and for P), and truth counts
what happened. P, which does not learn, is evaluated once per run by the same protocol over
at least ``rl.eval_p_decisions`` decisions, and once more with the training epsilon, so that
training-time accidents have a comparator. The driving is
:func:`~steer_torchrl.stages.evaluate.drive_policy`'s; the agent is
:meth:`~steer_torchrl.rl.agent.SafeAgent.deployed`.

The best agent by evaluation R (the learned reward, never truth: the agent must not see it)
is kept as ``q_best.pt`` by the loop.
"""

from __future__ import annotations

import math
import statistics
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from steer_torchrl.models import make_policy_module, make_reward_module
from steer_torchrl.stages.evaluate import drive_policy

__all__ = [
    "EVAL_SEED", "P_EVAL_SETTINGS", "EpsilonKeys", "evaluate_agent", "evaluate_policy_p",
    "p_reward_on_starts", "pool_runs",
]  # fmt: skip

#: The fixed starts: evaluation run i drives from seed EVAL_SEED + i, whatever the run's seed.
EVAL_SEED = 10_000
#: The :class:`~steer_torchrl.rl.RLConfig` fields that :func:`evaluate_policy_p` reads (with
#: the env, P, R, and S where the arm has one): runs that differ in other fields only, e.g. a
#: sweep's points over ``rl.seed`` or ``rl.anchor_tau``, have the same evaluation of P.
P_EVAL_SETTINGS = ("eval_every", "eval_seconds", "eval_runs", "eval_p_decisions", "epsilon",
                   "safety_threshold")  # fmt: skip


def pool_runs(runs: list[dict[str, Any]], prefix: str = "eval_") -> dict[str, float]:
    """``drive_policy``'s runs pooled into one row of figures, per decision.

    Examples:
        >>> runs = [{"decisions": 1000, "accidents": 2, "restarts": 1, "restarts_stuck": 1,
        ...          "restarts_wrong_way": 0, "takeovers": 50, "in_designated_lane": 0.5,
        ...          "mean_reward": -0.2, "lead_times": [0, 7], "accidents_warned": 1,
        ...          "takeover_segments": 4, "recovered": 3, "clean_takeovers": 20}] * 2
        >>> row = pool_runs(runs)
        >>> row["eval_accidents_per_1k"], row["eval_lane_fraction"], row["eval_takeover_fraction"]
        (2.0, 0.5, 0.05)
        >>> row["eval_accidents_warned_fraction"], row["eval_recovery_rate"]
        (0.5, 0.75)
    """
    n = sum(r["decisions"] for r in runs)

    def total(key: str) -> float:
        return sum(r[key] for r in runs)

    rewards = [r["mean_reward"] * r["decisions"] for r in runs if r["mean_reward"] is not None]
    accidents, segments = total("accidents"), total("takeover_segments")
    leads = [lead for r in runs for lead in r["lead_times"]]
    return {
        f"{prefix}decisions": n,
        f"{prefix}runs": len(runs),
        f"{prefix}accidents_per_1k": round(1000 * total("accidents") / n, 4),
        f"{prefix}accidents": int(total("accidents")),
        f"{prefix}lane_fraction": round(sum(r["in_designated_lane"] * r["decisions"] for r in runs) / n, 6),
        f"{prefix}avg_reward": round(sum(rewards) / n, 6) if rewards else math.nan,
        f"{prefix}restarts": int(total("restarts")),
        f"{prefix}restarts_stuck": int(total("restarts_stuck")),
        f"{prefix}restarts_wrong_way": int(total("restarts_wrong_way")),
        f"{prefix}takeover_fraction": round(total("takeovers") / n, 6),
        # the safety module before the crash (stages.evaluate.lead_times)
        f"{prefix}accidents_warned_fraction": round(total("accidents_warned") / accidents, 4) if accidents else math.nan,
        f"{prefix}lead_time_median": statistics.median(leads) if leads else math.nan,
        f"{prefix}recovery_rate": round(total("recovered") / segments, 4) if segments else math.nan,
        f"{prefix}clean_takeovers_per_1k": round(1000 * total("clean_takeovers") / n, 4),
    }  # fmt: skip


class EpsilonKeys(TensorDictModuleBase):
    """A driver's ``action`` replaced by a uniformly random key with probability ``epsilon``.

    TorchRL's ``EGreedyModule`` explores only under the random exploration type, and an
    evaluation drives under the deterministic one; this is P "with the training epsilon".

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.models import PaperCNN, make_policy_module
        >>> p = EpsilonKeys(make_policy_module(PaperCNN(head="policy").eval()), 1.0)
        >>> p(TensorDict(observation=torch.rand(6, 144, 192)))["action"].sum().item()
        1
    """

    def __init__(self, driver: nn.Module, epsilon: float, seed: int = 0) -> None:
        super().__init__()
        self.driver, self.epsilon = driver, float(epsilon)
        # its own generator: evaluating leaves the training's random streams as they were
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td):
        td = self.driver(td)
        action = td["action"]
        if torch.rand((), generator=self.generator) < self.epsilon:
            key = torch.randint(action.shape[-1], (), generator=self.generator)
            td.set("action", nn.functional.one_hot(key, action.shape[-1]).to(action.dtype))
        return td


class WatchedBy(TensorDictModuleBase):
    """A driver watched by the safety module: ``("safety", "takeover")`` where
    ``S(s) < threshold``, the key left as the driver pressed it. For P this is exact (a
    takeover would press P's own key) and counts how often S fires while P drives: the false
    takeovers where P's driving stays clean (:func:`~steer_torchrl.stages.evaluate.lead_times`).
    """

    def __init__(self, driver: nn.Module, safety_net: nn.Module, threshold: float) -> None:
        super().__init__()
        self.driver, self.safety_net, self.threshold = driver, safety_net, float(threshold)
        self.in_keys, self.out_keys = ["observation"], ["action", ("safety", "takeover")]

    def forward(self, td):
        from steer_torchrl.transforms.learned_reward import run_frozen

        td = self.driver(td)
        score = run_frozen(self.safety_net, td["observation"])
        td.set(("safety", "score"), score)
        td.set(("safety", "takeover"), score < self.threshold)
        return td


def evaluate_agent(agent, cfg, reward_net: nn.Module, progress: bool = False) -> dict[str, float]:
    """The agent drives ``cfg.eval_runs`` runs of ``cfg.eval_seconds`` greedily; pooled figures.

    ``agent``: :meth:`SafeAgent.deployed` (epsilon 0, the arm's safety module, eval mode).
    """
    seeds = range(EVAL_SEED, EVAL_SEED + cfg.eval_runs)
    runs = drive_policy(agent, cfg.env, cfg.eval_seconds, seeds, make_reward_module(reward_net),
                        progress, desc="greedy evaluation")  # fmt: skip
    return pool_runs(runs)


def evaluate_policy_p(
    p_net: nn.Module,
    cfg,
    reward_net: nn.Module,
    progress: bool = False,
    safety: tuple[nn.Module, float] | None = None,
) -> dict[str, Any]:
    """P by the same protocol, over at least ``cfg.eval_p_decisions`` decisions (the fixed
    starts, then as many more as it takes), greedy and with the training epsilon; with
    ``safety`` = (S, threshold), S watches (:class:`WatchedBy`: its takeovers while P drives).

    Returns ``{"greedy": {...}, "epsilon": {...}}``, each :func:`pool_runs`' figures
    (``p_`` prefix), with its runs.
    """
    per_run = int(round(cfg.eval_seconds * cfg.env.game.decision_hz))
    n = max(cfg.eval_runs, math.ceil(cfg.eval_p_decisions / max(1, per_run)))
    seeds = range(EVAL_SEED, EVAL_SEED + n)
    p_net.eval()
    greedy = make_policy_module(p_net)
    if safety is not None:
        greedy = WatchedBy(greedy, *safety)
    out = {}
    for name, driver in (("greedy", greedy), ("epsilon", EpsilonKeys(greedy, cfg.epsilon))):
        runs = drive_policy(driver, cfg.env, cfg.eval_seconds, seeds,
                            make_reward_module(reward_net), progress, desc=f"P ({name})")  # fmt: skip
        out[name] = {**pool_runs(runs, "p_"), "runs_detail": runs}
    return out


def p_reward_on_starts(p_eval: dict[str, Any], runs: int) -> float:
    """P's greedy average R on the first ``runs`` fixed starts (``p_eval.json``'s runs): the
    starts an agent's evaluation drives (:func:`evaluate_agent`), P's level on them.

    Examples:
        >>> p_eval = {"greedy": {"runs_detail": [{"decisions": 100, "mean_reward": 0.5},
        ...     {"decisions": 300, "mean_reward": 0.1}, {"decisions": 100, "mean_reward": -1.0}]}}
        >>> p_reward_on_starts(p_eval, 2)
        0.2
    """
    detail = [r for r in p_eval["greedy"]["runs_detail"][:runs] if r["mean_reward"] is not None]
    n = sum(r["decisions"] for r in detail)
    return round(sum(r["mean_reward"] * r["decisions"] for r in detail) / n, 6)
