"""The stage graph: each stage of the paper as a node with its inputs, outputs and settings.

A node's function is an adapter from a resolved recipe (``DictConfig``, see
:class:`steer_torchrl.recipes.RunSchema`) to the stage's own function in
:mod:`steer_torchrl.stages` (or :func:`steer_torchrl.record.record`); the runner in
:mod:`steer_torchrl.recipes` decides which nodes run.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.stages.training import TrainConfig

__all__ = ["ARTIFACTS", "STAGES", "STAGE_OF", "StageDef"]


@dataclasses.dataclass(frozen=True)
class StageDef:
    """A node of the graph: what it needs, what it makes, which settings it depends on."""

    fn: Callable[[DictConfig, Path, dict[str, Path], bool], dict[str, Any]]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    settings: tuple[str, ...]
    help: str


def _env(cfg: DictConfig) -> EnvConfig:
    return EnvConfig.from_mapping(OmegaConf.to_container(cfg.env, resolve=True))


def _record_config(cfg: DictConfig):
    from steer_torchrl.record import RecordConfig

    r = cfg.record
    return RecordConfig(
        demo_kmh=r.demo_kmh, label_kmh=cfg.env.cruise_kmh, key_noise=r.key_noise,
        reaction_delay=r.reaction_delay, wander=r.wander, burst_prob=r.burst_prob, explore=r.explore,
    )  # fmt: skip


def _game_kwargs(cfg: DictConfig) -> dict[str, Any]:
    game = OmegaConf.to_container(cfg.env.game, resolve=True)
    game.pop("track")
    from steer_torchrl.game import KeyDynamics

    game["keys"] = KeyDynamics(**game["keys"])
    return game


def _record(kind: str, frames_key: str, name: str):
    def run(cfg: DictConfig, out: Path, inputs: dict[str, Path], progress: bool) -> dict[str, Any]:
        from steer_torchrl.record import record

        policy = None
        if "policy" in inputs:
            from steer_torchrl.models import make_policy_module
            from steer_torchrl.stages.artifacts import load_network

            policy = make_policy_module(load_network(inputs["policy"], head="policy")[0])
        info = record(
            kind, out / name, track=cfg.env.game.track, frames=cfg.record[frames_key], seed=cfg.seed,
            policy=policy, config=_record_config(cfg), game=_game_kwargs(cfg), progress=progress,
        )  # fmt: skip
        return {"samples": info["samples"], "episodes": info["episodes"], "labels": info["labels"]}

    return run


def _frames(cfg: DictConfig, path: Path, progress: bool):
    from steer_torchrl.data.frames import FrameDataset

    return FrameDataset.from_recordings(path, _env(cfg), progress=progress, scratch_dir=path.parent)


def _cnn(cfg: DictConfig, head: str):
    from steer_torchrl.models import CNNConfig

    return CNNConfig(head=head, dropout=cfg.model.dropout)


def _train(node: DictConfig, seed: int) -> TrainConfig:
    return TrainConfig(**{**OmegaConf.to_container(node, resolve=True), "seed": seed})


def _unsupervised(cfg, out, inputs, progress):
    from steer_torchrl.stages import UnsupervisedConfig, unsupervised

    ucfg = UnsupervisedConfig(
        train=_train(cfg.stage.unsupervised, cfg.seed), cnn=_cnn(cfg, "policy")
    )
    return unsupervised(ucfg, _frames(cfg, inputs["demos"], progress), out, progress)


def _imitation(cfg, out, inputs, progress):
    from steer_torchrl.stages import ImitationConfig, imitation

    icfg = ImitationConfig(train=_train(cfg.stage.imitation, cfg.seed), cnn=_cnn(cfg, "policy"))
    encoder = inputs.get("encoder") if cfg.stage.use_encoder else None
    return imitation(
        icfg, _frames(cfg, inputs["demos"], progress), out, encoder=encoder, progress=progress
    )


def _evaluate(cfg, out, inputs, progress):
    from steer_torchrl.models import make_policy_module
    from steer_torchrl.stages.artifacts import load_network
    from steer_torchrl.stages.evaluate import drive_policy

    p, _ = load_network(inputs["policy"], head="policy")
    seeds = range(1000 + cfg.seed, 1000 + cfg.seed + cfg.stage.eval_runs)
    runs = drive_policy(
        make_policy_module(p), _env(cfg), cfg.stage.eval_seconds, seeds, progress=progress
    )
    (out / "runs.json").write_text(json.dumps(runs, indent=1))
    clean = sum(r["accidents"] == 0 for r in runs)
    return {
        "runs": len(runs),
        "runs_without_accident": clean,
        "accidents": [r["accidents"] for r in runs],
    }


def _reward(fraction_key: str | None, artifact: str):
    def run(cfg, out, inputs, progress):
        from steer_torchrl.stages import RewardConfig, reward_induction

        fraction = cfg.stage[fraction_key] if fraction_key else 1.0
        rcfg = RewardConfig(
            train=_train(cfg.stage.reward, cfg.seed),
            cnn=_cnn(cfg, "reward"),
            data_fraction=fraction,
        )
        res = reward_induction(
            rcfg, _frames(cfg, inputs["reward_labels"], progress), out, inputs["policy"], progress
        )
        if artifact != "reward.pt":
            os.replace(out / "reward.pt", out / artifact)
        return res

    return run


def _safety(cfg, out, inputs, progress):
    from steer_torchrl.stages import SafetyConfig, safety

    scfg = SafetyConfig(
        train=_train(cfg.stage.safety, cfg.seed), cnn=_cnn(cfg, "safety"),
        unsafe_recall=cfg.stage.unsafe_recall, required_accuracy=cfg.stage.required_accuracy,
    )  # fmt: skip
    return safety(
        scfg, _frames(cfg, inputs["safety_labels"], progress), out, inputs["policy"], progress
    )


def _rl(cfg, out, inputs, progress):
    """Stage 5 once per arm (``rl.arms``), each in ``rl/<arm>/``; plus P's own average reward."""
    from steer_torchrl.models import make_policy_module, make_reward_module
    from steer_torchrl.stages.artifacts import load_network
    from steer_torchrl.stages.evaluate import drive_policy
    from steer_torchrl.stages.rl import RLConfig, rl

    settings = OmegaConf.to_container(cfg.rl, resolve=True)
    arms = settings.pop("arms", ["random", "il", "il_safety", "random_safety"])
    ablation = settings.pop("ablation_arm", None)
    p_reward_seconds = settings.pop("p_reward_seconds", 60.0)
    env = _env(cfg)
    results = {}
    plan = [(arm, arm, inputs["reward"]) for arm in arms]
    if ablation and "reward_ablation" in inputs:
        plan.append((f"{ablation}_reward_ablation", ablation, inputs["reward_ablation"]))
    for name, arm, reward in plan:
        rcfg = RLConfig(**settings, arm=arm, env=env, seed=cfg.seed)
        res = rl(rcfg, out / name, inputs["policy"], reward, inputs["safety"], progress)
        results[name] = {k: v for k, v in res.items() if k != "rows"}
    # The paper's yardstick: P's own average reward under R ("-0.45" in the paper).
    p, _ = load_network(inputs["policy"], head="policy")
    r, _ = load_network(inputs["reward"], head="reward")
    runs = drive_policy(
        make_policy_module(p),
        env,
        p_reward_seconds,
        [cfg.seed + 77],
        make_reward_module(r),
        progress,
    )
    results["policy_avg_reward"] = runs[0]["mean_reward"]
    _write_json(out / "arms.json", results)
    return results


