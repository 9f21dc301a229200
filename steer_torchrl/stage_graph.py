"""The stage graph: each stage of the paper as a node with its inputs, outputs and settings.

A node's function is an adapter from a resolved recipe (``DictConfig``, see
:class:`steer_torchrl.recipes.RunSchema`) to the stage's own function in
:mod:`steer_torchrl.stages` (or :func:`steer_torchrl.record.record`); the runner in
:mod:`steer_torchrl.recipes` decides which nodes run.

Rounds (paper section 1: "stages three and five can be iteratively repeated"): with
``rounds: N`` a recipe's graph is its own stages (round 1) followed, for each round
``k = 2..N``, by ``round_k/record_reward``, ``round_k/reward_induction`` and ``round_k/rl``
(:func:`expand`). In round ``k`` the instructor labels the states that round ``k-1``'s agent
visits (the Q of arm ``rounds_arm``, greedy, with the labeller's exploration bursts and, for a
safety arm, P taking over while S is below its threshold: :meth:`~steer_torchrl.rl.SafeAgent.deployed`); R is trained on
the labels of rounds ``1..k`` together; stage 5 runs again on that R. A round's artifacts are in
``<run_dir>/round_k/<stage>/``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.atomic import write_json
from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.errors import UserError
from steer_torchrl.training import TrainConfig

__all__ = [
    "ARTIFACTS",
    "ROUND_STAGES",
    "STAGES",
    "STAGE_OF",
    "Node",
    "StageDef",
    "expand",
    "record_watching_agent",
    "reward_from_rounds",
    "round_name",
    "rl_config",
    "run_arms",
]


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


def recordings(artifact: Path | list[Path]) -> list[Path]:
    """The MCAP files of a recording stage's artifact (its directory: one file per track), or of
    a list of such artifacts (rounds), in a fixed order."""
    if isinstance(artifact, list | tuple):
        return [f for a in artifact for f in recordings(a)]
    artifact = Path(artifact)
    return sorted(artifact.glob("*.mcap")) if artifact.is_dir() else [artifact]


#: The keyboard instructor's mode for each kind of recording session.
KEYBOARD_MODES = {"demos": "drive", "reward-labels": "label", "safety": "safety"}


def _parts(out: Path, file: str) -> list[Path]:
    """A session's files in ``out``: ``file`` and the continuations ``<stem>-part<k>.mcap``."""
    stem = file.removesuffix(".mcap")
    more = sorted(out.glob(f"{stem}-part*.mcap"), key=lambda f: int(f.stem.rpartition("part")[2]))
    return ([out / file] if (out / file).exists() else []) + more


def _by_a_person(path: Path) -> bool:
    from steer_torchrl.data import summarize

    return summarize(path)["instructor"] == "keyboard"


def _keep_a_persons_file(path: Path, stage: str, from_key: str) -> None:
    """A person's session is never overwritten or deleted by a stage: refuse instead."""
    if path.exists() and _by_a_person(path):
        raise UserError(
            f"{stage}: {path} was recorded at the keyboard and these settings would replace it; "
            f"move it out of {path.parent}/ and give it as record.{from_key}=[...] to train on "
            "it, or set instructor=keyboard and the settings it was recorded with"
        )


def _check_continuation(
    info: dict[str, Any], want: dict[str, Any], stage: str, from_key: str
) -> None:
    """A part of a person's session continues only a session of the same kind, track and game."""
    have = {"kind": info["kind"], "tracks": info["tracks"]} | {
        k: info["metadata"].get(k) for k in ("cruise_kmh", "game")
    }
    for key, value in want.items():
        if have[key] != value and info["samples"]:  # an empty part (Esc at once) says nothing
            raise UserError(
                f"{stage}: {info['path']} was recorded with other settings ({key}: {have[key]!r}, "
                f"now {value!r}); move it out of {Path(info['path']).parent}/ (give it as "
                f"record.{from_key}=[...] to keep training on it) or restore the setting"
            )


