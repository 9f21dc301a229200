"""DAgger rounds for the imitation policy P (:mod:`steer_torchrl.stages.dagger`) from the shell.

P drives, the scripted instructor's key for each visited state is recorded (a
``corrections`` recording), P retrains on demonstrations + corrections, P is evaluated; once
per round. The env, the instructor's line and the imitation settings come from a run's
``config.yaml``; ``OUT/round<i>/`` keeps each round and ``OUT/dagger.json`` the figures. A
rerun with more ``--rounds`` reuses the rounds already done.

Usage (the figures of BENCHMARKS.md's issue-4 section)::

    nice -n 5 python tools/dagger.py --demos runs/measure/record_demos/demos.mcap \\
        --policy runs/measure/imitation/policy.pt --config runs/measure/config.yaml \\
        --out runs/dagger --rounds 2 --frames 5000 --epochs 3 --warm-start --channels-last
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.envs import EnvConfig
from steer_torchrl.models import CNNConfig
from steer_torchrl.session import RecordConfig
from steer_torchrl.stages.dagger import DAggerConfig, dagger
from steer_torchrl.stages.fit import TrainConfig
from steer_torchrl.stages.imitation import ImitationConfig


def _settings(config: str | None) -> tuple[EnvConfig, dict, dict]:
    """The env, the recording and the imitation settings of a run's ``config.yaml``."""
    if config is None:
        return EnvConfig(), {}, {}
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(config), resolve=True)
    rec = cfg.get("record", {})
    record_kw = {k: rec[k] for k in ("reaction_delay", "wander") if k in rec}
    train = dict(cfg.get("stage", {}).get("imitation", {}))
    train["dropout"] = cfg.get("model", {}).get("dropout", 0.2)
    return EnvConfig.from_mapping(cfg["env"]), record_kw, train


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--demos", nargs="+", required=True, help="demonstration recordings")
    ap.add_argument("--policy", required=True, help="the initial P (policy.pt)")
    ap.add_argument("--config", help="a run's config.yaml (env, recording, imitation settings)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=5000, help="corrections per round")
    ap.add_argument("--beta", type=float, default=0.0, help="instructor's share of decisions")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--lr", type=float, default=None, help="default: the config's")
    ap.add_argument("--warm-start", action="store_true", help="start each round from the last P")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch threads while training")
    ap.add_argument("--eval-runs", type=int, default=10, help="evaluation runs after each round")
    ap.add_argument("--eval-seconds", type=float, default=300.0)
    ap.add_argument("--final-runs", type=int, default=None, help="runs after the last round")
    ap.add_argument("--final-seconds", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    env, record_kw, train_kw = _settings(args.config)
    dropout = train_kw.pop("dropout", 0.2)
    train_kw = {**train_kw, "epochs": args.epochs, "seed": args.seed, "threads": args.threads}
    if args.lr is not None:
        train_kw["lr"] = args.lr
    cfg = DAggerConfig(
        rounds=args.rounds,
        frames=args.frames,
        beta=args.beta,
        warm_start=args.warm_start,
        imitation=ImitationConfig(
            train=TrainConfig(**train_kw),
            cnn=CNNConfig(head="policy", dropout=dropout, channels_last=args.channels_last),
        ),
        record=RecordConfig(**record_kw),
        seed=args.seed,
        eval_runs=args.eval_runs,
        eval_seconds=args.eval_seconds,
    )
    final = None
    if args.final_runs is not None or args.final_seconds is not None:
        final = (
            args.eval_runs if args.final_runs is None else args.final_runs,
            args.eval_seconds if args.final_seconds is None else args.final_seconds,
        )
    demos = FrameDataset.from_recordings(args.demos, env, progress=True)
    res = dagger(cfg, demos, args.policy, args.out, env, progress=True, final_eval=final)
    summary = {"args": vars(args), "rounds": res["rounds"], "artifact": res["artifact"]}
    (Path(args.out) / "dagger.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
