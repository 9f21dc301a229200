"""Benchmark the RL learner: double-DQN updates per second against SB3's DQN train step.

Ours, one update as stage 5 runs it (``steer_torchrl.rl``): ``FrameReplay.sample(32)``
-> ``CachedTargetDQNLoss`` (TorchRL's ``DQNLoss(double_dqn=True)``) forward -> backward -> Adam step -> ``HardUpdate.step()``,
built by ``make_learner(RLConfig(), PaperCNN(head="q"))``, so speed-ups made there show up
here. SB3: ``DQN.train(gradient_steps=1, batch_size=32)`` with the same network (an SB3
features extractor reproducing ``PaperCNN``: parameter counts checked, weights copied,
outputs compared), the same batch, a replay memory of the same 5000 transitions of
6x144x192 uint8 observations (SB3 ``optimize_memory_usage``: it divides uint8 images by 255,
as our network does), the same torch thread count.

Two SB3 sides, in the same rounds: ``sb3`` is stock SB3 (NCHW convolutions), ``sb3_fair``
the same DQN with its network's convolutions NHWC (``sb3_baseline.make_dqn(fair=True)``: the
extractor's weights channels-last, its input converted in ``forward``), the memory layout
ours uses. It shares ``sb3``'s replay memory. The goal is against the fair one.

Not the same work (all of it in SB3's favour): SB3's DQN is vanilla DQN (target = max of
the target network on s'), ours is double DQN (one more forward on s', no grad); SB3 uses
Huber + grad-norm clipping, ours MSE; SB3 updates its target in ``_on_step`` (not timed),
ours ticks HardUpdate inside the update (timed).

Each round times a block of ``--steps`` updates of each side, in random order, and the
ratio is the median of the per-round ratios (a neighbour's load burst hits both halves of a
pair). Also printed: counted FLOPs of each side's update, the machine's fp32 matmul rate at
the same thread count, and so the FLOP-bound time.

Examples:
    python tools/bench_learner.py                        # ~2-3 minutes on 2 cores
    python tools/bench_learner.py --threads 1 --repeats 3 --steps 3   # a rough look
    python tools/bench_learner.py --fill env --json learner.json      # real county frames
    python tools/bench_learner.py --conv-dtype bfloat16               # ours in mixed precision
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import time
from collections.abc import Callable

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import sb3_baseline  # noqa: E402
import torch  # noqa: E402
from bench_train import analytic_forward_macs, cpu_seconds, matmul_gflops, neighbour_share  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402
from torch.utils.flop_counter import flop_registry  # noqa: E402

from steer_torchrl.models import CNNConfig, PaperCNN  # noqa: E402
from steer_torchrl.models.cnn import CONV_DTYPES  # noqa: E402
from steer_torchrl.models.precision import resolve_conv_dtype  # noqa: E402
from steer_torchrl.rl import RLConfig, make_learner, make_rl_env  # noqa: E402
from steer_torchrl.rl.replay import FrameReplay  # noqa: E402
from steer_torchrl.threads import torch_threads  # noqa: E402

OBS = sb3_baseline.OBS_SHAPE


# --- filling both replay memories with the same transitions -------------------------------------


def _add_sb3(model, obs_u8: np.ndarray, next_u8: np.ndarray, actions, rewards, dones) -> None:
    buf = model.replay_buffer
    for t in range(len(obs_u8)):
        buf.add(
            obs_u8[t : t + 1],
            next_u8[t : t + 1],
            np.array([[actions[t]]]),
            np.array([rewards[t]], np.float32),
            np.array([dones[t]]),
            [{}],
        )


def fill_synthetic(memory: FrameReplay, model, n: int, seed: int, chunk: int = 50) -> None:
    """One stream of ``n`` random uint8 screens (one episode), paired as FramePair pairs."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n + 1, 3, *OBS[1:]), dtype=torch.uint8, generator=g)
    earlier = (torch.arange(n + 1) - memory.gap).clamp_min(0)  # t - gap, within the episode
    actions = torch.randint(0, 3, (n,), generator=g)
    rewards = torch.rand(n, generator=g) * 2 - 1  # R(s) is a tanh: [-1, 1]
    for t0 in range(0, n, chunk):
        t1 = min(n, t0 + chunk)
        idx = torch.arange(t0, t1 + 1)
        pairs = torch.cat([frames[idx], frames[earlier[idx]]], 1)  # [T + 1, 6, h, w] uint8
        obs = pairs  # uint8, as the env's observation is (the network divides by 255)
        T = t1 - t0
        false = torch.zeros(T, 1, dtype=torch.bool)
        batch = TensorDict(
            {
                "frame": frames[idx][:-1],
                "observation": obs[:-1],
                "action": torch.nn.functional.one_hot(actions[t0:t1], 3),
                "next": {
                    "frame": frames[idx][1:],
                    "observation": obs[1:],
                    "reward": rewards[t0:t1, None],
                    "done": false,
                    "terminated": false,
                },
            },
            batch_size=[T],
        )
        memory.extend(batch)
        p = pairs.numpy()
        _add_sb3(model, p[:-1], p[1:], actions[t0:t1].numpy(), rewards[t0:t1].numpy(), [0] * T)


