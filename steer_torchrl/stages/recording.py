"""The recording stages: ``record_demos``, ``record_reward``, ``record_safety`` (and each round's).

The scripted instructor records each file afresh; with ``instructor="keyboard"`` a person does,
in a window, and a session ended early is continued by the next run (:func:`session`).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.errors import UserError
from steer_torchrl.instructors.kinds import KEYBOARD, SCRIPTED, by_a_person
from steer_torchrl.session import RecordConfig

__all__ = ["KEYBOARD_MODES", "RecordingConfig", "agent_labeller", "record_stage", "session"]


@dataclasses.dataclass
class RecordingConfig:
    """A recording stage's settings.

    Attributes:
        record: what the scripted instructors do (:class:`~steer_torchrl.session.RecordConfig`).
        env: the game and its transforms; it travels whole into every file (only the track
            differs between them).
        seed: seeds the sessions.
        instructor: who teaches: ``scripted`` (the stand-ins) or ``keyboard`` (a person).
        scale: the game's screen in the keyboard window, as a multiple.
    """

    record: RecordConfig = dataclasses.field(default_factory=RecordConfig)
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    seed: int = 0
    instructor: str = SCRIPTED
    scale: int = 2

    @property
    def keyboard(self) -> bool:
        """A person records, at the keyboard."""
        return by_a_person(self.instructor)


#: The keyboard instructor's mode for each kind of recording session.
KEYBOARD_MODES = {"demos": "drive", "reward-labels": "label", "safety": "safety"}


def _parts(out: Path, file: str) -> list[Path]:
    """A session's files in ``out``: ``file`` and the continuations ``<stem>-part<k>.mcap``."""
    stem = file.removesuffix(".mcap")
    more = sorted(out.glob(f"{stem}-part*.mcap"), key=lambda f: int(f.stem.rpartition("part")[2]))
    return ([out / file] if (out / file).exists() else []) + more


def _by_a_person(path: Path) -> bool:
    from steer_torchrl.data import summarize

    return by_a_person(summarize(path)["instructor"])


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


def session(
    cfg: RecordingConfig, kind: str, out: Path, file: str, frames: int, *, track: str, seed: int,
    stage: str, frames_key: str, from_key: str, watched=None, labeller=None,
    progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """``frames`` samples of a ``kind`` session on ``track``, into ``out/file``.

    With ``instructor="scripted"`` the scripted instructor (or ``labeller``) records the file
    afresh. With ``instructor="keyboard"`` a person does, in a window (``watched`` drives while
    they label): what is already in ``out`` from earlier sessions of this stage counts, only
    the remainder is recorded, into the next ``<stem>-part<k>.mcap``, and a session ended early
    (Esc) keeps its file and fails the stage with a line saying how to go on.
    """
    from steer_torchrl.data import summarize
    from steer_torchrl.session import record

    env = cfg.env
    common = dict(track=track, config=cfg.record, env=env, progress=progress)
    if not cfg.keyboard:
        _keep_a_persons_file(out / file, stage, from_key)
        return record(kind, out / file, frames=frames, seed=seed, policy=watched,
                      instructor=labeller, **common)  # fmt: skip
    from steer_torchrl.instructors.keyboard import KeyboardInstructor
    from steer_torchrl.session import session_metadata

    parts = _parts(out, file)
    done = [summarize(f) for f in parts]
    want = session_metadata(kind, track, env, cfg.record)
    for info in done:
        _check_continuation(info, want, stage, from_key)
    have = sum(i["samples"] for i in done)
    if have < frames:
        stem = file.removesuffix(".mcap")
        path = out / (file if not parts else f"{stem}-part{len(parts) + 1}.mcap")
        person = KeyboardInstructor(mode=KEYBOARD_MODES[kind], policy=watched, frames=frames,
                                    scale=cfg.scale, start=have)  # fmt: skip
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
        "instructor": KEYBOARD,
        "parts": [i["path"] for i in done],
    }


def record_stage(
    cfg: RecordingConfig, kind: str, out: Path, name: str, frames: int, *, tracks: list[str],
    given: list[str], stage: str, frames_key: str, from_key: str, policy: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """A recording stage: ``frames`` samples of ``kind``, into ``out/name``.

    With several ``tracks`` (demonstrations, safety data) the samples are split evenly between
    them, one file per track (``demos-imola.mcap``; ``demos.mcap`` for a single track). The rest
    of the env config travels whole: only the track differs between the files. The recordings
    in ``given`` (a person's, say) are copied in beside them as ``given-<k>-<file name>``; with
    ``frames=0`` they are all the stage has. With ``cfg.instructor="keyboard"`` each file is a
    person's session (:func:`session`): one per track, in order, each resumable. ``policy``: a
    ``policy.pt`` that drives while the instructor labels (``record_reward``). ``frames_key``
    and ``from_key`` name the recipe's settings of the budget and of ``given`` in messages.
    """
    from steer_torchrl.data import summarize

    watched = None
    if policy is not None:
        from steer_torchrl.artifacts import load_network
        from steer_torchrl.models import make_policy_module

        watched = make_policy_module(load_network(policy, head="policy")[0])
    stem = name.removesuffix(".mcap")
    files = [name] if len(tracks) == 1 else [f"{stem}-{t}.mcap" for t in tracks]
    if frames == 0:
        files = []
    copies = {f"given-{k}-{Path(f).name}": Path(f) for k, f in enumerate(given)}
    keep = set(files) | set(copies)
    if cfg.keyboard:  # a person's continuations are the stage's too
        keep |= {p.name for f in files for p in _parts(out, f)}
    for stale in out.glob("*.mcap"):  # another setting's files must not be read along
        if stale.name not in keep:
            _keep_a_persons_file(stale, stage, from_key)
            stale.unlink()
    for copy, source in copies.items():
        shutil.copyfile(source, out / copy)
    if not files and not copies:
        raise UserError(f"record.{frames_key}=0 and no record.{from_key}: nothing to train on")
    per_file: dict[str, dict[str, Any]] = {}  # a track's recording, or a given file
    for i, (track, file) in enumerate(zip(tracks if files else [], files)):
        n = frames // len(tracks) + (i < frames % len(tracks))
        per_file[track] = session(
            cfg, kind, out, file, n, track=track, seed=cfg.seed, stage=stage,
            frames_key=frames_key, from_key=from_key, watched=watched, progress=progress,
        )  # fmt: skip
    per_file |= {copy: summarize(out / copy) for copy in copies}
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


def agent_labeller(driver, who: str, explore: float, seed: int):
    """The scripted reward labeller watching ``driver`` (e.g. a trained agent, a round's
    ``record_reward``); its name (in the MCAP) names the driver, ``who``."""
    from steer_torchrl.instructors import RewardLabeller

    class AgentLabeller(RewardLabeller):
        name = f"RewardLabeller watching {who}"
        needs_observation = True  # the recorder's env then builds the network input

    return AgentLabeller(None, policy=driver, explore=explore, seed=seed)
