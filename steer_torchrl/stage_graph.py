"""The stage graph: each stage of the paper as a node with its inputs, outputs and settings.

Every stage module declares its own node (:class:`~steer_torchrl.stages.node.StageDef`):
:mod:`steer_torchrl.stages.recording` the three recording stages, the modules of
:mod:`steer_torchrl.stages` stages 1-4, DAgger and P's evaluation, :mod:`steer_torchrl.rl.stage`
stage 5. This module puts them in the recipe's order, names their artifacts and expands the
rounds; the runner in :mod:`steer_torchrl.recipes` decides which nodes run.

Rounds (paper section 1: "stages three and five can be iteratively repeated"): with
``rounds: N`` a recipe's graph is its own stages (round 1) followed, for each round
``k = 2..N``, by ``round_k/record_reward``, ``round_k/reward_induction`` and ``round_k/rl``
(:func:`expand`). In round ``k`` the instructor labels the states that round ``k-1``'s agent
visits (the Q of arm ``rounds_arm``, greedy, with the labeller's exploration bursts and, for a
safety arm, P taking over while S is below its threshold:
:meth:`~steer_torchrl.rl.SafeAgent.deployed`); R is trained on the labels of rounds ``1..k``
together; stage 5 runs again on that R. A round's artifacts are in ``<run_dir>/round_k/<stage>/``.
"""

from __future__ import annotations

import dataclasses
import importlib

from steer_torchrl.rl import stage as rl_stage
from steer_torchrl.rl.stage import rl_config, run_arms
from steer_torchrl.stages.node import StageDef, recordings
from steer_torchrl.stages.recording import record_watching_agent
from steer_torchrl.stages.reward_induction import reward_from_rounds

__all__ = [
    "ARTIFACTS",
    "ROUND_STAGES",
    "STAGES",
    "STAGE_OF",
    "Node",
    "StageDef",
    "expand",
    "record_watching_agent",
    "recordings",
    "reward_from_rounds",
    "round_name",
    "rl_config",
    "run_arms",
]


def _module(name: str):  # stages/__init__ exports functions of the same names as the modules
    return importlib.import_module(f"steer_torchrl.stages.{name}")


recording, unsupervised, imitation, dagger, evaluate, reward_induction, safety = (
    _module(m)
    for m in ("recording", "unsupervised", "imitation", "dagger", "evaluate",
              "reward_induction", "safety")
)  # fmt: skip

#: Every stage, in the order a recipe lists them (each declared by its own module).
STAGES: dict[str, StageDef] = {
    "record_demos": recording.NODES["record_demos"],
    "unsupervised": unsupervised.NODE,
    "imitation": imitation.NODE,
    "dagger": dagger.NODE,
    "evaluate_policy": evaluate.NODE,
    "record_reward": recording.NODES["record_reward"],
    "reward_induction": reward_induction.NODES["reward_induction"],
    "reward_ablation": reward_induction.NODES["reward_ablation"],
    "record_safety": recording.NODES["record_safety"],
    "safety": safety.NODE,
    "rl": rl_stage.NODE,
}

ARTIFACTS = {
    "demos": "record_demos",  # a recording stage's artifact: its directory of MCAP files
    "encoder": "unsupervised/encoder.pt",
    "policy": "imitation/policy.pt",
    "corrected_policy": "dagger/policy.pt",
    "reward_labels": "record_reward",
    "reward": "reward_induction/reward.pt",
    "reward_ablation": "reward_ablation/reward_ablation.pt",
    "safety_labels": "record_safety",
    "safety": "safety/safety.pt",
    "q": "rl",
}


STAGE_OF = {out: name for name, s in STAGES.items() for out in s.outputs}


# --- Rounds: stages 3 and 5 repeated, each round labelling the states the current agent visits.

#: The stages a round repeats, in order.
ROUND_STAGES = ("record_reward", "reward_induction", "rl")


def round_name(name: str, k: int) -> str:
    """``name`` (a stage, or an artifact's path) in round ``k``; round 1 is the recipe's own."""
    return name if k == 1 else f"round_{k}/{name}"


@dataclasses.dataclass(frozen=True)
class Node:
    """A stage of the expanded graph: ``name`` is also its directory under the run.

    Attributes:
        name: ``imitation``, or ``round_2/rl`` for a repeated stage.
        stage: the stage it runs (a key of :data:`STAGES`).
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
        for need in self.sdef.inputs:
            key = need.rstrip("?<*")
            if need.endswith("*"):
                out.append(f"{key} (rounds 1-{k})")
            elif need.endswith("<"):
                out.append(f"{key} (round {k - 1})")
            elif STAGE_OF[key] in ROUND_STAGES:
                out.append(f"{key} (round {k})")
            else:
                out.append(need)
        return out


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
      :func:`steer_torchrl.rl.rl`, which it does not have.
    """
    return {
        "record_reward": recording.round_node(k),
        "reward_induction": reward_induction.round_node(k),
        "rl": rl_stage.round_node(k),
    }


def expand(stages: list[str], rounds: int = 1) -> list[Node]:
    """The recipe's stages (round 1), then :data:`ROUND_STAGES` for each round ``2..rounds``."""
    nodes = [Node(s, s, 1, STAGES[s]) for s in stages]
    for k in range(2, rounds + 1):
        defs = round_stages(k)
        nodes += [Node(round_name(s, k), s, k, defs[s]) for s in ROUND_STAGES]
    return nodes
