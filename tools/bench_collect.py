"""Benchmark: frames per second of the RL stage's collection, 1 worker against 2.

What is collected is what stage 5 collects: ``make_rl_env`` (the game, the network input,
LearnedReward R; with ``--safety`` also the SafetyArbiter's S and P) driven by Q's greedy
actor at batch 1, every worker on 1 torch thread. Variants, all built once and kept alive:

* ``in-process``: TorchRL's ``Collector`` in this process (the baseline; 1 thread here too).
* ``multiprocess xN``: ``MultiSyncCollector``, N spawned workers in lock step.
* ``async xN``: ``MultiAsyncCollector``, N workers, first ready first.
* ``ray-async xN`` (``--ray``): ``RayCollector`` actors on a local Ray instance.

Each timing collects ``--frames`` frames after one untimed batch; the variants are timed in
turn (``--repeats`` rounds, the order rotated each round) and the medians reported with the
2-worker / 1-worker ratios (issue goal: >= 1.7), with what each frame cost in CPU: ms of CPU
per frame, summed over this process and its descendants (workers, Ray's daemons). On a shared
machine the fps ratio is capped by the free cores; equal CPU per frame at 1 and 2 workers says
the work itself splits. Async workers run one batch ahead, so each timing is followed by
``--settle`` seconds for their look-ahead to finish. Startup (spawning workers, ~25 s on a busy
2-core machine) is reported apart and not in the figures.

Usage:
    python tools/bench_collect.py --frames 400 --repeats 5 [--safety] [--ray] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from functools import partial

import torch

from steer_torchrl.models import PaperCNN, make_qvalue_module
from steer_torchrl.rl import RLConfig, make_rl_env
from steer_torchrl.rl.collectors import CollectorConfig, make_collector


def variants(workers: int, ray: bool) -> dict[str, CollectorConfig]:
    out = {"in-process": CollectorConfig()}
    for backend in ("multiprocess", "async"):
        out[f"{backend} x1"] = CollectorConfig(backend=backend, num_collectors=1)
        out[f"{backend} x{workers}"] = CollectorConfig(backend=backend, num_collectors=workers)
    if ray:
        for n in (1, workers):  # one local instance for both; actors reserve 1 CPU each
            out[f"ray-async x{n}"] = CollectorConfig(
                backend="ray",
                num_collectors=n,
                ray_address="local",
                ray_num_cpus=1 + workers,
                ray_init={"log_to_driver": False},
            )
    return out


_TICK = os.sysconf("SC_CLK_TCK")


def _proc_tree() -> dict[int, tuple[int, float]]:
    """pid -> (parent pid, CPU seconds so far) of every process we can read."""
    out = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / _TICK)
    return out


def cpu_seconds() -> float:
    """CPU seconds used so far by this process and all its descendants (workers, Ray)."""
    tree, total, todo = _proc_tree(), 0.0, [os.getpid()]
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in tree.items():
        children.setdefault(ppid, []).append(pid)
    while todo:
        pid = todo.pop()
        total += tree.get(pid, (0, 0.0))[1]
        todo.extend(children.get(pid, ()))
    return total


def time_frames(batches, frames: int) -> tuple[float, float]:
    """Frames per second and CPU ms per frame over ``frames`` frames, after an untimed batch."""
    next(batches)
    n, t0, c0 = 0, time.perf_counter(), cpu_seconds()
    while n < frames:
        n += next(batches).numel()
    return n / (time.perf_counter() - t0), 1000 * (cpu_seconds() - c0) / n


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=400, help="frames per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per variant (median)")
    parser.add_argument("--frames-per-batch", type=int, default=50, help="RLConfig's default")
    parser.add_argument("--workers", type=int, default=2, help="the N of the xN variants")
    parser.add_argument("--settle", type=float, default=1.5, help="seconds after each timing")
    parser.add_argument("--safety", action="store_true", help="add S and P (il_safety's env)")
    parser.add_argument("--ray", action="store_true", help="add Ray actors (local instance)")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()

    torch.set_num_threads(1)  # the in-process baseline and the learner: 1 thread, as stage 5
    torch.manual_seed(0)
    cfg = RLConfig(frames_per_batch=args.frames_per_batch)
    r = PaperCNN(head="reward")
    if args.safety:  # threshold -2: S runs on every frame, P never takes over (random nets)
        env_fn = partial(
            make_rl_env, cfg, r, PaperCNN(head="safety"), PaperCNN(head="policy"), -2.0
        )
    else:
        env_fn = partial(make_rl_env, cfg, r)
    policy = make_qvalue_module(PaperCNN(head="q"))

    load = {"start": os.getloadavg()}
    collectors, iters, startup = {}, {}, {}
    for name, ccfg in variants(args.workers, args.ray).items():
        t0 = time.perf_counter()
        collectors[name] = make_collector(ccfg, env_fn, policy, args.frames_per_batch, -1, seed=0)
        iters[name] = iter(collectors[name])
        startup[name] = time.perf_counter() - t0
        print(f"built {name:<16} in {startup[name]:5.1f} s", flush=True)
    fps: dict[str, list[float]] = {name: [] for name in collectors}
    cpu_ms: dict[str, list[float]] = {name: [] for name in collectors}
    names = list(collectors)
    c0, t0 = cpu_seconds(), time.perf_counter()
    time.sleep(3.0)
    idle = (cpu_seconds() - c0) / (time.perf_counter() - t0)
    print(f"idle CPU of all collectors' processes: {100 * idle:.0f}% of a core", flush=True)
    try:
        for rep in range(args.repeats):
            for name in names[rep % len(names) :] + names[: rep % len(names)]:
                f, c = time_frames(iters[name], args.frames)
                fps[name].append(f)
                cpu_ms[name].append(c)
                time.sleep(args.settle)
            print(f"round {rep + 1}/{args.repeats}: load {os.getloadavg()[0]:.2f}", flush=True)
    finally:
        load["end"] = os.getloadavg()
        for collector in collectors.values():
            collector.shutdown()

    med = {k: statistics.median(v) for k, v in fps.items()}
    base = med["in-process"]
    cpu = {k: statistics.median(v) for k, v in cpu_ms.items()}
    print(
        f"\n{'variant':<18} {'median fps':>10} {'min':>7} {'max':>7} {'vs in-process':>14}"
        f" {'CPU ms/frame':>13}"
    )
    for name, v in fps.items():
        print(
            f"{name:<18} {med[name]:>10.1f} {min(v):>7.1f} {max(v):>7.1f}"
            f" {med[name] / base:>14.2f} {cpu[name]:>13.1f}"
        )
    ratios = {}
    for prefix in ("multiprocess", "async", "ray-async"):
        one, many = f"{prefix} x1", f"{prefix} x{args.workers}"
        if one in med and many in med:
            ratios[prefix] = med[many] / med[one]
            goal = "met" if ratios[prefix] >= 1.7 else "not met"
            print(f"{prefix}: x{args.workers} / x1 = {ratios[prefix]:.2f} (goal >= 1.7: {goal})")
    best = max(ratios, key=lambda k: med[f"{k} x{args.workers}"])
    print(
        f"fastest {args.workers}-worker backend: {best} ({med[f'{best} x{args.workers}']:.1f} fps)"
    )
    print(f"load average (1, 5, 15 min): start {load['start']}, end {load['end']}")
    if args.json:
        out = dict(vars(args), fps=fps, median=med, cpu_ms_per_frame=cpu_ms, ratios=ratios)
        out.update(startup_s=startup, idle_cpu=idle, load=load)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
