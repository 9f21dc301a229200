"""Benchmark: stage 5's frames per second with its collector actors on a second Ray node,
against the local ``async`` backend.

A two-node ``ray.cluster_utils.Cluster`` on this machine, each node its own GCS / raylet
processes: a head (1 CPU, where the learner's driver joins) and a collector node
(``--node-cpus`` CPUs, resource ``collector_node``), in a private temp dir under /tmp. Each
variant is ``steer-torchrl rl`` as a user runs it (IL + Safety, random P, R, S of seed 3):

* ``ray-node xN``: ``--collector ray --num-collectors N --ray-address <head>
  --ray-worker-resources '{"collector_node": 1}'``: N actors on the second node.
* ``async xN``: ``--collector async --num-collectors N``: N local worker processes.
* ``ray-node x1, no updates``: ``ray-node x1`` with ``--learning-starts`` past the run's
  frames: the per-actor collection rate (with the learner's per-batch weight push).

A run's fps is its frames after the first epoch over their seconds (metrics.csv's
``seconds_per_frame``): startup (actors, workers, Ray) and the first epoch (which fills the
replay memory and starts the actors' envs) are left out. Variants are timed in turn,
``--repeats`` rounds in a rotated order; medians are reported. The learner's update rate
comes from ``tools/bench_learner.py --threads 1`` (ours, batch 32); the projection to more
actors is ``min(N * per-actor fps, updates/s / utd)``: the actors add up until the learner,
which must make ``utd`` updates a frame, is the cap.

Usage:
    python tools/bench_ray_nodes.py --frames 300 --repeats 3 [--json out.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    path = [str(ROOT), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    return {**env, "SDL_VIDEODRIVER": "offscreen", "PYTHONPATH": os.pathsep.join(path)}


def _fps(out: Path, epoch_frames: int) -> float:
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))[1:]  # the first epoch: memory filling, envs starting
    seconds = sum(float(r["seconds_per_frame"]) * epoch_frames for r in rows)
    return len(rows) * epoch_frames / seconds


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=300, help="frames a run")
    parser.add_argument("--epoch-frames", type=int, default=50, help="frames an epoch")
    parser.add_argument("--utd", type=float, default=0.25, help="updates a frame (RLConfig.utd)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds, order rotated")
    parser.add_argument("--node-cpus", type=int, default=2, help="the collector node's CPUs")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="actor counts")
    parser.add_argument("--project", type=int, nargs="+", default=[8, 16], help="actor counts")
    parser.add_argument("--json", metavar="PATH", help="write every figure to this JSON file")
    args = parser.parse_args()

    from ray.cluster_utils import Cluster

    from steer_torchrl.artifacts import random_networks

    t_start = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="brn", dir="/tmp"))
    nets = random_networks(work, threshold=0.05)
    base = [sys.executable, "-m", "steer_torchrl", "rl", "--arm", "il_safety",
            "--policy", nets["policy"], "--reward", nets["reward"], "--safety", nets["safety"],
            "--no-progress", "--frames", str(args.frames), "--epoch-frames",
            str(args.epoch_frames), "--frames-per-batch", str(args.epoch_frames),
            "--checkpoint-frames", str(args.frames), "--utd", str(args.utd),
            "--learning-starts", str(args.epoch_frames), "--memory-frames", str(args.frames),
            "--policy-eval-frames", str(args.epoch_frames)]  # fmt: skip
    os.environ.update(_env())  # the nodes' env is this process's: the actors import from ROOT
    cluster = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "resources": {"head_node": 1}, "include_dashboard": False,
        "temp_dir": str(work / "ray")})  # fmt: skip
    try:
        cluster.add_node(num_cpus=args.node_cpus, resources={"collector_node": args.node_cpus})
        cluster.wait_for_nodes()
        on_node = ["--collector", "ray", "--ray-address", cluster.address,
                   "--ray-worker-resources", '{"collector_node": 1}']  # fmt: skip
        variants: dict[str, list[str]] = {}
        for n in args.workers:
            variants[f"ray-node x{n}"] = [*on_node, "--num-collectors", str(n)]
            variants[f"async x{n}"] = ["--collector", "async", "--num-collectors", str(n)]
        no_updates = ["--learning-starts", str(10 * args.frames)]
        variants["ray-node x1, no updates"] = [*on_node, "--num-collectors", "1", *no_updates]
        names = list(variants)
        fps: dict[str, list[float]] = {k: [] for k in names}
        for r in range(args.repeats):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                out = work / f"run{r}_{name.replace(' ', '_').replace(',', '')}"
                t = time.perf_counter()
                done = subprocess.run([*base, "--out", str(out), *variants[name]], env=_env(),
                                      capture_output=True, text=True, timeout=900)  # fmt: skip
                if done.returncode:
                    raise SystemExit(f"{name}: exit {done.returncode}: {done.stderr[-2000:]}")
                fps[name].append(_fps(out, args.epoch_frames))
                wall = time.perf_counter() - t
                print(f"round {r} {name:24} {fps[name][-1]:7.1f} fps ({wall:.0f} s wall)",
                      flush=True)  # fmt: skip
    finally:
        cluster.shutdown()
    learner = work / "learner.json"
    subprocess.run([sys.executable, str(ROOT / "tools" / "bench_learner.py"), "--threads", "1",
                    "--repeats", str(args.repeats), "--json", str(learner)], env=_env(),
                   check=True, capture_output=True, timeout=900)  # fmt: skip
    ups = json.loads(learner.read_text())["results"]["1"]["ours_updates_per_s"]
    med = {k: statistics.median(v) for k, v in fps.items()}
    per_actor = med["ray-node x1, no updates"]
    cap = ups / args.utd
    print(f"\n{'variant':24} {'median fps':>10}   runs")
    for name in names:
        print(f"{name:24} {med[name]:10.1f}   {' '.join(f'{x:.1f}' for x in fps[name])}")
    print(
        f"learner: {ups:.1f} updates/s (1 thread, batch 32) -> cap {cap:.1f} fps at utd {args.utd}"
    )
    projection = {n: min(n * per_actor, cap) for n in args.project}
    for n, v in projection.items():
        print(f"projection x{n}: min({n} x {per_actor:.1f}, {cap:.1f}) = {v:.1f} fps")
    print(f"load average {os.getloadavg()}; total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"args": vars(args), "fps": fps, "median": med, "learner_updates_per_s": ups,
             "cap_fps": cap, "projection": projection, "cores": os.cpu_count()}, indent=2))  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
