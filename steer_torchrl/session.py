"""Record an instructor's session into MCAP: demonstrations, corrections, reward and safety labels.

The session loop is the live env's own: ``make_env`` with CruiseControl and RestartDetector,
the instructor as the policy, one sample per decision (10 Hz): the frame the agent would see,
the keys pressed on it (steering from the instructor, the pedal from CruiseControl), the label
given for it and the truth. RestartDetector's restarts start new episodes.

A ``corrections`` session (DAgger) is the other way round: the agent's policy drives, at the
agent's cruise speed, and the instructor's key for each state it visits is recorded as the
demonstration (:class:`~steer_torchrl.instructors.Corrector`). The file is a ``demos``
recording (its keys are the instructor's, as in any demonstration; the metadata says
``"session": "corrections"``), readable with the demonstrations for the imitation stage; the
key the game actually got is kept in truth as ``executed_steer`` (and ``instructor_drove``).

Examples:
    >>> import tempfile
    >>> from steer_torchrl.session import record
    >>> path = tempfile.mkdtemp() + "/demos.mcap"
    >>> info = record("demos", path, frames=30, progress=False)
    >>> info["samples"]
    30
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from steer_torchrl.data import Recorder, summarize
from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.game import GameConfig
from steer_torchrl.instructors import (
    Corrector,
    DriverConfig,
    RewardLabeller,
    SafetyDriver,
    ScriptedDriver,
)
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.threads import torch_threads
from steer_torchrl.transforms import CruiseControl
from steer_torchrl.transforms.cruise_control import CRUISE_KMH

__all__ = ["KINDS", "RecordConfig", "make_instructor", "record", "session_metadata"]

KINDS = ("demos", "reward-labels", "safety", "corrections")


@dataclasses.dataclass
class RecordConfig:
    """How sessions are recorded (defaults follow the paper where it says).

    Attributes:
        demo_kmh: cruise speed while demonstrating (the paper's demonstrator drove "fast";
            the RL stage runs at 50 km/h).
        label_kmh: cruise speed while labelling (the agent's 50 km/h).
        key_noise: the demonstrator's probability of a random key (human inconsistency).
        reaction_delay: the demonstrator's reaction delay in decisions.
        wander: how far the demonstrator's racing line wanders across the road (a fraction
            of the usable half width; 0 holds the centre). A line the network cannot see makes
            the keys look random to it: keep it small.
        burst_prob: the demonstrator's lapses (see ``DriverConfig.burst_prob``; not acted on
            yet: the demonstrations hold no lapses).
        explore: the reward labeller's probability of a random-key burst per decision.
        beta: in a ``corrections`` session, the probability per decision that the
            instructor's key is executed instead of the policy's (DAgger's mixture; 0: the
            policy always drives).
        lapses: in a ``corrections`` session, the probability per decision that a lapse of the
            driving policy begins, a random steering key held for 3-8 decisions while the
            instructor goes on labelling (:class:`~steer_torchrl.instructors.Corrector`), so
            that the corrections show recoveries (0: none).
    """

    demo_kmh: float = ranged(60.0, ge=0.0, what="the demonstrator's cruise speed")
    label_kmh: float = ranged(CRUISE_KMH, ge=0.0, what="the labeller's cruise speed")
    key_noise: float = ranged(0.02, ge=0.0, le=1.0, what="a probability")
    reaction_delay: int = ranged(0, ge=0, what="decisions of reaction delay")
    wander: float = ranged(0.15, ge=0.0, le=1.0, what="a fraction of the half width")
    burst_prob: float = ranged(0.02, ge=0.0, le=1.0, what="a probability")
    explore: float = ranged(0.03, ge=0.0, le=1.0, what="a probability")
    beta: float = ranged(0.0, ge=0.0, le=1.0, what="a probability")
    lapses: float = ranged(0.0, ge=0.0, le=1.0, what="a probability")

    def __post_init__(self) -> None:
        check_ranges(self, "record.")


def make_instructor(kind: str, env, seed: int = 0, policy=None, config: RecordConfig | None = None):
    """The scripted instructor of a kind of session."""
    config = config or RecordConfig()
    if kind == "demos":
        cfg = DriverConfig(
            key_noise=config.key_noise,
            reaction_delay=config.reaction_delay,
            wander_std=config.wander,
            burst_prob=config.burst_prob,
        )
        return ScriptedDriver(env, cfg, seed=seed)
    if kind == "reward-labels":
        return RewardLabeller(env, policy=policy, explore=config.explore, seed=seed)
    if kind == "safety":
        return SafetyDriver(env, seed=seed)
    if kind == "corrections":
        if policy is None:
            raise ValueError("a corrections session needs the policy that drives: pass policy=")
        # The demonstrator's line, without its lapses and key noise: the key it means.
        cfg = DriverConfig(reaction_delay=config.reaction_delay, wander_std=config.wander)
        return Corrector(env, policy, beta=config.beta, config=cfg, seed=seed, lapses=config.lapses)
    raise ValueError(f"unknown recording kind {kind!r}; choose one of {list(KINDS)}")


def _session_env(kind: str, track: str, env: EnvConfig, config: RecordConfig) -> EnvConfig:
    """The env a session of ``kind`` drives: ``env`` on ``track`` at the session's speed."""
    kmh = config.demo_kmh if kind == "demos" else config.label_kmh
    return dataclasses.replace(env, game=dataclasses.replace(env.game, track=track), cruise_kmh=kmh)


