"""The recording stages: ``record_demos``, ``record_reward``, ``record_safety`` (and each round's).

The scripted instructor records each file afresh; with ``instructor=keyboard`` a person does,
in a window, and a session ended early is continued by the next run (:func:`_session`).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.errors import UserError
from steer_torchrl.stages.node import StageDef, env_of, record_config_of

__all__ = ["KEYBOARD_MODES", "NODES", "record_watching_agent"]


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

    common = dict(track=track, config=record_config_of(cfg), env=env, progress=progress)
    if cfg.instructor.kind != "keyboard":
        _keep_a_persons_file(out / file, stage, from_key)
        return record(kind, out / file, frames=frames, seed=seed, policy=watched,
                      instructor=labeller, **common)  # fmt: skip
    from steer_torchrl.instructors.keyboard import KeyboardInstructor
    from steer_torchrl.record import session_metadata

    parts = _parts(out, file)
    done = [summarize(f) for f in parts]
    want = session_metadata(kind, track, env, record_config_of(cfg))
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
        env = env_of(cfg)
        tracks = (list(cfg.record.tracks) if multi_track else []) or [env.game.track]
        total = cfg.record[frames_key]
        stem = name.removesuffix(".mcap")
        files = [name] if len(tracks) == 1 else [f"{stem}-{t}.mcap" for t in tracks]
        if total == 0:
            files = []
        given = {f"given-{k}-{Path(f).name}": Path(f) for k, f in enumerate(cfg.record[from_key])}
        keep = set(files) | set(given)
        if cfg.instructor.kind == "keyboard":  # a person's continuations are the stage's too
            keep |= {p.name for f in files for p in _parts(out, f)}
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
    rl_cfg = RLConfig(arm=arm, frames_per_batch=1, anchor_tau=cfg.rl.anchor_tau,
                      anchor_beta=cfg.rl.anchor_beta)  # fmt: skip
    if rl_cfg.uses_safety or rl_cfg.anchoring:
        p, _ = load_network(policy, head="policy")
    if rl_cfg.uses_safety:
        s, art = load_network(safety, head="safety")
        threshold = cfg.rl.safety_threshold
        threshold = art["extra"]["threshold"] if threshold is None else threshold
    driver = SafeAgent.deployed(q, s, p, threshold, cfg.rl.safety_hold, anchor=rl_cfg.anchor)
    labeller = _agent_labeller(driver, who, cfg.record.explore, seed)
    info = _session(
        cfg, "reward-labels", path.parent, path.name, cfg.record.reward_frames,
        track=cfg.env.game.track, seed=seed, env=env_of(cfg), stage=str(path.parent.name),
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
            who=f"{'rl' if k == 2 else f'round_{k - 1}/rl'}/{arm}/q.pt", progress=progress,
        )  # fmt: skip

    return run


NODES = {
    "record_demos": StageDef(
        _record("demos", "demos_frames", "demos.mcap", True, "demos_from"), (), ("demos",),
        ("env", "record", "instructor.kind", "seed"),
        "the demonstrator drives; its keys are recorded",
    ),
    "record_reward": StageDef(
        _record("reward-labels", "reward_frames", "reward-labels.mcap", False, "reward_from"),
        ("policy",), ("reward_labels",), ("env", "record", "instructor.kind", "seed"),
        "the instructor labels states P visits: +1 designated lane, -1 elsewhere",
    ),
    "record_safety": StageDef(
        _record("safety", "safety_frames", "safety.mcap", True, "safety_from"), (),
        ("safety_labels",), ("env", "record", "instructor.kind", "seed"),
        "the safety driver alternates edge conditions and safe driving, labelling them",
    ),
}  # fmt: skip


def round_node(k: int) -> StageDef:
    """``round_k/record_reward``: the instructor labels the states round ``k-1``'s agent visits."""
    return StageDef(
        _record_agent(k), ("policy", "safety", "q<"), ("reward_labels",),
        ("env", "record", "instructor.kind", "seed", "rounds_arm", "rl.safety_threshold",
         "rl.safety_hold"),
        f"round {k}: the instructor labels states round {k - 1}'s agent (rounds_arm) visits",
    )  # fmt: skip
