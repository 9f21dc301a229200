"""Closed-loop evaluation: let a policy drive and count what the truth says happened.

Accidents are truth events (leaving the road, a crash), the paper's "critical driving
mistakes"; restarts are RestartDetector's (stuck or wrong way, from pixels). Driving goes on
across restarts until the game time is used up, as the paper's agent kept driving.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.stages.node import StageDef, env_of
from steer_torchrl.threads import torch_threads

__all__ = ["drive_policy"]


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
        ``mean_reward``.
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
                c["takeovers"] += int(td.get(("safety", "takeover"), torch.zeros(1)).sum())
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
            }
        )
    if bar is not None:
        bar.close()
    return runs


def _score(reward, pending: list[torch.Tensor], rewards: list[float]) -> None:
    """R of the ``pending`` observations, as one batch, appended to ``rewards``."""
    if pending:
        obs = TensorDict(observation=torch.stack(pending), batch_size=[len(pending)])
        rewards.extend(reward(obs)["reward"].reshape(-1).tolist())
        pending.clear()


def _evaluate(cfg, out, inputs, progress):
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.models import make_policy_module

    p, _ = load_network(inputs["policy"], head="policy")
    seeds = range(1000 + cfg.seed, 1000 + cfg.seed + cfg.stage.eval_runs)
    runs = drive_policy(
        make_policy_module(p), env_of(cfg), cfg.stage.eval_seconds, seeds, progress=progress
    )
    (out / "runs.json").write_text(json.dumps(runs, indent=1))
    clean = sum(r["accidents"] == 0 for r in runs)
    return {
        "runs": len(runs),
        "runs_without_accident": clean,
        "accidents": [r["accidents"] for r in runs],
    }


NODE = StageDef(_evaluate, ("policy",), (), ("env", "stage.eval_seconds", "stage.eval_runs", "seed"),
                "P drives the track; accidents counted from truth")  # fmt: skip
