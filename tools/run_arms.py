"""Stage 5's arms over several seeds on one run's P, R and S: the runs behind Table 1.

The recipe's ``rl`` stage trains each arm once, with the run's seed. Evidence needs seeds:
this tool reads a finished run (its ``config.yaml`` and its stage-2..4 artifacts), and trains
every ``(arm, seed)`` into ``OUT/<arm>/seed<k>/`` with the run's own env and ``rl`` settings
(plus ``key=value`` overrides of ``rl``), ``--jobs`` processes side by side. Each job
checkpoints and resumes: rerun the same command after a kill. With ``--results DIR`` each
job's ``metrics.csv`` is copied to ``DIR/<arm>/seed<k>/metrics.csv`` when it finishes
(``results/`` is committed; run directories are not).

Examples:
    nohup python tools/run_arms.py runs/t1_paper_plus --out runs/t1_paper_plus/arms \\
        --seeds 0 1 2 --jobs 2 --results results/table1/paper_plus \\
        frames=15000 epoch_frames=750 checkpoint_frames=750 policy_eval_frames=750 \\
        learning_starts=300 target_update_interval=150 > runs/t1_arms.log 2>&1 &
    python tools/table1.py results/table1/paper_plus
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from omegaconf import OmegaConf

from steer_torchrl.pipeline import rl_config
from steer_torchrl.pipeline.paths import networks_of
from steer_torchrl.pipeline.sweep import RESULT_FILES
from steer_torchrl.rl import ARMS, run_arms


def artifacts(run_dir: Path) -> dict[str, Path]:
    """P (DAgger's where the run had it, as the recipe hands it on), R and S of a run."""
    found = networks_of(run_dir, OmegaConf.load(run_dir / "config.yaml").stages)
    missing = [str(p) for p in found.values() if not p.exists()]
    if missing:
        raise SystemExit(f"error: {run_dir} lacks {missing}; run its stages 2-4 first")
    return found


def _parse_value(text: str):
    return OmegaConf.create({"v": text}).v if text.startswith("[") else _scalar(text)


def _scalar(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "null": None}.get(text.lower(), text)


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` (or ``rl.key=value``) overrides of RLConfig, values typed."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not key=value")
        overrides[key.removeprefix("rl.")] = _parse_value(value)
    return overrides


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run with P, R and S (and config.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="where the arms' runs go")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (one process each)")
    parser.add_argument("--results", type=Path, help="copy each metrics.csv here when done")
    parser.add_argument(
        "--policy", type=Path, help="another P than the run's (e.g. imitation's, to ablate DAgger)"
    )
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "overrides", nargs="*", help="RLConfig fields, key=value (e.g. frames=15000)"
    )
    args = parser.parse_intermixed_args(argv)  # options and key=value overrides in any order
    config = args.run_dir / "config.yaml"
    if not config.exists():
        parser.error(f"{config} not found: give the directory of a recipe run")
    cfg = OmegaConf.load(config)
    try:
        overrides = parse_overrides(args.overrides)
    except ValueError as err:
        parser.error(str(err))
    nets = artifacts(args.run_dir)
    if args.policy is not None:
        if not args.policy.exists():
            parser.error(f"--policy {args.policy} not found")
        nets["policy"] = args.policy
    try:
        jobs = [
            (rl_config(cfg, arm, seed, **overrides), args.out / arm / f"seed{seed}",
             nets["policy"], nets["reward"], nets["safety"])
            for seed in args.seeds for arm in args.arms
        ]  # fmt: skip
    except (TypeError, ValueError) as err:
        parser.error(str(err))
    first = jobs[0][0]
    if first.eval_every:
        # P's evaluation is the same for every job (one P, the fixed starts, its own epsilon
        # generator): made once here, copied into each run, where the loop finds it done.
        shared = args.out / "p_eval.json"
        args.out.mkdir(parents=True, exist_ok=True)  # a fresh --out: P's evaluation lands first
        if not shared.exists():
            from steer_torchrl.artifacts import load_network, safety_threshold
            from steer_torchrl.atomic import write_json
            from steer_torchrl.rl.evaluate import evaluate_policy_p

            p, _ = load_network(nets["policy"], head="policy")
            r, _ = load_network(nets["reward"], head="reward")
            s, art = load_network(nets["safety"], head="safety")  # S watches P (false alarms)
            watch = (s, safety_threshold(art, first.safety_threshold, nets["safety"]))
            write_json(shared, evaluate_policy_p(p, first, r, not args.no_progress, watch))
        for job in jobs:
            job[1].mkdir(parents=True, exist_ok=True)
            if not (job[1] / "p_eval.json").exists():
                shutil.copyfile(shared, job[1] / "p_eval.json")
    # Longest first is not needed: every job has the same budget. Seeds outer, arms inner, so
    # a partial run has every arm at the first seeds.
    run_arms(jobs, args.jobs, not args.no_progress)
    if args.results is not None:
        for job in jobs:
            out_dir = job[1]
            dest = args.results / out_dir.relative_to(args.out)
            dest.mkdir(parents=True, exist_ok=True)
            for name in RESULT_FILES:  # metrics.csv; the greedy evaluation (rl.eval_every)
                if (out_dir / name).exists():
                    shutil.copyfile(out_dir / name, dest / name)
        print(f"metrics copied to {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
