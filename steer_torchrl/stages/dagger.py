"""DAgger rounds after stage 2: P drives, the instructor corrects, P retrains on everything.

Behavioural cloning from the instructor's own drives suffers covariate shift: P drifts into
states the instructor never visited and nobody showed it how to come back (Ross, Gordon &
Bagnell 2011). Each round:

1. ``record("corrections", ...)``: the current P drives at the agent's cruise speed (with
   probability ``beta`` a decision is the instructor's) and the scripted instructor's key for
   each visited state is recorded as the demonstration;
2. the imitation stage retrains P on the demonstrations plus all corrections so far, each
   recording split 80/20 on its own (:func:`~steer_torchrl.stages.fit.split`),
   starting from the previous P (``warm_start``) or from scratch;
3. optionally, P drives ``eval_runs`` evaluation runs (:func:`drive_policy`).

``out_dir/round<i>/`` keeps each round (``corrections.mcap``, ``imitation/``, ``runs.json``);
``out_dir/policy.pt`` is the last round's P and ``out_dir/dagger.json`` one row per round. A
rerun with more rounds reuses the rounds already done.

Examples:
    >>> from steer_torchrl.stages.dagger import DAggerConfig
    >>> DAggerConfig().rounds, DAggerConfig().frames, DAggerConfig().beta
    (2, 5000, 0.0)
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from steer_torchrl.artifacts import load_network
from steer_torchrl.atomic import atomic_path
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.envs import EnvConfig
from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import CNNConfig, make_policy_module
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.session import RecordConfig, record
from steer_torchrl.stages.evaluate import drive_policy
from steer_torchrl.stages.fit import TrainConfig, split
from steer_torchrl.stages.imitation import ImitationConfig, imitation

__all__ = ["DAggerConfig", "dagger", "policy_accuracy"]


@dataclasses.dataclass
class DAggerConfig:
    """The DAgger rounds' settings (measured in BENCHMARKS.md, "The supervised stages on the
    built-in default").

    Attributes:
        rounds: correct-and-retrain rounds.
        frames: corrections recorded per round (10 per second of P's driving).
        beta: probability per decision that the instructor's key is executed (Ross et al.'s
            mixture; 0: P always drives, the instructor only labels).
        lapses: probability per decision that a lapse of P begins while it drives for
            corrections: a random steering key held for 3-8 decisions, the instructor labelling
            throughout, so that the corrections show P how to recover (DART's injected noise;
            0: P drives as it would, Ross et al.'s DAgger).
        warm_start: each round's training starts from the previous P.
        imitation: the retraining (paper's settings; few epochs suffice from a warm start).
        record: the instructor's settings (``wander``, ``reaction_delay``); ``label_kmh`` is
            set to the env's cruise speed, ``beta`` to the above.
        seed: seeds the sessions (round ``i`` drives seed ``seed + 500 + i``) and training.
        eval_runs: evaluation runs after each round (0: none); seeds ``1000 + seed ...``.
        eval_seconds: game time per evaluation run.
    """

    rounds: int = ranged(2, ge=1, what="correct-and-retrain rounds")
    frames: int = ranged(5000, ge=1, what="corrections per round")
    beta: float = ranged(0.0, ge=0.0, le=1.0, what="a probability")
    lapses: float = ranged(0.0, ge=0.0, le=1.0, what="a probability")
    warm_start: bool = True
    imitation: ImitationConfig = dataclasses.field(
        default_factory=lambda: ImitationConfig(
            train=TrainConfig(epochs=3, lr=2e-3, threads=1),
            cnn=CNNConfig(head="policy", dropout=0.2, channels_last=True),
        )
    )
    record: RecordConfig = dataclasses.field(default_factory=RecordConfig)
    seed: int = 0
    eval_runs: int = ranged(0, ge=0, what="evaluation runs per round (0: none)")
    eval_seconds: float = ranged(300.0, gt=0.0, what="game seconds per evaluation run")

    def __post_init__(self) -> None:
        check_ranges(self, "dagger.")


def policy_accuracy(policy: str | Path, data: FrameDataset, idx: torch.Tensor) -> float:
    """The fraction of samples ``idx`` on which P's greedy key is the recorded one."""
    if len(idx) == 0:
        return float("nan")
    p, _ = load_network(policy, head="policy")
    hits = 0
    with torch.no_grad():
        for start in range(0, len(idx), 256):
            batch = data.batch(idx[start : start + 256])
            keys = p(batch["observation"]).argmax(-1)
            hits += int((keys == batch["action"].float().argmax(-1)).sum())
    return hits / len(idx)


def _runs_summary(runs: list[dict], hz: float) -> dict[str, Any]:
    return {
        "eval_runs": len(runs),
        "eval_seconds": runs[0]["decisions"] / hz if runs else 0.0,
        "clean_runs": sum(r["accidents"] == 0 for r in runs),
        "accidents": [r["accidents"] for r in runs],
    }


def dagger(
    cfg: DAggerConfig,
    demos: FrameDataset,
    policy: str | Path,
    out_dir: str | Path,
    env: EnvConfig | None = None,
    progress: bool = True,
    final_eval: tuple[int, float] | None = None,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Run ``cfg.rounds`` DAgger rounds from ``policy``; writes ``out_dir/policy.pt``.

    Args:
        cfg: the rounds' settings.
        demos: the demonstrations P was trained on (:class:`FrameDataset`).
        policy: the imitation stage's ``policy.pt``.
        out_dir: the stage's directory.
        env: the agent's env (cruise speed, screen, frame gap); defaults to ``EnvConfig()``.
        progress: show progress bars.
        final_eval: ``(runs, seconds)`` of the evaluation after the last round, instead of
            ``cfg.eval_runs`` / ``cfg.eval_seconds``.
        logger: also log each retraining's epochs there (experiments
            ``<stage>/round<r>/imitation``).

    Returns:
        ``artifact`` (the final P), the last round's validation metrics and ``rounds``: per
        round the corrections (``corrected``: the fraction where the instructor's key differs
        from the executed one), the validation accuracy on all / demonstration / correction
        samples, the evaluation (if any) and the seconds each part took.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = env or EnvConfig()
    rcfg = dataclasses.replace(
        cfg.record, label_kmh=env.cruise_kmh, beta=cfg.beta, lapses=cfg.lapses
    )
    parts, rows = [demos], []
    hz = env.game.decision_hz
    current = Path(policy)
    t_all = time.perf_counter()
    res: dict[str, Any] = {}
    for r in range(1, cfg.rounds + 1):
        rdir = out_dir / f"round{r}"
        rdir.mkdir(parents=True, exist_ok=True)
        row: dict[str, Any] = {"round": r}
        # 1. P drives, the instructor says which key it would press.
        t = time.perf_counter()
        done = rdir / "record.json"
        if done.exists():  # a rerun: this round's corrections are recorded already
            row |= json.loads(done.read_text())
        else:
            p, _ = load_network(current, head="policy")
            info = record(
                "corrections", rdir / "corrections.mcap", track=env.game.track,
                frames=cfg.frames, seed=cfg.seed + 500 + r, policy=make_policy_module(p),
                config=rcfg, env=env, progress=progress,
            )  # fmt: skip
            rec = {
                "corrections": info["samples"],
                "corrected": round(info["corrected"], 4),
                "accidents_while_correcting": info["accidents"],
                "record_s": round(time.perf_counter() - t, 1),
            }
            done.write_text(json.dumps(rec))
            row |= rec
        parts.append(FrameDataset.from_recordings(rdir / "corrections.mcap", env))
        # 2. Retrain P on the demonstrations and every correction so far.
        t = time.perf_counter()
        data = FrameDataset.concat(parts)
        res = imitation(
            cfg.imitation,
            data,
            rdir / "imitation",
            progress=progress,
            init=current if cfg.warm_start else None,
            logger=logger,
        )
        current = Path(res["artifact"])
        _, val_idx = split(data, cfg.imitation.train)
        n = len(demos)
        row |= {
            "samples": len(data),
            "val_accuracy": round(res["accuracy"], 4),
            "best_epoch": res["best_epoch"],
            "val_accuracy_demos": round(policy_accuracy(current, data, val_idx[val_idx < n]), 4),
            "val_accuracy_corrections": round(
                policy_accuracy(current, data, val_idx[val_idx >= n]), 4
            ),
            "train_s": round(time.perf_counter() - t, 1),
        }
        # 3. Evaluate (truth counts the accidents).
        runs_n, seconds = cfg.eval_runs, cfg.eval_seconds
        if r == cfg.rounds and final_eval is not None:
            runs_n, seconds = final_eval
        if (rdir / "runs.json").exists():  # a rerun: this round was evaluated already
            row |= _runs_summary(json.loads((rdir / "runs.json").read_text()), hz)
        elif runs_n > 0:
            t = time.perf_counter()
            p, _ = load_network(current, head="policy")
            seeds = range(1000 + cfg.seed, 1000 + cfg.seed + runs_n)
            runs = drive_policy(make_policy_module(p), env, seconds, seeds, progress=progress)
            (rdir / "runs.json").write_text(json.dumps(runs, indent=1))
            row |= {**_runs_summary(runs, hz), "eval_s": round(time.perf_counter() - t, 1)}
        row["wall_s"] = round(time.perf_counter() - t_all, 1)
        rows.append(row)
        (out_dir / "dagger.json").write_text(json.dumps({"rounds": rows}, indent=1))
        if progress:
            print(json.dumps(row), flush=True)
    final = out_dir / "policy.pt"
    with atomic_path(final) as tmp:
        shutil.copyfile(current, tmp)
    metrics = {k: v for k, v in res.items() if k != "artifact"}
    return {"artifact": str(final), **metrics, "rounds": rows}
