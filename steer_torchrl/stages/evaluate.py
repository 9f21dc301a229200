"""Closed-loop evaluation: let a policy drive and count what the truth says happened.

Accidents are truth events (leaving the road, a crash), the paper's "critical driving
mistakes"; restarts are RestartDetector's (stuck or wrong way, from pixels). Driving goes on
across restarts until the game time is used up, as the paper's agent kept driving.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.threads import torch_threads

__all__ = ["drive_policy", "lead_times", "takeover_segments"]


def drive_policy(
    policy,
    env_cfg: EnvConfig | None = None,
    seconds: float = 300.0,
    seeds: Iterable[int] = range(10),
    reward: TensorDictModuleBase | None = None,
    progress: bool = True,
    desc: str = "evaluating policy",
) -> list[dict[str, Any]]:
    """Drive ``policy`` (``td -> td`` writing ``action`` from ``observation``) once per seed.

    Args:
        policy: e.g. ``make_policy_module(P)`` (greedy under the deterministic exploration
            type) or stage 5's ``SafeAgent.deployed(...)`` (greedy Q with its safety module).
        env_cfg: the env (``network_input`` is switched on).
        seconds: game time per run.
        seeds: one run per seed (the same seed, the same start: fixed starts).
        reward: a learned reward module; its mean over the visited states is reported
            (scored in batches of 64 states, off the decision path).
        progress: show a progress bar.
        desc: the bar's label.

    Returns:
        One dict per run: ``seed``, ``decisions``, ``accidents``, ``off_road_events``,
        ``crash_events``, ``restarts`` (and by reason: ``restarts_stuck``,
        ``restarts_wrong_way``), ``takeovers`` (decisions the policy's safety module drove,
        if it writes ``("safety", "takeover")``), ``in_designated_lane`` (fraction),
        ``mean_reward``, and :func:`lead_times`' figures (did a safety module act before
        each accident; did P recover).
    """
    import dataclasses

    from steer_torchrl.transforms.restart_detector import RESTART_STUCK, RESTART_WRONG_WAY

    env_cfg = dataclasses.replace(env_cfg or EnvConfig(), network_input=True)
    seeds = list(seeds)
    steps = int(round(seconds * env_cfg.game.decision_hz))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps * len(seeds), desc=desc, unit="step", leave=False)
    runs = []
    for seed in seeds:
        env = make_env(env_cfg)
        env.set_seed(seed)
        td = env.reset()
        c = dict.fromkeys(("off", "crash", "restarts", "stuck", "wrong", "lane", "takeovers"), 0)
        rewards: list[float] = []
        pending: list[torch.Tensor] = []  # observations still to score with R
        trace: dict[str, list[bool]] = {"takeover": [], "accident": [], "restart": [],
                                        "on_road": []}  # per decision: the lead-time data  # fmt: skip

        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), torch_threads(1):
            for _ in range(steps):
                td = policy(td)
                if reward is not None:
                    pending.append(td["observation"].clone())
                    if len(pending) == 64:
                        _score(reward, pending, rewards)
                td, nxt = env.step_and_maybe_reset(td)
                truth = td["next", "truth"]
                c["off"] += int(truth["off_road_event"])
                c["crash"] += int(truth["crash_event"])
                c["lane"] += int(truth["in_designated_lane"])
                c["restarts"] += int(td["next", "done"])
                reason = int(td["next", "restart_reason"])
                c["stuck"] += reason == RESTART_STUCK
                c["wrong"] += reason == RESTART_WRONG_WAY
                took = bool(td.get(("safety", "takeover"), torch.zeros(1)).any())
                c["takeovers"] += took
                trace["takeover"].append(took)
                trace["accident"].append(bool(truth["off_road_event"] or truth["crash_event"]))
                trace["restart"].append(bool(td["next", "done"]))
                trace["on_road"].append(bool(truth["on_road"]))
                td = nxt
                if bar is not None:
                    bar.update(1)
            if reward is not None:
                _score(reward, pending, rewards)
        env.close()
        runs.append(
            {
                "seed": seed,
                "decisions": steps,
                "accidents": c["off"] + c["crash"],
                "off_road_events": c["off"],
                "crash_events": c["crash"],
                "restarts": c["restarts"],
                "restarts_stuck": c["stuck"],
                "restarts_wrong_way": c["wrong"],
                "takeovers": c["takeovers"],
                "in_designated_lane": c["lane"] / steps,
                "mean_reward": sum(rewards) / len(rewards) if rewards else None,
                **lead_times(**trace),
            }
        )
    if bar is not None:
        bar.close()
    return runs


def takeover_segments(takeover: list[bool]) -> list[tuple[int, int]]:
    """(first, last) decision of each run of consecutive takeovers.

    Examples:
        >>> takeover_segments([False, True, True, False, True])
        [(1, 2), (4, 4)]
    """
    out, i, n = [], 0, len(takeover)
    while i < n:
        if not takeover[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and takeover[j + 1]:
            j += 1
        out.append((i, j))
        i = j + 1
    return out


def lead_times(
    takeover: list[bool],
    accident: list[bool],
    restart: list[bool],
    on_road: list[bool],
    window: int = 40,
    ahead: int = 5,
) -> dict[str, Any]:
    """Whether the safety module acted before each accident, from one run's decisions in order.

    * ``lead_times``: per accident, the decisions from the first takeover among the ``window``
      before it to the accident (0: none in the window);
    * ``accidents_warned``: accidents with a takeover at least ``ahead`` decisions before
      (0.5 s at 10 Hz);
    * ``takeover_segments`` / ``recovered``: runs of consecutive takeovers, and those that
      ended with the car on the road and no restart during them or at their end (P brought it
      back);
    * ``clean_takeovers``: takeover decisions that no accident follows within ``window``
      (false takeovers, where the driving was clean).

    Examples:
        >>> t = [False, True, True, True, False, False, False, True, False]
        >>> a = [False, False, False, False, True, False, False, False, False]
        >>> out = lead_times(t, a, [False] * 9, [True] * 9, window=4, ahead=2)
        >>> out["lead_times"], out["accidents_warned"], out["takeover_segments"], out["recovered"]
        ([3], 1, 2, 2)
        >>> out["clean_takeovers"]  # the takeover at 7: no accident in the 4 decisions after
        1
    """
    n = len(takeover)
    leads = []
    for t in (i for i in range(n) if accident[i]):
        before = [i for i in range(max(0, t - window), t + 1) if takeover[i]]
        leads.append(t - before[0] if before else 0)
    segments = takeover_segments(takeover)
    recovered = sum(on_road[j] and not any(restart[i : j + 1]) for i, j in segments)
    soon = [any(accident[i : i + window + 1]) for i in range(n)]
    return {
        "lead_times": leads,
        "accidents_warned": sum(lead >= ahead for lead in leads),
        "takeover_segments": len(segments),
        "recovered": int(recovered),
        "clean_takeovers": sum(takeover[i] and not soon[i] for i in range(n)),
    }


def _score(reward, pending: list[torch.Tensor], rewards: list[float]) -> None:
    """R of the ``pending`` observations, as one batch, appended to ``rewards``."""
    if pending:
        obs = TensorDict(observation=torch.stack(pending), batch_size=[len(pending)])
        rewards.extend(reward(obs)["reward"].reshape(-1).tolist())
        pending.clear()