STAGES: dict[str, StageDef] = {
    "record_demos": StageDef(_record("demos", "demos_frames", "demos.mcap"), (), ("demos",), ("env", "record", "seed"),
                             "the demonstrator drives; its keys are recorded"),
    "unsupervised": StageDef(_unsupervised, ("demos",), ("encoder",), ("env", "model", "stage.unsupervised", "seed"),
                             "stage 1: a convolutional autoencoder on the recorded frames (F0)"),
    "imitation": StageDef(_imitation, ("demos", "encoder?"), ("policy",), ("env", "model", "stage.imitation", "stage.use_encoder", "seed"),
                          "stage 2: the policy P from demonstrations (NLL)"),
    "evaluate_policy": StageDef(_evaluate, ("policy",), (), ("env", "stage.eval_seconds", "stage.eval_runs", "seed"),
                                "P drives the track; accidents counted from truth"),
    "record_reward": StageDef(_record("reward-labels", "reward_frames", "reward-labels.mcap"), ("policy",), ("reward_labels",),
                              ("env", "record", "seed"), "the instructor labels states P visits: +1 designated lane, -1 elsewhere"),
    "reward_induction": StageDef(_reward(None, "reward.pt"), ("reward_labels", "policy"), ("reward",),
                                 ("env", "model", "stage.reward", "seed"), "stage 3: R(s) from the labels (MSE)"),
    "reward_ablation": StageDef(_reward("reward_ablation_fraction", "reward_ablation.pt"), ("reward_labels", "policy"), ("reward_ablation",),
                                ("env", "model", "stage.reward", "stage.reward_ablation_fraction", "seed"),
                                "stage 3 on a fraction of the labels (paper: 20%)"),
    "record_safety": StageDef(_record("safety", "safety_frames", "safety.mcap"), (), ("safety_labels",), ("env", "record", "seed"),
                              "the safety driver alternates edge conditions and safe driving, labelling them"),
    "safety": StageDef(_safety, ("safety_labels", "policy"), ("safety",),
                       ("env", "model", "stage.safety", "stage.unsafe_recall", "stage.required_accuracy", "seed"),
                       "stage 4: S(s) and its threshold"),
    "rl": StageDef(_rl, ("policy", "reward", "safety", "reward_ablation?"), ("q",), ("env", "rl", "collector", "logger", "seed"),
                   "stage 5: double DQN on the learned reward, with the safety module, per arm"),
}  # fmt: skip

ARTIFACTS = {
    "demos": "record_demos/demos.mcap",
    "encoder": "unsupervised/encoder.pt",
    "policy": "imitation/policy.pt",
    "reward_labels": "record_reward/reward-labels.mcap",
    "reward": "reward_induction/reward.pt",
    "reward_ablation": "reward_ablation/reward_ablation.pt",
    "safety_labels": "record_safety/safety.mcap",
    "safety": "safety/safety.pt",
    "q": "rl",
}


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name("." + path.name)
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    tmp.replace(path)


STAGE_OF = {out: name for name, s in STAGES.items() for out in s.outputs}
