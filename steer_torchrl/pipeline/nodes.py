"""The stage table: each stage of the paper as a node of a recipe's graph.

A node (:class:`StageDef`) is the function that runs a stage from a resolved recipe (it builds
the stage's typed config with :mod:`steer_torchrl.pipeline.configs` and calls the stage), the
artifacts it needs and makes (keys of :data:`~steer_torchrl.pipeline.paths.ARTIFACTS`), the
recipe settings its cache key hashes and a line of help. :data:`STAGES` lists them in the order
a recipe does; :mod:`steer_torchrl.pipeline.rounds` adds the rounds' nodes, and the runner
(:mod:`steer_torchrl.pipeline.runner`) decides which run.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from steer_torchrl.artifacts import load_network
from steer_torchrl.atomic import write_json
from steer_torchrl.models import make_policy_module, make_reward_module
from steer_torchrl.pipeline.configs import (
    dagger_config_of,
    env_of,
    imitation_config_of,
    logger_of,
    recording_config_of,
    reward_config_of,
    rl_config,
    safety_config_of,
    unsupervised_config_of,
)
from steer_torchrl.pipeline.paths import ARTIFACTS, recordings
from steer_torchrl.rl.parallel import run_arms
from steer_torchrl.stages import imitation, reward_induction, safety, unsupervised
from steer_torchrl.stages.dagger import dagger
from steer_torchrl.stages.evaluate import drive_policy
from steer_torchrl.stages.recording import record_stage

__all__ = ["STAGES", "STAGE_OF", "StageDef", "frames_of", "rl_stage"]


@dataclasses.dataclass(frozen=True)
class StageDef:
    """A node of the graph: its function, what it needs, what it makes, which settings it
    depends on (dotted paths into the recipe, hashed into its cache key) and a line of help.

    In ``inputs`` a trailing ``?`` marks an input used only if the recipe makes it, ``<`` the
    previous round's artifact and ``*`` every round's up to this one.
    """

    fn: Callable[[DictConfig, Path, dict[str, Path], bool], dict[str, Any]]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    settings: tuple[str, ...]
    help: str

    def hashed(self) -> tuple[list[str], list[str]]:
        """``settings`` split into the paths hashed and, marked ``-`` there, the paths left out
        of them (e.g. ``-record.safety_frames`` where a stage reads ``record`` but not the
        safety data's budget)."""
        return ([k for k in self.settings if not k.startswith("-")],
                [k[1:] for k in self.settings if k.startswith("-")])  # fmt: skip

    def reads(self, key: str) -> bool:
        """Whether a change of setting ``key`` (a dotted path) reaches this stage: it is, holds
        or lies in one of its settings, and is not one of the paths left out.

        Examples:
            >>> STAGES["record_demos"].reads("record.demos_frames")
            True
            >>> STAGES["record_demos"].reads("record.safety_frames")
            False
            >>> STAGES["record_demos"].reads("record")
            True
        """
        keep, drop = self.hashed()

        def within(a: str, b: str) -> bool:
            return a == b or a.startswith(b + ".")

        return any(within(key, s) or within(s, key) for s in keep) and not any(
            within(key, d) for d in drop
        )

    def input_marks(self) -> list[tuple[str, str]]:
        """``inputs`` read: ``(artifact key, mark)``, the mark ``""``, ``"?"``, ``"<"`` or ``"*"``."""
        return [(need.rstrip("?<*"), need[len(need.rstrip("?<*")) :]) for need in self.inputs]


def frames_of(cfg: DictConfig, artifact: Path | list[Path], progress: bool):
    """A recording stage's artifact (or several rounds') as the network sees it."""
    from steer_torchrl.data.frames import FrameDataset

    files = recordings(artifact)
    return FrameDataset.from_recordings(
        files, env_of(cfg), progress=progress, scratch_dir=files[0].parent
    )


#: The recordings' own settings in ``record``: each one's budget and given files
#: (``record.<kind>_frames``, ``record.<kind>_from``).
_RECORDINGS = ("demos", "reward", "safety")


def record_section(own: str | None = None) -> tuple[str, ...]:
    """A stage's settings for the ``record`` section: all of it but the other recordings'
    budgets and given files, so that changing the safety data's size re-records only the
    safety data (``own``: this stage's recording; ``None``: none, e.g. DAgger's)."""
    others = [k for k in _RECORDINGS if k != own]
    return ("record", *(f"-record.{k}_{what}" for k in others for what in ("frames", "from")))


def _record(kind: str, frames_key: str, name: str, multi_track: bool, from_key: str):
    """A recording stage: ``record.<frames_key>`` samples of ``kind``, into ``name``; the
    tracks ``record.tracks`` (empty: the env's) where ``multi_track`` (demonstrations, safety
    data), else the env's track, where R is used by stage 5 (paper: County for R and RL, all
    three tracks for P and S); ``record.<from_key>``: recordings given beside them."""
    stage = "record_" + frames_key.removesuffix("_frames")  # record_demos, ...

    def run(cfg: DictConfig, out: Path, inputs: dict[str, Path], progress: bool) -> dict[str, Any]:
        rcfg = recording_config_of(cfg)
        tracks = (list(cfg.record.tracks) if multi_track else []) or [rcfg.env.game.track]
        return record_stage(
            rcfg, kind, out, name, cfg.record[frames_key], tracks=tracks,
            given=list(cfg.record[from_key]), stage=stage, frames_key=frames_key,
            from_key=from_key, policy=inputs.get("policy"), progress=progress,
        )  # fmt: skip

    return run


def _unsupervised(cfg, out, inputs, progress):
    data = frames_of(cfg, inputs["demos"], progress)
    return unsupervised(unsupervised_config_of(cfg), data, out, progress, logger=logger_of(cfg))


def _imitation(cfg, out, inputs, progress):
    icfg = imitation_config_of(cfg)
    encoder = inputs.get("encoder") if cfg.stage.use_encoder else None
    data = frames_of(cfg, inputs["demos"], progress)
    return imitation(icfg, data, out, encoder=encoder, progress=progress, logger=logger_of(cfg))


def _dagger(cfg, out, inputs, progress):
    dcfg = dagger_config_of(cfg)
    data = frames_of(cfg, inputs["demos"], progress)
    res = dagger(dcfg, data, inputs["policy"], out, env_of(cfg), progress, logger=logger_of(cfg))
    return {k: v for k, v in res.items() if k != "rounds"} | {"rounds": len(res["rounds"])}


def _evaluate(cfg, out, inputs, progress):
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


def _reward(fraction_key: str | None, output: str):
    """Stage 3 on ``stage.<fraction_key>`` of the labels (all of them: None), making ``output``."""
    artifact = Path(ARTIFACTS[output]).name

    def run(cfg, out, inputs, progress):
        fraction = cfg.stage[fraction_key] if fraction_key else 1.0
        rcfg = reward_config_of(cfg, fraction)
        data = frames_of(cfg, inputs["reward_labels"], progress)
        res = reward_induction(rcfg, data, out, inputs["policy"], progress, logger=logger_of(cfg))
        if artifact != "reward.pt":
            os.replace(out / "reward.pt", out / artifact)
        return res

    return run


def _safety(cfg, out, inputs, progress):
    scfg = safety_config_of(cfg)
    data = frames_of(cfg, inputs["safety_labels"], progress)
    return safety(scfg, data, out, inputs["policy"], progress, logger=logger_of(cfg))


def rl_stage(cfg, out, inputs, progress, judge: Path | None = None):
    """Stage 5 once per arm (``rl.arms``), each in ``rl/<arm>/``; plus P's own average reward.
    ``judge``: the R every arm is also judged by (``avg_judge_reward``; a round's: round 1's)."""
    arms, ablation = list(cfg.rl.arms), cfg.rl.ablation_arm
    plan = [(arm, arm, inputs["reward"]) for arm in arms]
    if ablation and "reward_ablation" in inputs:
        plan.append((f"{ablation}_reward_ablation", ablation, inputs["reward_ablation"]))
    # Every arm is judged by the full-label R (the paper's R_lane), the ablation arm included.
    judges = [judge or (inputs["reward"] if reward != inputs["reward"] else None)
              for _, _, reward in plan]  # fmt: skip
    jobs = [
        (rl_config(cfg, arm), out / name, inputs["policy"], reward, inputs["safety"])
        + ((judged,) if judged is not None else ())
        for (name, arm, reward), judged in zip(plan, judges)
    ]
    done = run_arms(jobs, cfg.rl.parallel_arms, progress, logger_of(cfg))
    results = {name: {k: v for k, v in res.items() if k != "rows"}
               for (name, _, _), res in zip(plan, done)}  # fmt: skip
    # The paper's yardstick: P's own average reward under R ("-0.45" in the paper).
    p, _ = load_network(inputs["policy"], head="policy")
    r, _ = load_network(inputs["reward"], head="reward")
    runs = drive_policy(
        make_policy_module(p),
        env_of(cfg),
        cfg.rl.p_reward_seconds,
        [cfg.seed + 77],
        make_reward_module(r),
        progress,
    )
    results["policy_avg_reward"] = runs[0]["mean_reward"]
    write_json(out / "arms.json", results)
    return results


#: Every stage, in the order a recipe lists them.
STAGES: dict[str, StageDef] = {
    "record_demos": StageDef(
        _record("demos", "demos_frames", "demos.mcap", True, "demos_from"), (), ("demos",),
        ("env", *record_section("demos"), "instructor.kind", "seed"),
        "the demonstrator drives; its keys are recorded",
    ),
    "unsupervised": StageDef(
        _unsupervised, ("demos",), ("encoder",), ("env", "model", "stage.unsupervised", "seed", "device"),
        "stage 1: a convolutional autoencoder on the recorded frames (F0)",
    ),
    "imitation": StageDef(
        _imitation, ("demos", "encoder?"), ("policy",),
        ("env", "model", "stage.imitation", "stage.use_encoder", "seed", "device"),
        "stage 2: the policy P from demonstrations (NLL)",
    ),
    "dagger": StageDef(
        _dagger, ("demos", "policy"), ("corrected_policy",),
        ("env", "model", "stage.imitation", *record_section(), "dagger", "seed", "device"),
        "DAgger: P drives, the instructor's keys correct it, P retrains (replaces P downstream)",
    ),
    "evaluate_policy": StageDef(
        _evaluate, ("policy",), (), ("env", "stage.eval_seconds", "stage.eval_runs", "seed"),
        "P drives the track; accidents counted from truth",
    ),
    "record_reward": StageDef(
        _record("reward-labels", "reward_frames", "reward-labels.mcap", False, "reward_from"),
        ("policy",), ("reward_labels",), ("env", *record_section("reward"), "instructor.kind", "seed"),
        "the instructor labels states P visits: +1 designated lane, -1 elsewhere",
    ),
    "reward_induction": StageDef(
        _reward(None, "reward"), ("reward_labels", "policy"), ("reward",),
        ("env", "model", "stage.reward", "seed", "device"), "stage 3: R(s) from the labels (MSE)",
    ),
    "reward_ablation": StageDef(
        _reward("reward_ablation_fraction", "reward_ablation"), ("reward_labels", "policy"),
        ("reward_ablation",),
        ("env", "model", "stage.reward", "stage.reward_ablation_fraction", "seed", "device"),
        "stage 3 on a fraction of the labels (paper: 20%)",
    ),
    "record_safety": StageDef(
        _record("safety", "safety_frames", "safety.mcap", True, "safety_from"), (),
        ("safety_labels",), ("env", *record_section("safety"), "instructor.kind", "seed"),
        "the safety driver alternates edge conditions and safe driving, labelling them",
    ),
    "safety": StageDef(
        _safety, ("safety_labels", "policy"), ("safety",),
        ("env", "model", "stage.safety", "stage.unsafe_recall", "stage.required_accuracy",
         "stage.safety_lookahead", "stage.safety_threshold_rule", "stage.safety_pre_accident",
         "stage.safety_false_takeover_cap", "seed", "device"),
        "stage 4: S(s) and its threshold",
    ),
    "rl": StageDef(
        rl_stage, ("policy", "reward", "safety", "reward_ablation?"), ("q",),
        ("env", "rl", "collector", "seed", "device"),
        "stage 5: double DQN on the learned reward, with the safety module, per arm",
    ),
}  # fmt: skip

#: Artifact key -> the stage that makes it.
STAGE_OF = {out: name for name, s in STAGES.items() for out in s.outputs}
