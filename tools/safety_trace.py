"""When does the safety module take over, and does P bring the car back? A per-decision trace.

A Q of random initial weights (``torch.manual_seed(0)``: it mostly holds one key, so the car
leaves the road at the first bend, like the Random arm at its hand-off) drives greedily with a
run's S and P as its safety module, on ``--runs`` fixed starts of ``--seconds`` each. Printed:
how many takeover segments began with the car still on the road and how many ended on it,
accidents and restarts, and the first segments decision by decision (``T``/``.``: takeover
or not; ``o``/``X``: on or off the road after the decision; the key pressed; S's score; ``!``
an accident; ``R`` a restart).

Examples:
    python tools/safety_trace.py runs/ft_nets                      # its safety/safety.pt
    python tools/safety_trace.py runs/la5 --policy runs/la5/imitation/policy.pt
    python tools/safety_trace.py runs/la5 --q runs/la5/sweep/rl.seed=1/rl/random_safety/q.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere


def trace(
    run_dir: Path,
    policy: Path,
    runs: int,
    seconds: float,
    q_path: Path | None = None,
    threshold: float | None = None,
    hold: int = 0,
    oracle: bool = False,
) -> list[dict]:
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from steer_torchrl.artifacts import load_network, safety_threshold
    from steer_torchrl.envs import make_env
    from steer_torchrl.envs.make_env import EnvConfig
    from steer_torchrl.instructors.scripted import ScriptedDriver
    from steer_torchrl.models import PaperCNN
    from steer_torchrl.rl import SafeAgent
    from steer_torchrl.rl.evaluate import EVAL_SEED

    s, s_art = load_network(run_dir / "safety" / "safety.pt", head="safety")
    p, _ = load_network(policy, head="policy")
    torch.manual_seed(0)
    q, trunk = PaperCNN(head="q"), 0
    if q_path is not None:  # a trained arm's Q instead (its frozen trunk's layers as it ran)
        q, q_art = load_network(q_path, head="q", what=f"{q_path}'s Q")
        trunk = int(q_art["metrics"].get("frozen_layers", 0))
    limit = safety_threshold(s_art, threshold, run_dir / "safety" / "safety.pt")
    agent = SafeAgent.deployed(q, s, p, limit, hold, trunk_layers=trunk)
    cfg = dataclasses.replace(EnvConfig(), network_input=True)
    steps = int(round(seconds * cfg.game.decision_hz))
    rows = []
    for k in range(runs):
        env = make_env(cfg)
        env.set_seed(EVAL_SEED + k)
        td = env.reset()
        driver = ScriptedDriver(env, reaction_delay=0) if oracle else None  # drives takeovers
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(steps):
                td = agent(td)
                if oracle:  # it sees every decision, for its reaction queue
                    if td.get("is_init", torch.zeros(1, dtype=torch.bool)).any():
                        driver.reset()
                    safe_key = driver.act(td["truth"])
                    if td["safety", "takeover"].any():
                        one_hot = torch.nn.functional.one_hot(torch.tensor(safe_key), 3)
                        td["action"] = one_hot.to(td["action"].dtype)
                key = int(td["action"].argmax())
                td, nxt = env.step_and_maybe_reset(td)
                truth = td["next", "truth"]
                rows.append({
                    "run": k, "key": key, "score": float(td["safety", "score"].reshape(-1)[0]),
                    "take": bool(td["safety", "takeover"].any()),
                    "on_road": bool(truth["on_road"]),
                    "accident": bool(truth["off_road_event"] or truth["crash_event"]),
                    "restart": bool(td["next", "done"]),
                })  # fmt: skip
                td = nxt
        env.close()
    return rows


def segments(rows: list[dict]) -> list[tuple[int, int]]:
    """(first, last) decision of each run of consecutive takeovers, within one run."""
    from steer_torchrl.stages.evaluate import takeover_segments

    out = []
    for k in dict.fromkeys(r["run"] for r in rows):  # each run's rows, in order
        idx = [i for i, r in enumerate(rows) if r["run"] == k]
        out += [(idx[a], idx[b]) for a, b in takeover_segments([rows[i]["take"] for i in idx])]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="a run directory with safety/safety.pt")
    parser.add_argument("--policy", type=Path,
                        help="P (default: the run's dagger/policy.pt, else imitation/policy.pt)")  # fmt: skip
    parser.add_argument("--q", type=Path, help="a trained arm's q.pt (default: random weights)")
    parser.add_argument("--threshold", type=float, help="S's threshold (default: safety.pt's)")
    parser.add_argument("--hold", type=int, default=0, help="decisions P holds after S recovers")
    parser.add_argument("--oracle", action="store_true",
                        help="the scripted instructor drives the takeovers instead of P: it reads "
                             "the simulator's truth, so this bounds what any P could do from "
                             "the states S hands over; it is not an agent")  # fmt: skip
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--show", type=int, default=12, help="segments to print in full")
    args = parser.parse_args(argv)
    policy = args.policy or next(
        (p for p in (args.run_dir / "dagger" / "policy.pt", args.run_dir / "imitation" / "policy.pt")
         if p.exists()), None)  # fmt: skip
    if policy is None or not (args.run_dir / "safety" / "safety.pt").exists():
        parser.error(f"{args.run_dir}: no safety/safety.pt and P; give a run directory")
    rows = trace(args.run_dir, policy, args.runs, args.seconds, args.q, args.threshold,
                 args.hold, args.oracle)  # fmt: skip
    segs = segments(rows)
    began_on = sum(rows[i - 1]["on_road"] if i and rows[i - 1]["run"] == rows[i]["run"] else True
                   for i, _ in segs)  # fmt: skip
    print(f"{len(rows)} decisions, {sum(r['take'] for r in rows)} taken over, "
          f"{sum(r['accident'] for r in rows)} accidents, {sum(r['restart'] for r in rows)} restarts")  # fmt: skip
    print(f"{len(segs)} takeover segments: {began_on} began with the car on the road, "
          f"{sum(rows[j]['on_road'] for _, j in segs)} ended on it")  # fmt: skip
    for i, j in segs[: args.show]:
        cells = [f"{'T' if r['take'] else '.'}{'o' if r['on_road'] else 'X'}{r['key']}"
                 f"{r['score']:+.2f}{'!' if r['accident'] else ''}{'R' if r['restart'] else ''}"
                 for r in rows[max(0, i - 3) : min(j + 3, i + 27)]]  # fmt: skip
        print(f"[{i}-{j}]", " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
