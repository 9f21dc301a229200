"""Each trained run's final Q, evaluated greedily on the same starts as P's own evaluation.

The loop's evaluations (``rl.eval_every``) drive ``rl.eval_runs`` fixed starts, few enough to
keep them cheap during training. For the final comparison with P this drives each arm's
``q.pt`` (the last Q, not ``q_best.pt``) by the same protocol over as many starts as P's
``p_eval.json`` holds (``EVAL_SEED`` .. ``EVAL_SEED + n - 1``: P's starts exactly), with the
arm's safety module and anchor, and writes ``eval_final.json`` beside it, which
``tools/table1.py`` prefers to the last ``eval.csv`` row. Arms that have one newer than their
Q are skipped.
``--best`` does the same for ``q_best.pt``, the checkpoint the loop kept for the best
in-training evaluation by the learned reward R (never by truth), into
``eval_final_best.json``; ``tools/table1.py`` adds it as a row of its own.

Each RUN_DIR is a recipe's run directory (its ``config.yaml``, P, R, S and stage 5's
``rl/<arm>/``), such as the points of a sweep (``steer-torchrl run RECIPE -m rl.seed=0,1,2``
makes ``<run_dir>/sweep/<point>/``). Each arm is evaluated with the settings its own run
had, read from its ``config.yaml``. ``--results DIR`` copies the files into the layout the
sweep's ``--results`` wrote (``DIR/[<other keys>/][round_<k>/]<arm>/seed<s>/``).

Examples:
    steer-torchrl run paper_plus run_dir=runs/ft_nets rl.eval_every=1500 ... \\
        -m rl.seed=0,1,2,3,4 --results results/final
    python tools/eval_final.py runs/ft_nets/sweep/* --results results/final
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from steer_torchrl.atomic import write_json  # noqa: E402
from steer_torchrl.pipeline.paths import ARTIFACTS, networks_of, round_name  # noqa: E402
from steer_torchrl.pipeline.sweep import collect_results, point_of  # noqa: E402


def evaluate_run(
    cfg, nets: dict[str, Path], run: Path, runs: int, progress: bool, checkpoint: str = "q.pt"
) -> dict:
    """Arm ``run``'s ``checkpoint`` (``cfg``: its RLConfig) driven greedily over ``runs``
    fixed starts: :func:`~steer_torchrl.rl.evaluate.evaluate_agent`'s figures and its frames."""
    from steer_torchrl.artifacts import load_network, safety_threshold
    from steer_torchrl.rl import SafeAgent
    from steer_torchrl.rl.anchor import anchor_of
    from steer_torchrl.rl.evaluate import evaluate_agent

    q, art = load_network(run / checkpoint, head="q", what=f"{run}'s Q")
    r, _ = load_network(nets["reward"], head="reward")
    p, _ = load_network(nets["policy"], head="policy")
    s = threshold = None
    if cfg.uses_safety:
        s, s_art = load_network(nets["safety"], head="safety")
        threshold = safety_threshold(s_art, cfg.safety_threshold, nets["safety"])
    k = int(art["metrics"].get("frozen_layers", 0))
    agent = SafeAgent.deployed(q, s, p, threshold or 0.0, cfg.safety_hold, trunk_layers=k,
                               anchor=anchor_of(art["metrics"], cfg.anchor))  # fmt: skip
    cfg.eval_runs = runs
    row = evaluate_agent(agent, cfg, r, progress)
    return {"frames": art["extra"]["frames"], **row}


def evaluate_run_dir(run_dir: Path, best: bool, progress: bool, log=print) -> int:
    """Every arm of ``run_dir`` (each round's); returns how many it evaluated."""
    from steer_torchrl.pipeline.configs import rl_configs

    cfg_yaml = OmegaConf.load(run_dir / "config.yaml")
    nets = networks_of(run_dir, cfg_yaml.stages)
    checkpoint, name = (
        ("q_best.pt", "eval_final_best.json") if best else ("q.pt", "eval_final.json")
    )
    done = 0
    for k in range(1, int(cfg_yaml.get("rounds", 1)) + 1):
        if k > 1:  # round k's stage 5 learned from round k's R
            nets = {**nets, "reward": run_dir / round_name(ARTIFACTS["reward"], k)}
        for arm, cfg in rl_configs(cfg_yaml).items():
            run = run_dir / round_name(ARTIFACTS["q"], k) / arm
            if not (run / checkpoint).exists():
                log(f"skip {run}: no {checkpoint} (train it first)")
                continue
            if not (run / "p_eval.json").exists():
                log(f"skip {run}: no p_eval.json (its stage 5 ran without rl.eval_every)")
                continue
            done_before = (run / name).exists() and (
                (run / name).stat().st_mtime_ns >= (run / checkpoint).stat().st_mtime_ns
            )  # a stage 5 rerun since (new settings) makes a new Q: evaluate it again
            if not done_before:
                p_eval = json.loads((run / "p_eval.json").read_text())
                runs = int(p_eval["greedy"]["p_runs"])
                write_json(run / name, evaluate_run(cfg, nets, run, runs, progress, checkpoint))
                log(f"wrote {run / name}")
                done += 1
    return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="A sweep's points: python tools/eval_final.py RUN_DIR/sweep/* --results DIR",
    )
    parser.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                        help="recipe run directories (a sweep's points) with stage 5's arms")  # fmt: skip
    parser.add_argument("--results", type=Path,
                        help="copy the files here, in the layout of the sweep's --results")  # fmt: skip
    parser.add_argument("--best", action="store_true",
                        help="evaluate q_best.pt (the best by the in-training evaluations' R) "
                             "into eval_final_best.json instead of q.pt")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not (run_dir / "config.yaml").exists():
            parser.error(f"{run_dir}/config.yaml not found: give recipe run directories")
    for run_dir in args.run_dirs:
        evaluate_run_dir(run_dir, args.best, not args.no_progress)
        if args.results is not None:
            cfg = OmegaConf.load(run_dir / "config.yaml")
            collect_results(run_dir, cfg, point_of(run_dir), args.results)
    if args.results is not None:
        print(f"copied to {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