def session_metadata(
    kind: str, track: str, env: EnvConfig | None = None, config: RecordConfig | None = None
) -> dict[str, Any]:
    """What a file recorded by :func:`record` with these arguments says of its session, as
    :func:`~steer_torchrl.data.summarize` reads it back (``kind``, ``tracks``, and the
    metadata's ``cruise_kmh`` and ``game``): a session continued in a second file must match."""
    env_cfg = _session_env(kind, track, env or EnvConfig(), config or RecordConfig())
    meta = json.loads(json.dumps({"cruise_kmh": env_cfg.cruise_kmh,
                                  "game": dataclasses.asdict(env_cfg.game)}))  # fmt: skip
    return {"kind": "demos" if kind == "corrections" else kind, "tracks": [track]} | meta


def _truth(td) -> dict[str, Any]:
    return {k: v.item() for k, v in td.get("truth").items()}


def record(
    kind: str,
    out: str | Path | None,
    *,
    track: str = "county",
    frames: int = 1000,
    seed: int = 0,
    instructor=None,
    policy=None,
    config: RecordConfig | None = None,
    game: dict | None = None,
    env: EnvConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Record ``frames`` samples of a session of ``kind`` on ``track`` into ``out`` (MCAP).

    Args:
        kind: ``demos``, ``corrections``, ``reward-labels`` or ``safety``.
        out: the ``.mcap`` file to write; ``None`` runs the session without writing (a dry
            run: the baseline of ``tools/bench_record.py``).
        track: the track to drive.
        frames: samples to record (10 per second of game time).
        seed: seeds the game and the instructor.
        instructor: a callable ``td -> td`` writing ``action`` (and ``label``); default the
            scripted instructor of ``kind`` (:func:`make_instructor`).
        policy: for ``reward-labels``, the policy the labeller watches, for ``corrections``
            the policy that drives (e.g. the imitation policy, ``make_policy_module(P)``); it
            reads ``observation``, so the env then builds the network input.
        config: recording settings.
        game: extra :class:`~steer_torchrl.game.GameConfig` fields.
        env: the run's whole env config (frame gap, input size, restart settings, extra
            transforms, the game's latency and physics rate): the session sees what the agent
            will. ``track``, the cruise speed and whether the network input is built still
            come from the arguments above. Default: ``EnvConfig()`` with ``game``.
        progress: show a progress bar.

    Returns:
        :func:`steer_torchrl.data.summarize` of the written file, with ``seconds`` and ``fps``
        of the session loop; for ``corrections`` also ``corrected``, the fraction of samples
        whose recorded key differs from the executed one, and ``accidents`` (truth events).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown recording kind {kind!r}; choose one of {list(KINDS)}")
    config = config or RecordConfig()
    if env is None:
        env = EnvConfig(game=GameConfig(track=track, **(game or {})))
    elif game:
        env = dataclasses.replace(env, game=dataclasses.replace(env.game, **game))
    env_cfg = dataclasses.replace(
        _session_env(kind, track, env, config),
        network_input=policy is not None or getattr(instructor, "needs_observation", False),
    )
    kmh = env_cfg.cruise_kmh
    env = make_env(env_cfg)
    env.set_seed(seed)
    if instructor is None:
        instructor = make_instructor(kind, env, seed=seed, policy=policy, config=config)
    cruise = next(t for t in env.transform if isinstance(t, CruiseControl))
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
    name = getattr(instructor, "name", type(instructor).__name__)
    meta = {"seed": seed, "cruise_kmh": kmh, "game": dataclasses.asdict(env_cfg.game)}
    corrections = kind == "corrections"
    if corrections:
        meta |= {"session": "corrections", "beta": config.beta}
        if config.lapses:
            meta |= {"lapses": config.lapses}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=frames, desc=f"recording {kind} on {track}", unit="frame")
    if out is None:
        rec = _NoRecorder()
    else:
        file_kind = "demos" if corrections else kind  # corrections are demonstrations
        rec = Recorder(out, kind=file_kind, track=track, instructor=name, metadata=meta)
    t0 = time.perf_counter()
    with rec, torch.no_grad(), torch_threads(1):
        td = env.reset()
        episodes, corrected, accidents, samples = 1, 0, 0, 0
        rec.begin_episode()
        for _ in range(frames):
            td = instructor(td)
            if getattr(instructor, "stopped", False):  # the person pressed Esc
                break
            label = td.get("label", None)
            steer = executed = int(td.get("action").argmax())
            truth = _truth(td)
            if corrections:  # record the instructor's key; the game gets the executed one
                steer = int(td.get("instructor_action").argmax())
                truth |= {
                    "executed_steer": executed,
                    "instructor_drove": bool(td.get("instructor_drove")),
                }
                corrected += int(steer != executed)
            rec.add(
                td.get("pixels"),
                steer=steer,
                pedal=int(cruise.pedal(td.get(("hud", "speed")))),
                label=None if label is None or kind in ("demos", "corrections") else int(label),
                truth=truth,
            )
            samples += 1
            td, nxt = env.step_and_maybe_reset(td)
            nt = td.get(("next", "truth"))
            accidents += int(nt.get("off_road_event")) + int(nt.get("crash_event"))
            if td.get(("next", "done")).item():
                rec.begin_episode()
                episodes += 1
            td = nxt.exclude("label", "instructor_action", "instructor_drove")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(episodes=episodes, refresh=False)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    env.close()
    extra = {"seconds": seconds, "fps": samples / seconds}
    if corrections:
        extra |= {"corrected": corrected / max(1, samples), "accidents": accidents}
    if out is None:
        return {"samples": samples, **extra}
    return {**summarize(out), **extra}


class _NoRecorder:
    """Stands in for :class:`Recorder` when ``out`` is None (a dry run, for benchmarks)."""

    def begin_episode(self, *args, **kwargs) -> None:
        pass

    def add(self, *args, **kwargs) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass
