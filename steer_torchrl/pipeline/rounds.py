"""Rounds: stages 3 and 5 repeated, each round labelling the states the current agent visits.

Paper section 1: "stages three and five can be iteratively repeated". With ``rounds: N`` a
recipe's graph is its own stages (round 1) followed, for each round ``k = 2..N``, by
``round_k/record_reward``, ``round_k/reward_induction`` and ``round_k/rl`` (:func:`expand`). In
round ``k`` the instructor labels the states that round ``k-1``'s agent visits (the Q of arm
``rounds_arm``, greedy, with the labeller's exploration bursts and, for a safety arm, P taking
over while S is below its threshold: :meth:`~steer_torchrl.rl.SafeAgent.deployed`); R is
trained on the labels of rounds ``1..k`` together; stage 5 runs again on that R. A round's
artifacts are in ``<run_dir>/round_k/<stage>/`` (:func:`~steer_torchrl.pipeline.paths.round_name`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from steer_torchrl.artifacts import load_network, safety_threshold
from steer_torchrl.pipeline.configs import (
    logger_of,
    recording_config_of,
    reward_config_of,
    stage5_seed,
)
from steer_torchrl.pipeline.nodes import STAGE_OF, STAGES, StageDef, record_section, rl_stage
from steer_torchrl.pipeline.paths import ARTIFACTS, q_path, recordings, round_name
from steer_torchrl.stages import reward_induction
from steer_torchrl.stages.recording import agent_labeller, session

__all__ = [
    "ROUND_STAGES",
    "Node",
    "expand",
    "record_watching_agent",
    "reward_from_rounds",
    "round_stages",
]

#: The stages a round repeats, in order.
ROUND_STAGES = ("record_reward", "reward_induction", "rl")


@dataclasses.dataclass(frozen=True)
class Node:
    """A stage of the expanded graph: ``name`` is also its directory under the run.

    Attributes:
        name: ``imitation``, or ``round_2/rl`` for a repeated stage.
        stage: the stage it runs (a key of :data:`~steer_torchrl.pipeline.nodes.STAGES`).
        round: 1 for the recipe's own stages, ``k`` for ``round_k/...``.
        sdef: what it needs, makes and depends on. In a round's inputs, ``key<`` is the
            previous round's artifact and ``key*`` every round's up to this one (a list);
            a plain ``key`` is the latest round's that has it (``policy``: round 1's).
    """

    name: str
    stage: str
    round: int
    sdef: StageDef

    @property
    def needs(self) -> list[str]:
        """The inputs in words: ``reward_labels (rounds 1-2)``, ``q (round 1)``, ``policy``."""
        if self.round == 1:
            return list(self.sdef.inputs)
        k, out = self.round, []
        for key, mark in self.sdef.input_marks():
            if mark == "*":
                out.append(f"{key} (rounds 1-{k})")
            elif mark == "<":
                out.append(f"{key} (round {k - 1})")
            elif STAGE_OF[key] in ROUND_STAGES:
                out.append(f"{key} (round {k})")
            else:
                out.append(key + mark)
        return out


def record_watching_agent(
    cfg: DictConfig, path: Path, q: Path, arm: str, policy: Path, safety: Path,
    seed: int, who: str, progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """The instructor labels, into ``path``, the states that arm ``arm``'s agent (its Q at
    ``q``, with the safety module for a safety arm) visits: a round's ``record_reward``.

    Used by the recipe's rounds.
    """
    from steer_torchrl.rl import RLConfig, SafeAgent
    from steer_torchrl.rl.anchor import anchor_of

    q_net, q_art = load_network(q, head="q", what=f"Q of arm {arm!r}")
    s = p = None
    threshold = 0.0
    rl_cfg = RLConfig(arm=arm, frames_per_batch=1, anchor_tau=cfg.rl.anchor_tau,
                      anchor_beta=cfg.rl.anchor_beta)  # fmt: skip
    if rl_cfg.uses_safety or rl_cfg.anchoring:
        p, _ = load_network(policy, head="policy")
    if rl_cfg.uses_safety:
        s, art = load_network(safety, head="safety")
        threshold = safety_threshold(art, cfg.rl.safety_threshold, safety)
    anchor = anchor_of(q_art["metrics"], rl_cfg.anchor)  # the one Q acted with last
    driver = SafeAgent.deployed(q_net, s, p, threshold, cfg.rl.safety_hold, anchor=anchor)
    rcfg = recording_config_of(cfg)
    labeller = agent_labeller(driver, who, cfg.record.explore, seed)
    info = session(
        rcfg, "reward-labels", path.parent, path.name, cfg.record.reward_frames,
        track=cfg.env.game.track, seed=seed, stage=str(path.parent.name),
        frames_key="reward_frames", from_key="reward_from", watched=driver,
        labeller=None if rcfg.keyboard else labeller, progress=progress,
    )  # fmt: skip
    return {
        "samples": info["samples"], "episodes": info["episodes"], "labels": info["labels"],
        "driver": who, "instructor": info.get("instructor", ""),
        "takeover_fraction": round(driver.takeovers / max(1, driver.decisions), 4),
    }  # fmt: skip


def reward_from_rounds(
    cfg: DictConfig, out: Path, label_artifacts: list[Path], policy: Path, progress: bool = True
) -> dict[str, Any]:
    """R trained on the labels of several rounds together, from P's trunk: a round's
    ``reward_induction``; ``cfg.seed`` seeds it."""
    from steer_torchrl.data.frames import FrameDataset
    from steer_torchrl.pipeline.configs import env_of

    paths = recordings(list(label_artifacts))
    data = FrameDataset.from_recordings(paths, env_of(cfg), progress=progress, scratch_dir=out)
    res = reward_induction(
        reward_config_of(cfg), data, out, policy, progress, logger=logger_of(cfg)
    )
    return {**res, "union_samples": len(data), "label_recordings": [str(p) for p in paths]}


def _record_agent(k: int):
    def run(cfg: DictConfig, out: Path, inputs: dict[str, Any], progress: bool) -> dict[str, Any]:
        arm = cfg.rounds_arm
        return record_watching_agent(
            cfg, out / "reward-labels.mcap", q_path(inputs["q"], arm), arm,
            inputs["policy"], inputs["safety"],
            seed=stage5_seed(cfg) + 1000 * (k - 1),  # other episodes and bursts than round 1's
            who=q_path(round_name(ARTIFACTS["q"], k - 1), arm).as_posix(), progress=progress,
        )  # fmt: skip

    return run


def _reward_union(cfg: DictConfig, out: Path, inputs: dict[str, Any], progress: bool):
    cfg = cfg.copy()
    cfg.seed = stage5_seed(cfg)  # a round continues its stage 5's run, seed included
    return reward_from_rounds(cfg, out, inputs["reward_labels"], inputs["policy"], progress)


def _rl_judged(cfg: DictConfig, out: Path, inputs: dict[str, Any], progress: bool):
    """A round's stage 5 on its own R, every arm also judged by round 1's
    (``avg_judge_reward``), so rewards compare across rounds."""
    rewards = inputs["reward"]
    return rl_stage(cfg, out, {**inputs, "reward": rewards[-1]}, progress, judge=rewards[0])


def round_stages(k: int) -> dict[str, StageDef]:
    """The stages of round ``k >= 2``, by the stage they repeat.

    Design choices (the paper says only that stages 3 and 5 "can be iteratively repeated"):

    * R of round ``k`` is trained on the union of rounds ``1..k``'s labels, from P's trunk as
      in round 1: the labels P's states earned stay true, and the new ones cover the states
      the agent drifts into, which is the point of a round; starting again from P's trunk
      (not from round ``k-1``'s R) keeps R a function of its labels, not of the path of rounds.
    * Q of round ``k`` starts afresh from the same initialisation as round 1 (IL arms: P's
      trunk, then policy evaluation): round ``k-1``'s Q estimated the returns of another
      reward, so its values would be wrong under the new R, and every round then gets the
      same budget from the same start, so rounds are compared on the reward alone.
      Continuing from round ``k-1``'s Q would need a Q-initialisation input in
      :func:`steer_torchrl.rl.rl`, which it does not have. Every arm is also judged by
      round 1's R (``avg_judge_reward``).
    * A round continues its stage 5's run: its labelling and its R are seeded by stage 5's
      seed (``rl.seed``, else ``seed``: :func:`~steer_torchrl.pipeline.configs.stage5_seed`),
      so a sweep of ``rl.seed`` repeats the rounds per seed, each on its own agents.
    """
    rl = STAGES["rl"]
    return {
        "record_reward": StageDef(
            _record_agent(k), ("policy", "safety", "q<"), ("reward_labels",),
            ("env", *record_section("reward"), "instructor.kind", "seed", "rl.seed", "rounds_arm",
             "rl.safety_threshold", "rl.safety_hold"),
            f"round {k}: the instructor labels states round {k - 1}'s agent (rounds_arm) visits",
        ),
        "reward_induction": StageDef(
            _reward_union, ("reward_labels*", "policy"), ("reward",),
            (*STAGES["reward_induction"].settings, "rl.seed"),
            f"round {k}: R(s) from the labels of rounds 1-{k} (MSE), from P's trunk",
        ),
        "rl": StageDef(
            _rl_judged, ("policy", "reward*", "safety"), ("q",), rl.settings,
            f"round {k}: stage 5 again on round {k}'s R, Q afresh from its arm's init, per arm",
        ),
    }  # fmt: skip


def expand(stages: list[str], rounds: int = 1) -> list[Node]:
    """The recipe's stages (round 1), then :data:`ROUND_STAGES` for each round ``2..rounds``."""
    nodes = [Node(s, s, 1, STAGES[s]) for s in stages]
    for k in range(2, rounds + 1):
        defs = round_stages(k)
        nodes += [Node(round_name(s, k), s, k, defs[s]) for s in ROUND_STAGES]
    return nodes