def _session(
    cfg: DictConfig, kind: str, out: Path, file: str, frames: int, *, track: str, seed: int,
    env: EnvConfig, stage: str, frames_key: str, from_key: str, watched=None, labeller=None,
    progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """``frames`` samples of a ``kind`` session on ``track``, into ``out/file``.

    With ``instructor=scripted`` the scripted instructor (or ``labeller``) records the file
    afresh. With ``instructor=keyboard`` a person does, in a window (``watched`` drives while
    they label): what is already in ``out`` from earlier sessions of this stage counts, only
    the remainder is recorded, into the next ``<stem>-part<k>.mcap``, and a session ended early
    (Esc) keeps its file and fails the stage with a line saying how to go on.
    """
    from steer_torchrl.data import summarize
    from steer_torchrl.record import record

    common = dict(track=track, config=_record_config(cfg), env=env, progress=progress)
    if cfg.instructor.kind != "keyboard":
        _keep_a_persons_file(out / file, stage, from_key)
        return record(kind, out / file, frames=frames, seed=seed, policy=watched,
                      instructor=labeller, **common)  # fmt: skip
    from steer_torchrl.instructors.keyboard import KeyboardInstructor
    from steer_torchrl.record import session_metadata

    parts = _parts(out, file)
    done = [summarize(f) for f in parts]
    want = session_metadata(kind, track, env, _record_config(cfg))
    for info in done:
        _check_continuation(info, want, stage, from_key)
    have = sum(i["samples"] for i in done)
    if have < frames:
        stem = file.removesuffix(".mcap")
        path = out / (file if not parts else f"{stem}-part{len(parts) + 1}.mcap")
        person = KeyboardInstructor(mode=KEYBOARD_MODES[kind], policy=watched, frames=frames,
                                    scale=cfg.instructor.scale, start=have)  # fmt: skip
        try:
            info = record(kind, path, frames=frames - have, seed=seed + len(parts),
                          instructor=person, policy=watched, **common)  # fmt: skip
        finally:
            person.close()
        done.append(info)
        have += info["samples"]
        if have < frames:
            raise UserError(
                f"{stage}: the session on {track} ended at {have} of {frames} samples; all of it "
                f"is kept in {out}/. Rerun the same command to record the remaining "
                f"{frames - have}, or set record.{frames_key}={have} to go on with what there is"
            )
    return {
        "samples": have,
        "episodes": sum(i["episodes"] for i in done),
        "labels": {k: sum(i["labels"][k] for i in done) for k in ("pos", "neg")},
        "instructor": "keyboard",
        "parts": [i["path"] for i in done],
    }


def _record(kind: str, frames_key: str, name: str, multi_track: bool, from_key: str):
    """A recording stage: ``record.<frames_key>`` samples of ``kind``, into ``name``.

    With ``multi_track`` (demonstrations, safety data) the tracks are ``record.tracks`` (empty:
    the env's track), the samples split evenly between them, one file per track
    (``demos-imola.mcap``; ``demos.mcap`` for a single track). The rest of the env config
    travels whole: only the track differs between the files. Reward labels are always taken on
    the env's track, where R is used by stage 5 (paper: County for R and RL, all three tracks
    for P and S). The recordings in ``record.<from_key>`` (a person's, say) are copied in
    beside them as ``given-<k>-<file name>``; with ``record.<frames_key>=0`` they are all the
    stage has. With ``instructor=keyboard`` each file is a person's session (:func:`_session`):
    one per track, in order, each resumable.
    """
    stage = "record_" + frames_key.removesuffix("_frames")  # record_demos, ...

    def run(cfg: DictConfig, out: Path, inputs: dict[str, Path], progress: bool) -> dict[str, Any]:
        from steer_torchrl.data import summarize

        policy = None
        if "policy" in inputs:
            from steer_torchrl.artifacts import load_network
            from steer_torchrl.models import make_policy_module

            policy = make_policy_module(load_network(inputs["policy"], head="policy")[0])
        env = _env(cfg)
        tracks = (list(cfg.record.tracks) if multi_track else []) or [env.game.track]
        total = cfg.record[frames_key]
        stem = name.removesuffix(".mcap")
        files = [name] if len(tracks) == 1 else [f"{stem}-{t}.mcap" for t in tracks]
        if total == 0:
            files = []
        given = {f"given-{k}-{Path(f).name}": Path(f) for k, f in enumerate(cfg.record[from_key])}
        keep = {p.name for f in files for p in _parts(out, f)} | set(files) | set(given)
        if cfg.instructor.kind != "keyboard":  # a scripted stage records its files afresh
            keep = set(files) | set(given)
        for stale in out.glob("*.mcap"):  # another setting's files must not be read along
            if stale.name not in keep:
                _keep_a_persons_file(stale, stage, from_key)
                stale.unlink()
        for copy, source in given.items():
            shutil.copyfile(source, out / copy)
        if not files and not given:
            raise UserError(f"record.{frames_key}=0 and no record.{from_key}: nothing to train on")
        per_file: dict[str, dict[str, Any]] = {}  # a track's recording, or a given file
        for i, (track, file) in enumerate(zip(tracks if files else [], files)):
            frames = total // len(tracks) + (i < total % len(tracks))
            per_file[track] = _session(
                cfg, kind, out, file, frames, track=track, seed=cfg.seed, env=env, stage=stage,
                frames_key=frames_key, from_key=from_key, watched=policy, progress=progress,
            )  # fmt: skip
        per_file |= {copy: summarize(out / copy) for copy in given}
        per_file = {k: {m: v[m] for m in ("samples", "episodes", "labels")}
                    for k, v in per_file.items()}  # fmt: skip
        if len(per_file) == 1:
            return next(iter(per_file.values()))
        return {
            "samples": sum(v["samples"] for v in per_file.values()),
            "episodes": sum(v["episodes"] for v in per_file.values()),
            "labels": {k: sum(v["labels"][k] for v in per_file.values()) for k in ("pos", "neg")},
            "files": per_file,
        }

    return run


def _frames(cfg: DictConfig, artifact: Path | list[Path], progress: bool):
    from steer_torchrl.data.frames import FrameDataset

    files = recordings(artifact)
    return FrameDataset.from_recordings(
        files, _env(cfg), progress=progress, scratch_dir=files[0].parent
    )


def _cnn(cfg: DictConfig, head: str):
    from steer_torchrl.models import CNNConfig

    return CNNConfig(head=head, dropout=cfg.model.dropout)


def _train(node: DictConfig, seed: int) -> TrainConfig:
    return TrainConfig(**{**OmegaConf.to_container(node, resolve=True), "seed": seed})


def _logger(cfg: DictConfig):
    """The run's TorchRL logger settings (``logger``): where the stages log, in no cache hash."""
    from steer_torchrl.loggers import LoggerConfig
    from steer_torchrl.recipes import run_dir_of

    return LoggerConfig(kind=cfg.logger.kind, run_dir=str(run_dir_of(cfg)))


def _unsupervised(cfg, out, inputs, progress):
    from steer_torchrl.stages import UnsupervisedConfig, unsupervised

    ucfg = UnsupervisedConfig(
        train=_train(cfg.stage.unsupervised, cfg.seed), cnn=_cnn(cfg, "policy")
    )
    data = _frames(cfg, inputs["demos"], progress)
    return unsupervised(ucfg, data, out, progress, logger=_logger(cfg))


def _imitation(cfg, out, inputs, progress):
    from steer_torchrl.stages import ImitationConfig, imitation

    icfg = ImitationConfig(train=_train(cfg.stage.imitation, cfg.seed), cnn=_cnn(cfg, "policy"))
    encoder = inputs.get("encoder") if cfg.stage.use_encoder else None
    data = _frames(cfg, inputs["demos"], progress)
    return imitation(icfg, data, out, encoder=encoder, progress=progress, logger=_logger(cfg))


def _dagger(cfg, out, inputs, progress):
    from steer_torchrl.models import CNNConfig
    from steer_torchrl.stages import ImitationConfig
    from steer_torchrl.stages.dagger import DAggerConfig, dagger

    d = cfg.dagger
    train = dataclasses.replace(_train(cfg.stage.imitation, cfg.seed), epochs=d.epochs, threads=1)
    cnn = CNNConfig(head="policy", dropout=cfg.model.dropout, channels_last=True)
    dcfg = DAggerConfig(
        rounds=d.rounds, frames=d.frames, beta=d.beta, warm_start=d.warm_start,
        imitation=ImitationConfig(train=train, cnn=cnn), record=_record_config(cfg), seed=cfg.seed,
    )  # fmt: skip
    data = _frames(cfg, inputs["demos"], progress)
    res = dagger(dcfg, data, inputs["policy"], out, _env(cfg), progress, logger=_logger(cfg))
    return {k: v for k, v in res.items() if k != "rounds"} | {"rounds": len(res["rounds"])}


def _evaluate(cfg, out, inputs, progress):
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.models import make_policy_module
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
        data = _frames(cfg, inputs["reward_labels"], progress)
        res = reward_induction(rcfg, data, out, inputs["policy"], progress, logger=_logger(cfg))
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
    data = _frames(cfg, inputs["safety_labels"], progress)
    return safety(scfg, data, out, inputs["policy"], progress, logger=_logger(cfg))


#: Settings of ``rl`` that the recipe's stage reads itself; the rest are RLConfig's fields.
RL_STAGE_ONLY = ("arms", "ablation_arm", "p_reward_seconds", "parallel_arms")


def rl_config(cfg: DictConfig, arm: str, seed: int | None = None, **overrides: Any):
    """Stage 5's :class:`~steer_torchrl.rl.RLConfig` of ``arm`` in a resolved recipe
    (``rl``, ``env`` and ``collector``; ``seed`` defaults to the run's), with ``overrides``."""
    from steer_torchrl.rl import RLConfig
    from steer_torchrl.rl.collectors import CollectorConfig

    settings = OmegaConf.to_container(cfg.rl, resolve=True)
    for extra in RL_STAGE_ONLY:
        settings.pop(extra, None)
    return RLConfig(
        **(settings | overrides), arm=arm, env=_env(cfg),
        collector=CollectorConfig.from_mapping(cfg.collector),
        seed=cfg.seed if seed is None else seed,
    )  # fmt: skip


def run_arms(
    jobs: list[tuple], parallel: int = 1, progress: bool = True, logger=None
) -> list[dict[str, Any]]:
    """Run :func:`~steer_torchrl.rl.rl` on each ``(cfg, out_dir, policy, reward,
    safety[, judge])``, ``parallel`` at a time, one process each (spawned: no forked torch state), each
    progress bar on its own line. Every job resumes from its own checkpoint. ``logger``: a
    :class:`~steer_torchrl.loggers.LoggerConfig`, from which each job makes its own logger."""
    from steer_torchrl.rl import rl

    def kwargs(job: tuple) -> dict[str, Any]:  # a sixth element: the judge reward network
        return {"logger": logger} | ({"judge": job[5]} if len(job) > 5 else {})

    if parallel <= 1 or len(jobs) <= 1:
        return [rl(*job[:5], progress, **kwargs(job)) for job in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from steer_torchrl.processes import die_with_parent  # an orphaned arm must not write on

    with ProcessPoolExecutor(
        min(parallel, len(jobs)), mp_context=mp.get_context("spawn"), initializer=die_with_parent
    ) as ex:
        futures = [
            ex.submit(rl, *job[:5], progress, i % parallel, **kwargs(job))
            for i, job in enumerate(jobs)
        ]
        return [f.result() for f in futures]


def _rl(cfg, out, inputs, progress):
    """Stage 5 once per arm (``rl.arms``), each in ``rl/<arm>/``; plus P's own average reward."""
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.models import make_policy_module, make_reward_module
    from steer_torchrl.stages.evaluate import drive_policy

    arms, ablation = list(cfg.rl.arms), cfg.rl.ablation_arm
    plan = [(arm, arm, inputs["reward"]) for arm in arms]
    if ablation and "reward_ablation" in inputs:
        plan.append((f"{ablation}_reward_ablation", ablation, inputs["reward_ablation"]))
    # Every arm is judged by the full-label R (the paper's R_lane), the ablation arm included.
    jobs = [
        (rl_config(cfg, arm), out / name, inputs["policy"], reward, inputs["safety"])
        + ((inputs["reward"],) if reward != inputs["reward"] else ())
        for name, arm, reward in plan
    ]
    done = run_arms(jobs, cfg.rl.parallel_arms, progress, _logger(cfg))
    results = {name: {k: v for k, v in res.items() if k != "rows"}
               for (name, _, _), res in zip(plan, done)}  # fmt: skip
    # The paper's yardstick: P's own average reward under R ("-0.45" in the paper).
    p, _ = load_network(inputs["policy"], head="policy")
    r, _ = load_network(inputs["reward"], head="reward")
    runs = drive_policy(
        make_policy_module(p),
        _env(cfg),
        cfg.rl.p_reward_seconds,
        [cfg.seed + 77],
        make_reward_module(r),
        progress,
    )
    results["policy_avg_reward"] = runs[0]["mean_reward"]
    write_json(out / "arms.json", results)
    return results


STAGES: dict[str, StageDef] = {
    "record_demos": StageDef(_record("demos", "demos_frames", "demos.mcap", True, "demos_from"), (), ("demos",), ("env", "record", "instructor.kind", "seed"),
                             "the demonstrator drives; its keys are recorded"),
    "unsupervised": StageDef(_unsupervised, ("demos",), ("encoder",), ("env", "model", "stage.unsupervised", "seed"),
                             "stage 1: a convolutional autoencoder on the recorded frames (F0)"),
    "imitation": StageDef(_imitation, ("demos", "encoder?"), ("policy",), ("env", "model", "stage.imitation", "stage.use_encoder", "seed"),
                          "stage 2: the policy P from demonstrations (NLL)"),
    "dagger": StageDef(_dagger, ("demos", "policy"), ("corrected_policy",),
                       ("env", "model", "stage.imitation", "record", "dagger", "seed"),
                       "DAgger: P drives, the instructor's keys correct it, P retrains (replaces P downstream)"),
    "evaluate_policy": StageDef(_evaluate, ("policy",), (), ("env", "stage.eval_seconds", "stage.eval_runs", "seed"),
                                "P drives the track; accidents counted from truth"),
    "record_reward": StageDef(_record("reward-labels", "reward_frames", "reward-labels.mcap", False, "reward_from"), ("policy",), ("reward_labels",),
                              ("env", "record", "instructor.kind", "seed"), "the instructor labels states P visits: +1 designated lane, -1 elsewhere"),
    "reward_induction": StageDef(_reward(None, "reward.pt"), ("reward_labels", "policy"), ("reward",),
                                 ("env", "model", "stage.reward", "seed"), "stage 3: R(s) from the labels (MSE)"),
    "reward_ablation": StageDef(_reward("reward_ablation_fraction", "reward_ablation.pt"), ("reward_labels", "policy"), ("reward_ablation",),
                                ("env", "model", "stage.reward", "stage.reward_ablation_fraction", "seed"),
                                "stage 3 on a fraction of the labels (paper: 20%)"),
    "record_safety": StageDef(_record("safety", "safety_frames", "safety.mcap", True, "safety_from"), (), ("safety_labels",), ("env", "record", "instructor.kind", "seed"),
                              "the safety driver alternates edge conditions and safe driving, labelling them"),
    "safety": StageDef(_safety, ("safety_labels", "policy"), ("safety",),
                       ("env", "model", "stage.safety", "stage.unsafe_recall", "stage.required_accuracy", "seed"),
                       "stage 4: S(s) and its threshold"),
    "rl": StageDef(_rl, ("policy", "reward", "safety", "reward_ablation?"), ("q",), ("env", "rl", "collector", "seed"),
                   "stage 5: double DQN on the learned reward, with the safety module, per arm"),
}  # fmt: skip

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


def _agent_labeller(driver, who: str, explore: float, seed: int):
    """The scripted reward labeller watching ``driver``; its name (in the MCAP) names the driver."""
    from steer_torchrl.instructors import RewardLabeller

    class AgentLabeller(RewardLabeller):
        name = f"RewardLabeller watching {who}"
        needs_observation = True  # the recorder's env then builds the network input

    return AgentLabeller(None, policy=driver, explore=explore, seed=seed)


def record_watching_agent(
    cfg: DictConfig, path: Path, q_path: Path, arm: str, policy: Path, safety: Path,
    seed: int, who: str, progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """The instructor labels, into ``path``, the states that arm ``arm``'s agent (its Q at
    ``q_path``, with the safety module for a safety arm) visits: a round's ``record_reward``.

    Used by the recipe's rounds and by ``tools/run_rounds.py`` (one round-1 agent per seed).
    """
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.rl import RLConfig, SafeAgent

    q, _ = load_network(q_path, head="q", what=f"Q of arm {arm!r}")
    s = p = None
    threshold = 0.0
    if RLConfig(arm=arm, frames_per_batch=1).uses_safety:
        s, art = load_network(safety, head="safety")
        p, _ = load_network(policy, head="policy")
        threshold = cfg.rl.safety_threshold
        threshold = art["extra"]["threshold"] if threshold is None else threshold
    driver = SafeAgent.deployed(q, s, p, threshold, cfg.rl.safety_hold)
    labeller = _agent_labeller(driver, who, cfg.record.explore, seed)
    info = _session(
        cfg, "reward-labels", path.parent, path.name, cfg.record.reward_frames,
        track=cfg.env.game.track, seed=seed, env=_env(cfg), stage=str(path.parent.name),
        frames_key="reward_frames", from_key="reward_from", watched=driver,
        labeller=None if cfg.instructor.kind == "keyboard" else labeller, progress=progress,
    )  # fmt: skip
    return {
        "samples": info["samples"], "episodes": info["episodes"], "labels": info["labels"],
        "driver": who, "instructor": info.get("instructor", ""),
        "takeover_fraction": round(driver.takeovers / max(1, driver.decisions), 4),
    }  # fmt: skip


def _record_agent(k: int):
    def run(cfg: DictConfig, out: Path, inputs: dict[str, Any], progress: bool) -> dict[str, Any]:
        arm = cfg.rounds_arm
        return record_watching_agent(
            cfg, out / "reward-labels.mcap", Path(inputs["q"]) / arm / "q.pt", arm,
            inputs["policy"], inputs["safety"],
            seed=cfg.seed + 1000 * (k - 1),  # other episodes and bursts than round 1's
            who=f"{round_name('rl', k - 1)}/{arm}/q.pt", progress=progress,
        )  # fmt: skip

    return run


def reward_from_rounds(
    cfg: DictConfig, out: Path, label_artifacts: list[Path], policy: Path, progress: bool = True
) -> dict[str, Any]:
    """R trained on the labels of several rounds together, from P's trunk: a round's
    ``reward_induction`` (also ``tools/run_rounds.py``'s); ``cfg.seed`` seeds it."""
    from steer_torchrl.data.frames import FrameDataset
    from steer_torchrl.stages import RewardConfig, reward_induction

    paths = recordings(list(label_artifacts))
    data = FrameDataset.from_recordings(paths, _env(cfg), progress=progress, scratch_dir=out)
    rcfg = RewardConfig(train=_train(cfg.stage.reward, cfg.seed), cnn=_cnn(cfg, "reward"))
    res = reward_induction(rcfg, data, out, policy, progress, logger=_logger(cfg))
    return {**res, "union_samples": len(data), "label_recordings": [str(p) for p in paths]}


def _reward_union(k: int):
    def run(cfg: DictConfig, out: Path, inputs: dict[str, Any], progress: bool) -> dict[str, Any]:
        return reward_from_rounds(cfg, out, inputs["reward_labels"], inputs["policy"], progress)

    return run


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
    rl_settings = STAGES["rl"].settings
    return {
        "record_reward": StageDef(
            _record_agent(k), ("policy", "safety", "q<"), ("reward_labels",),
            ("env", "record", "instructor.kind", "seed", "rounds_arm", "rl.safety_threshold",
             "rl.safety_hold"),
            f"round {k}: the instructor labels states round {k - 1}'s agent (rounds_arm) visits",
        ),
        "reward_induction": StageDef(
            _reward_union(k), ("reward_labels*", "policy"), ("reward",),
            STAGES["reward_induction"].settings,
            f"round {k}: R(s) from the labels of rounds 1-{k} (MSE), from P's trunk",
        ),
        "rl": StageDef(
            _rl, ("policy", "reward", "safety"), ("q",), rl_settings,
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
