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
) -> list[dict[str, Any]]:
    """Drive ``policy`` (``td -> td`` writing ``action`` from ``observation``) once per seed.

    Args:
        policy: e.g. ``make_policy_module(P)`` (greedy under the deterministic exploration type).
        env_cfg: the env (``network_input`` is switched on).
        seconds: game time per run.
        seeds: one run per seed.
        reward: a learned reward module; its mean over the visited states is reported.
        progress: show a progress bar.

    Returns:
        One dict per run: ``seed``, ``decisions``, ``accidents``, ``off_road_events``,
        ``crash_events``, ``restarts``, ``in_designated_lane`` (fraction), ``mean_reward``.
    """
    import dataclasses

    env_cfg = dataclasses.replace(env_cfg or EnvConfig(), network_input=True)
    seeds = list(seeds)
    steps = int(round(seconds * env_cfg.game.decision_hz))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps * len(seeds), desc="evaluating policy", unit="step")
    runs = []
    for seed in seeds:
        env = make_env(env_cfg)
        env.set_seed(seed)
        td = env.reset()
        off = crash = restarts = lane = 0
        rewards = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), torch_threads(1):
            for _ in range(steps):
                td = policy(td)
                if reward is not None:
                    rewards.append(float(reward(td.select("observation").clone())["reward"]))
                td, nxt = env.step_and_maybe_reset(td)
                truth = td["next", "truth"]
                off += int(truth["off_road_event"])
                crash += int(truth["crash_event"])
                lane += int(truth["in_designated_lane"])
                restarts += int(td["next", "done"])
                td = nxt
                if bar is not None:
                    bar.update(1)
        env.close()
        runs.append(
            {
                "seed": seed,
                "decisions": steps,
                "accidents": off + crash,
                "off_road_events": off,
                "crash_events": crash,
                "restarts": restarts,
                "in_designated_lane": lane / steps,
                "mean_reward": sum(rewards) / len(rewards) if rewards else None,
            }
        )
    if bar is not None:
        bar.close()
    return runs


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
