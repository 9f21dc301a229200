"""The paper's alternation of stages 3 and 5 (``rounds``), over several seeds on one run.

A recipe with ``rounds: N`` runs its rounds once, with the run's seed. Evidence needs seeds:
this tool reads a finished run (its ``config.yaml``, P, S and round 1's R and labels) and, for
every seed ``k``, repeats what the recipe's rounds do:

* round 1: stage 5 on the run's R, each arm in ``OUT/round_1/<arm>/seed<k>/``;
* round ``j >= 2``: the instructor labels ``record.reward_frames`` states that round
  ``j-1``'s agent of seed ``k`` visits (arm ``--driver``, the recipe's ``rounds_arm``;
  labeller seed ``k + 1000 (j-1)``, as in the recipe), R is trained afresh from P's trunk on
  the labels of rounds ``1..j`` together (seed ``k``), and stage 5 runs again on that R, from
  the same initialisation and at the same budget, in ``OUT/round_<j>/<arm>/seed<k>/``.

The recording and R of round ``j`` for seed ``k`` are in ``OUT/round_<j>/seed<k>/``, each with a
``stage.json`` once done: rerun the same command after a kill and it resumes (stage 5's jobs
from their checkpoints). Every arm is also judged by round 1's R (``avg_judge_reward``), so
rewards are comparable across rounds. With ``--results DIR`` the metrics CSVs and each round's
recording and R metrics are copied under ``DIR/round_<j>/``.

Examples:
    nohup python tools/run_rounds.py runs/t1_paper_plus --out runs/t1_paper_plus/rounds \\
        --seeds 0 1 2 --jobs 2 --results results/rounds/paper_plus \\
        frames=4500 epoch_frames=750 checkpoint_frames=750 policy_eval_frames=750 \\
        learning_starts=300 target_update_interval=150 > runs/rounds.log 2>&1 &
    python tools/compare.py round_1=results/rounds/paper_plus/round_1 \\
        round_2=results/rounds/paper_plus/round_2 --arms il_safety --frames 4500
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from steer_torchrl.atomic import write_json  # noqa: E402
from steer_torchrl.pipeline import ARTIFACTS, rl_config  # noqa: E402
from steer_torchrl.pipeline.rounds import record_watching_agent, reward_from_rounds  # noqa: E402
from steer_torchrl.rl import ARMS, run_arms  # noqa: E402
from tools.run_arms import artifacts, parse_overrides  # noqa: E402


def _done(path: Path) -> dict | None:
    info = path / "stage.json"
    return json.loads(info.read_text()) if info.exists() else None


def _mark(path: Path, metrics: dict) -> None:
    write_json(path / "stage.json", {"status": "done", "metrics": metrics})


def prepare_round(cfg: DictConfig, run_dir: Path, out: Path, j: int, seed: int, driver: str,
                  progress: bool) -> Path:  # fmt: skip
    """Round ``j``'s labels and R for ``seed`` (each skipped once done); returns R's path."""
    import torch

    torch.set_num_threads(1)  # one process per seed, side by side
    cfg = cfg.copy()
    cfg.seed = seed
    nets = artifacts(run_dir)
    here = out / f"round_{j}" / f"seed{seed}"
    rec = here / "record_reward"
    if _done(rec) is None:
        rec.mkdir(parents=True, exist_ok=True)
        q = out / f"round_{j - 1}" / driver / f"seed{seed}" / "q.pt"
        who = f"round_{j - 1}/{driver}/seed{seed}/q.pt"
        _mark(rec, record_watching_agent(
            cfg, rec / "reward-labels.mcap", q, driver, nets["policy"], nets["safety"],
            seed=seed + 1000 * (j - 1), who=who, progress=progress,
        ))  # fmt: skip
    ind = here / "reward_induction"
    if _done(ind) is None:
        ind.mkdir(parents=True, exist_ok=True)
        labels = [run_dir / ARTIFACTS["reward_labels"]]
        labels += [out / f"round_{i}" / f"seed{seed}" / "record_reward" for i in range(2, j + 1)]
        _mark(ind, reward_from_rounds(cfg, ind, labels, nets["policy"], progress))
    return ind / "reward.pt"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run with P, R, S and R's labels")
    parser.add_argument("--out", type=Path, required=True, help="where the rounds go")
    parser.add_argument("--rounds", type=int, default=2, help="rounds in all (round 1 included)")
    parser.add_argument("--arms", nargs="+", default=None, choices=ARMS,
                        help="arms trained in every round (default: the driver's arm)")  # fmt: skip
    parser.add_argument("--driver", choices=ARMS, default=None,
                        help="whose agent drives while the next round is labelled (default: the recipe's rounds_arm)")  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="processes side by side")
    parser.add_argument("--results", type=Path, help="copy the metrics here when done")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", help="RLConfig fields, key=value (frames=4500)")
    args = parser.parse_intermixed_args(argv)
    config = args.run_dir / "config.yaml"
    if not config.exists():
        parser.error(f"{config} not found: give the directory of a recipe run")
    if args.rounds < 2:
        parser.error(f"--rounds {args.rounds}: a comparison needs at least 2")
    cfg = OmegaConf.load(config)
    driver = args.driver or cfg.rounds_arm
    arms = args.arms or [driver]
    if driver not in arms:
        parser.error(f"--driver {driver!r} must be one of the trained --arms {arms}")
    try:
        overrides = parse_overrides(args.overrides)
    except ValueError as err:
        parser.error(str(err))
    nets = artifacts(args.run_dir)
    progress = not args.no_progress
    pool = ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn"))
    rewards = {s: nets["reward"] for s in args.seeds}
    for j in range(1, args.rounds + 1):
        if j > 1:
            futures = {
                s: pool.submit(prepare_round, cfg, args.run_dir, args.out, j, s, driver, progress)
                for s in args.seeds
            }
            rewards = {s: f.result() for s, f in futures.items()}
        try:
            jobs = [
                (rl_config(cfg, arm, s, **overrides), args.out / f"round_{j}" / arm / f"seed{s}",
                 nets["policy"], rewards[s], nets["safety"])
                + ((nets["reward"],) if j > 1 else ())  # judged by round 1's R as well
                for arm in arms for s in args.seeds
            ]  # fmt: skip
        except (TypeError, ValueError) as err:
            parser.error(str(err))
        print(f"round {j}: stage 5, arms {arms}, seeds {args.seeds}", flush=True)
        run_arms(jobs, args.jobs, progress)
        if args.results is not None:
            for job in jobs:
                rel = job[1].relative_to(args.out)
                dest = args.results / rel / "metrics.csv"
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(job[1] / "metrics.csv", dest)
            for s in args.seeds if j > 1 else []:
                for stage in ("record_reward", "reward_induction"):
                    src = args.out / f"round_{j}" / f"seed{s}" / stage / "stage.json"
                    dest = args.results / f"round_{j}" / f"seed{s}" / f"{stage}.json"
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src, dest)
    pool.shutdown()
    if args.results is not None:
        print(f"metrics copied to {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