def fill_env(memory: FrameReplay, model, n: int, seed: int, chunk: int = 50) -> None:
    """``n`` real transitions of ``make_rl_env`` (county, random keys, R = a random PaperCNN)."""
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy

    cfg = RLConfig(arm="random", seed=seed)
    torch.manual_seed(seed)
    env = make_rl_env(cfg, PaperCNN(head="reward"))
    env.set_seed(seed)
    collector = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=chunk,
                          total_frames=n)  # fmt: skip
    t0 = time.perf_counter()
    for batch in collector:
        memory.extend(batch)
        _add_sb3(
            model,
            batch["observation"].numpy(),
            batch["next", "observation"].numpy(),
            batch["action"].argmax(-1).numpy(),
            batch["next", "reward"].reshape(-1).numpy(),
            batch["next", "done"].reshape(-1).numpy(),
        )
    collector.shutdown()
    print(f"  filled from make_rl_env: {n} frames in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)  # fmt: skip


# --- the two updates ----------------------------------------------------------------------------


def build(args: argparse.Namespace):
    """Our learner and replay, SB3's DQN, both with the same weights and transitions."""
    cfg = RLConfig(arm="random", batch_size=args.batch, seed=args.seed)
    torch.manual_seed(args.seed)
    # Q as stage 5 builds it for the random arm: R's (default) config, the q head, Q's dropout,
    # NHWC convolutions (RLConfig.channels_last); SB3 gets the same weights in its NCHW default.
    q = PaperCNN(CNNConfig(head="q", dropout=cfg.q_dropout, channels_last=cfg.channels_last))
    q_actor, loss_fn, target, optim = make_learner(cfg, q)
    memory = FrameReplay(
        cfg.memory_frames,
        gap=cfg.env.frame_gap,
        reuse_sample_buffer=True,
        channels_last=cfg.channels_last,
    )  # as stage 5 builds it
    model = sb3_baseline.make_dqn(
        sb3_baseline.BoxEnv(),
        buffer_size=cfg.memory_frames,
        batch_size=args.batch,
        gamma=cfg.gamma,
        learning_rate=cfg.lr,
        seed=args.seed,
    )
    fair = sb3_baseline.make_dqn(
        sb3_baseline.BoxEnv(),
        fair=True,
        buffer_size=cfg.memory_frames,
        batch_size=args.batch,
        gamma=cfg.gamma,
        learning_rate=cfg.lr,
        seed=args.seed,
    )
    same = sb3_baseline.check_same_network(model, q)  # also copies q's weights into SB3's
    same_fair = sb3_baseline.check_same_network(fair, q)
    q.set_conv_dtype(args.conv_dtype)  # after the check: bf16 moves the outputs by ~1e-3
    t0 = time.perf_counter()
    # One thread, as stage 5 runs: on a busy 2-core machine a 2-thread uint8 torch.stack of
    # 50 screens took 0.66 s instead of 4 ms.
    with torch_threads(1):
        (fill_env if args.fill == "env" else fill_synthetic)(memory, model, args.memory, args.seed)
    fill_s = time.perf_counter() - t0
    fair.replay_buffer = model.replay_buffer  # the same transitions, held once

    def ours() -> float:
        sample = memory.sample(cfg.batch_size)  # (s, a, r, s') ~ B, uniformly
        loss = loss_fn(sample)["loss"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        target.step()
        return loss.item()

    def sb3() -> None:
        model.train(gradient_steps=1, batch_size=args.batch)

    def sb3_fair() -> None:
        fair.train(gradient_steps=1, batch_size=args.batch)

    samplers = {
        "ours": lambda: memory.sample(cfg.batch_size),
        "sb3": lambda: model.replay_buffer.sample(args.batch),
        "sb3_fair": lambda: model.replay_buffer.sample(args.batch),
    }
    info = {
        **same,
        "max_abs_output_diff_fair": same_fair["max_abs_output_diff"],
        "fill": args.fill,
        "fill_s": fill_s,
        "ours_replay_bytes": memory.nbytes,
        "sb3_replay_bytes": int(model.replay_buffer.observations.nbytes),
        "ours_len": len(memory),
        "sb3_len": model.replay_buffer.size(),
    }
    return {"ours": ours, "sb3": sb3, "sb3_fair": sb3_fair}, samplers, info, loss_fn


class CountFlops(TorchDispatchMode):
    """``FlopCounterMode``'s formulas (conv, matmul, their backward) without its module
    tracker, which cannot hash TorchRL's parameter TensorDicts."""

    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


def counted_flops(fn: Callable[[], object]) -> int:
    with CountFlops() as counter:
        fn()
    return counter.total


def block_s(fn: Callable[[], object], steps: int) -> float:
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return time.perf_counter() - t


def measure(steps_fns, samplers, threads: int, args: argparse.Namespace, rng) -> dict:
    """Paired rounds at ``threads``: per-update seconds of each side, ratios, sample times."""
    torch.set_num_threads(threads)
    for fn in steps_fns.values():  # warm-up: oneDNN primitives, Adam state, allocator
        block_s(fn, args.warmup)
    sides = list(steps_fns)
    per: dict[str, list[float]] = {k: [] for k in sides}
    sample: dict[str, list[float]] = {k: [] for k in sides}
    ratio: dict[str, list[float]] = {k: [] for k in sides if k != "ours"}
    for r in range(args.repeats):
        print(f"  threads={threads} round {r + 1}/{args.repeats}", file=sys.stderr, flush=True)
        order = sides[:]
        rng.shuffle(order)
        t = {k: block_s(steps_fns[k], args.steps) / args.steps for k in order}
        for k in order:
            sample[k].append(block_s(samplers[k], 3) / 3)
            per[k].append(t[k])
        for k in ratio:
            ratio[k].append(t[k] / t["ours"])  # ours' updates/s over theirs
    out = {f"{k}_s": per[k] for k in sides}
    out |= {f"{k}_updates_per_s": 1 / statistics.median(per[k]) for k in sides}
    out |= {f"{k}_sample_ms": 1e3 * statistics.median(sample[k]) for k in sides}
    out["ratio"], out["speedup"] = ratio["sb3"], statistics.median(ratio["sb3"])
    out["ratio_fair"], out["speedup_fair"] = ratio["sb3_fair"], statistics.median(ratio["sb3_fair"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Goal: ours >= 2x the fair SB3's updates per second, >= 50% of its FLOP bound.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--repeats", type=int, default=5, help="paired rounds per thread count")
    parser.add_argument("--steps", type=int, default=5, help="updates per timed block")
    parser.add_argument("--warmup", type=int, default=3, help="untimed updates per side")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    parser.add_argument("--batch", type=int, default=32, help="minibatch")
    parser.add_argument("--memory", type=int, default=5000, help="transitions in both memories")
    parser.add_argument(
        "--fill",
        choices=("synthetic", "env"),
        default="synthetic",
        help="random uint8 screens, or real frames from make_rl_env (slower to fill)",
    )
    parser.add_argument(
        "--conv-dtype",
        choices=sorted(CONV_DTYPES),
        default="float32",
        help="ours' Q convolutions (rl.conv_dtype; SB3 stays float32, it has no such option)",
    )
    parser.add_argument("--matmul-size", type=int, default=1024, help="n of the n x n matmul")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write every figure to this JSON file")
    args = parser.parse_args(argv)

    t_start = time.perf_counter()
    default_threads = torch.get_num_threads()
    load0 = os.getloadavg()
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch default threads {default_threads}, ours' convolutions "
        f"in {args.conv_dtype} (rl.conv_dtype=auto resolves to {resolve_conv_dtype('auto')} "
        f"here), load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )
    fns, samplers, info, loss_fn = build(args)
    print(
        f"network: ours {info['params_ours']} parameters, SB3 {info['params_sb3']}; "
        f"same weights, max |output diff| {info['max_abs_output_diff']:.1e}"
    )
    print(
        f"replay ({args.fill}, filled in {info['fill_s']:.0f} s): ours {info['ours_len']} "
        f"sampleable, {info['ours_replay_bytes'] / 1e6:.0f} MB; SB3 {info['sb3_len']}, "
        f"{info['sb3_replay_bytes'] / 1e6:.0f} MB"
    )

    # FLOPs actually executed by one update of each side (conv + matmul, forward + backward).
    torch.set_num_threads(1)
    flops = {k: counted_flops(fn) for k, fn in fns.items()}
    fwd = 2 * sum(analytic_forward_macs(CNNConfig(), args.batch).values())
    print(
        f"FLOPs per update, batch {args.batch}: one forward {fwd / 1e9:.2f} G (analytic); "
        f"ours {flops['ours'] / 1e9:.2f} G counted (double DQN: grad forward on s, online + "
        f"target forward on s', backward; ~5x forward {5 * fwd / 1e9:.2f} G), "
        f"SB3 {flops['sb3'] / 1e9:.2f} G (vanilla DQN: target forward on s' only; ~4x)"
    )

    rng = random.Random(args.seed)
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    results, rates = {}, {}
    for th in args.threads:
        torch.set_num_threads(th)
        rates[th] = [matmul_gflops(args.matmul_size, repeats=10)]
        results[th] = measure(fns, samplers, th, args, rng)
        rates[th].append(matmul_gflops(args.matmul_size, repeats=10))
    others = neighbour_share(cpu0, time.perf_counter() - t0)
    torch.set_num_threads(default_threads)

    print()
    header = (
        f"{'threads':>7} {'ours upd/s':>10} {'SB3 upd/s':>9} {'fair upd/s':>10} {'ours/SB3':>8} "
        f"{'ours/fair':>9} {'ours ms':>8} {'GFLOP/s':>7} {'bound ms':>8} {'ours %bnd':>9} "
        f"{'sample ms ours/SB3':>18}"
    )
    print(header)
    print("-" * len(header))
    for th, r in results.items():
        rate = max(rates[th]) * 1e9  # the highest measured: what the hardware can do
        bound = {k: flops[k] / rate for k in flops}
        ms = {k: 1e3 / r[f"{k}_updates_per_s"] for k in flops}
        r.update(
            matmul_gflops=rates[th],
            flop_bound_ms={k: 1e3 * v for k, v in bound.items()},
            bound_pct={k: 1e5 * bound[k] / ms[k] for k in flops},
        )
        print(
            f"{th:>7} {r['ours_updates_per_s']:10.2f} {r['sb3_updates_per_s']:9.2f} "
            f"{r['sb3_fair_updates_per_s']:10.2f} {r['speedup']:7.2f}x "
            f"{r['speedup_fair']:8.2f}x {ms['ours']:8.1f} {max(rates[th]):7.1f} "
            f"{1e3 * bound['ours']:8.1f} {r['bound_pct']['ours']:8.1f}% "
            f"{r['ours_sample_ms']:9.1f} / {r['sb3_sample_ms']:.1f}"
        )
        for name, key in (("stock SB3", "ratio"), ("fair SB3", "ratio_fair")):
            spread = ", ".join(f"{x:.2f}" for x in sorted(r[key]))
            print(f"{'':>7} ours / {name} per round (sorted): {spread}")
        r["speedup_per_flop"] = r["speedup"] * flops["ours"] / flops["sb3"]
        print(
            f"{'':>7} per FLOP executed (ours does {flops['ours'] / flops['sb3']:.2f}x SB3's "
            f"FLOPs): {r['speedup_per_flop']:.2f}x stock SB3"
        )
    hit_rate = loss_fn.target_hits / max(1, loss_fn.target_lookups)
    print(
        f"{'':>7} ours' target-value cache (CachedTargetDQNLoss) served {hit_rate:.0%} of its "
        f"{loss_fn.target_lookups} lookups: this bench's memory is fixed and its few updates "
        "sample most transitions once; stage 5 samples each ~8 times in its life"
    )
    load1 = os.getloadavg()
    best = max(results.values(), key=lambda r: r["ours_updates_per_s"])
    fair_best = max(r["sb3_fair_updates_per_s"] for r in results.values())
    vs_fair = best["ours_updates_per_s"] / fair_best
    goal = vs_fair >= 2.0 and best["bound_pct"]["ours"] >= 50.0
    print(
        f"\nours/SB3 = median over {args.repeats} rounds of (SB3 s/update / ours s/update), "
        f"{args.steps} updates per side per round, random order; 'fair' = SB3 with NHWC "
        "convolutions. bound ms = ours' counted FLOPs / best matmul rate (SB3's own bound is "
        "lower: it does one forward less).\n"
        f"Goal: ours at its best thread count >= 2x the fair SB3 at its best "
        f"({vs_fair:.2f}x) and >= 50% of its FLOP bound ({best['bound_pct']['ours']:.0f}%): "
        f"{'met' if goal else 'NOT met'}."
    )
    if others is not None:
        noisy = " (noisy: rerun when the machine is quieter)" if others > 0.1 else ""
        print(f"other processes used {others:.0%} of the CPUs while timing{noisy}")
    print(
        f"load average after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; "
        f"total {time.perf_counter() - t_start:.0f} s"
    )
    if args.json:
        out = {
            "args": vars(args),
            "torch": torch.__version__,
            "cores": os.cpu_count(),
            "loadavg_before": load0,
            "loadavg_after": load1,
            "neighbour_cpu_share": others,
            "network": info,
            "flops_per_update": flops,
            "forward_flops_analytic": fwd,
            "results": {str(k): v for k, v in results.items()},
            "ours_best_vs_fair_sb3_best": vs_fair,
            "goal_met": goal,
            "target_cache_hit_rate": hit_rate,
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
