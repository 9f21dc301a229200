"""Each trained run's final Q, evaluated greedily on the same starts as P's own evaluation.

The loop's evaluations (``rl.eval_every``) drive ``rl.eval_runs`` fixed starts, few enough to
keep them cheap during training. For the final comparison with P this drives each run's
``q.pt`` (the last Q, not ``q_best.pt``) by the same protocol over as many starts as P's
``p_eval.json`` holds (``EVAL_SEED`` .. ``EVAL_SEED + n - 1``: P's starts exactly), with the
arm's safety module and anchor, and writes ``eval_final.json`` beside it (and into
``--results``), which ``tools/table1.py`` prefers to the last ``eval.csv`` row. Runs that
have one are skipped. ``--best`` does the same for ``q_best.pt``, the checkpoint the loop kept
for the best in-training evaluation by the learned reward R (never by truth), into
``eval_final_best.json``; ``tools/table1.py`` adds it as a row of its own.

Examples:
    python tools/eval_final.py runs/ft_nets --out runs/final --arms il_safety il \\
        --seeds 0 1 2 3 4 --results results/final frozen_layers=4
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from steer_torchrl.atomic import write_json  # noqa: E402
from steer_torchrl.rl import ARMS  # noqa: E402
from tools.run_arms import artifacts, parse_overrides  # noqa: E402


def evaluate_run(
    cfg, nets: dict[str, Path], run: Path, runs: int, progress: bool, checkpoint: str = "q.pt"
) -> dict:
    from steer_torchrl.artifacts import load_network, safety_threshold
    from steer_torchrl.rl import SafeAgent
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
                               anchor=cfg.anchor)  # fmt: skip
    cfg.eval_runs = runs
    row = evaluate_agent(agent, cfg, r, progress)
    return {"frames": art["extra"]["frames"], **row}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="the run with P, R and S (and config.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="run_arms.py's --out")
    parser.add_argument("--arms", nargs="+", default=["il_safety"], choices=list(ARMS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--results", type=Path, help="copy eval_final.json here too")
    parser.add_argument("--best", action="store_true",
                        help="evaluate q_best.pt (the best by the in-training evaluations' R) "
                             "into eval_final_best.json instead of q.pt")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", help="the runs' RLConfig overrides, key=value")
    args = parser.parse_intermixed_args(argv)
    from steer_torchrl.pipeline import rl_config

    cfg_yaml = OmegaConf.load(args.run_dir / "config.yaml")
    nets = artifacts(args.run_dir)
    overrides = parse_overrides(args.overrides)
    p_eval = json.loads((args.out / "p_eval.json").read_text())
    runs = int(p_eval["greedy"]["p_runs"])
    for seed in args.seeds:
        for arm in args.arms:
            run = args.out / arm / f"seed{seed}"
            checkpoint, name = ("q_best.pt", "eval_final_best.json") if args.best else \
                ("q.pt", "eval_final.json")  # fmt: skip
            done = run / name
            if not (run / checkpoint).exists():
                print(f"skip {run}: no {checkpoint} (train it first)")
                continue
            if not done.exists():
                cfg = rl_config(cfg_yaml, arm, seed, **overrides)
                write_json(done, evaluate_run(cfg, nets, run, runs, not args.no_progress,
                                              checkpoint))  # fmt: skip
                print(f"wrote {done}")
            if args.results is not None:
                dest = args.results / arm / f"seed{seed}" / name
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(done, dest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
