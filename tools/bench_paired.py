"""Benchmark two checkouts against each other: the same bench, alternated, in one run.

A change's speed is the ratio of two figures measured on the same machine at the same time.
This runs ``tools/bench_decision.py`` or ``tools/bench_learner.py`` of a *before* tree (a git
worktree of the commit before the change: ``git worktree add /tmp/before <commit>``) and of
this tree in turn, ``--rounds`` times each, in alternating order (before, after, after,
before, ...), each in its own process with its tree first on ``PYTHONPATH``. It prints, for
each figure, the median of each side over the rounds and after / before.

Usage:
    python tools/bench_paired.py decision --before /tmp/before --rounds 3 -- --repeats 5
    python tools/bench_paired.py learner --before /tmp/before --rounds 3 -- --threads 1 2

Arguments after ``--`` go to the bench itself (both sides get the same).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
BENCHES = {"decision": "tools/bench_decision.py", "learner": "tools/bench_learner.py"}


def figures(bench: str, out: dict) -> dict[str, float]:
    """The figures of one run worth pairing: times in ms, rates in updates per second."""
    if bench == "decision":
        flat = {f"{k} (ms)": v for k, v in out["ms"].items()}
        flat |= {f"R per frame, batched 50, {k} (ms)": v for k, v in out["r_batched_ms"].items()}
        return flat
    flat = {}
    for th, r in out["results"].items():
        flat[f"{th} thread(s): ours updates/s"] = r["ours_updates_per_s"]
        flat[f"{th} thread(s): SB3 updates/s"] = r["sb3_updates_per_s"]
        flat[f"{th} thread(s): ours / SB3"] = r["speedup"]
        if "speedup_fair" in r:  # the fair SB3 (NHWC) is newer than some trees
            flat[f"{th} thread(s): ours / fair SB3"] = r["speedup_fair"]
        flat[f"{th} thread(s): ours sample (ms)"] = r["ours_sample_ms"]
        flat[f"{th} thread(s): ours % of FLOP bound"] = r["bound_pct"]["ours"]
    return flat


def run_once(tree: Path, bench: str, extra: list[str]) -> dict[str, float]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-W", "ignore", str(tree / BENCHES[bench]), *extra, "--json", path]
    done = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    try:
        return figures(bench, json.loads(Path(path).read_text()))
    finally:
        os.unlink(path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Arguments after -- go to the bench (both sides).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("bench", choices=sorted(BENCHES))
    parser.add_argument("--before", required=True, type=Path, help="the checkout before")
    parser.add_argument("--after", type=Path, default=HERE, help="the checkout after")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each side")
    parser.add_argument("--json", metavar="PATH", help="write every run's figures here")
    args = parser.parse_args(argv)
    for tree in (args.before, args.after):
        if not (tree / BENCHES[args.bench]).is_file():
            parser.error(f"{tree} has no {BENCHES[args.bench]}: give a checkout of this repo")
    runs: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    for r in range(args.rounds):
        order = ("before", "after") if r % 2 == 0 else ("after", "before")
        for side in order:
            print(f"round {r + 1}/{args.rounds}: {side}", file=sys.stderr, flush=True)
            runs[side].append(run_once(getattr(args, side), args.bench, extra))
    keys = [k for k in runs["after"][0] if all(k in x for x in runs["before"] + runs["after"])]
    print(f"{args.bench}: median of {args.rounds} runs a side, alternated; load "
          f"{os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"{'figure':55s} {'before':>9s} {'after':>9s} {'after/before':>12s}")
    table = {}
    for k in keys:
        b = statistics.median(x[k] for x in runs["before"])
        a = statistics.median(x[k] for x in runs["after"])
        table[k] = {"before": b, "after": a, "ratio": a / b if b else float("nan")}
        print(f"{k:55s} {b:9.3f} {a:9.3f} {a / b if b else float('nan'):11.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"median": table, "runs": runs}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
