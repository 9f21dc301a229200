"""Benchmark: resident memory of the RL replay memory, our layout against the naive one.

* ``frame ring`` (``steer_torchrl.rl.replay.FrameReplay``): each screen once, as the masked
  3x144x192 uint8 frame; observations rebuilt on sampling. Filled with ``--transitions``
  transitions of a synthetic stream (random frames paired as FramePair pairs them, episodes
  of ``--episode`` steps) written in collector-sized batches, then sampled.
* ``naive``: TorchRL's ``ReplayBuffer(LazyTensorStorage)`` of whole transitions as the env
  gives them, uint8 ``observation`` + ``("next", "observation")`` (6x144x192 each). At 5000
  transitions that is 1.7 GB (6.6 GB as float32, the observation's dtype before the uint8
  path), more than a shared machine should allocate by default: it is filled with
  ``--naive-transitions`` (default 500) and scaled linearly (storage is per transition), and
  its analytic size is printed beside it. ``--naive-transitions 5000`` measures it whole.

Resident memory is the process's RSS (psutil if installed, else ``/proc/self/status``
``VmRSS``) after the fill, minus before, with the fill's batches freed.

Usage:
    python tools/bench_replay_memory.py [--transitions 5000] [--naive-transitions 500] [--json out.json]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import os
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from steer_torchrl.rl.replay import FrameReplay

C, H, W, GAP = 3, 144, 192, 5
UINT8_TRANSITION = 2 * 2 * C * H * W  # obs + next obs, 6 channels each, uint8


def rss_bytes() -> int:
    """The process's resident set size."""
    if importlib.util.find_spec("psutil") is not None:
        import psutil

        return psutil.Process(os.getpid()).memory_info().rss
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no psutil and no /proc/self/status: cannot read RSS")


def synthetic_batches(n: int, batch: int, episode: int, seed: int = 0):
    """Collector-like batches [T]: frames t and t-5 (clipped to the episode), then t+1 and t-4."""
    g = torch.Generator().manual_seed(seed)
    history: list[torch.Tensor] = []
    frame = torch.randint(0, 256, (C, H, W), dtype=torch.uint8, generator=g)
    step = 0
    for start in range(0, n, batch):
        rows = []
        for _ in range(min(batch, n - start)):
            if not history:
                history = [frame]
            nxt = torch.randint(0, 256, (C, H, W), dtype=torch.uint8, generator=g)
            done = (step + 1) % episode == 0
            obs = torch.cat([history[-1], history[max(0, len(history) - 1 - GAP)]])
            after = history + [nxt]
            next_obs = torch.cat([nxt, after[max(0, len(after) - 1 - GAP)]])
            rows.append((obs, next_obs, done))
            history = [] if done else after[-(GAP + 1) :]  # t-5 is all a pair needs
            fresh = torch.randint(0, 256, (C, H, W), dtype=torch.uint8, generator=g)
            frame = fresh if done else nxt
            step += 1
        t = len(rows)
        obs, next_obs = torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows])
        yield TensorDict(
            {
                "frame": obs[:, :C],
                "observation": obs,
                "action": torch.eye(3, dtype=torch.long)[torch.randint(3, (t,), generator=g)],
                "next": {
                    "frame": next_obs[:, :C],
                    "observation": next_obs,
                    "reward": torch.rand(t, 1, generator=g) * 2 - 1,
                    "done": torch.tensor([[r[2]] for r in rows]),
                    "terminated": torch.tensor([[r[2]] for r in rows]),
                },
            },
            batch_size=[t],
        )


def fill(extend, n: int, batch: int, episode: int) -> tuple[int, float]:
    gc.collect()
    before = rss_bytes()
    t0 = time.perf_counter()
    for b in synthetic_batches(n, batch, episode):
        extend(b)
        del b
    seconds = time.perf_counter() - t0
    gc.collect()
    return rss_bytes() - before, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--transitions", type=int, default=5000)
    parser.add_argument("--naive-transitions", type=int, default=500)
    parser.add_argument("--batch", type=int, default=50, help="collector frames_per_batch")
    parser.add_argument("--episode", type=int, default=500, help="steps per synthetic episode")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    n = args.transitions
    # Slots for n transitions: one per step plus each episode's last screen.
    memory = FrameReplay(capacity=n + n // args.episode + 1)
    ring_rss, ring_s = fill(memory.extend, n, args.batch, args.episode)
    t0 = time.perf_counter()
    for _ in range(20):
        memory.sample(32)
    sample_ms = (time.perf_counter() - t0) / 20 * 1e3
    m = args.naive_transitions
    naive = ReplayBuffer(storage=LazyTensorStorage(m))
    naive_rss, _ = fill(lambda b: naive.extend(b.exclude("frame", ("next", "frame"))), m,
                        args.batch, args.episode)  # fmt: skip
    out = {
        "transitions": n,
        "sampleable": len(memory),
        "ring_rss_mb": round(ring_rss / 1e6, 1),
        "ring_allocated_mb": round(memory.nbytes / 1e6, 1),
        "ring_fill_s": round(ring_s, 2),
        "ring_sample32_ms": round(sample_ms, 2),
        "naive_measured_transitions": m,
        "naive_rss_mb_measured": round(naive_rss / 1e6, 1),
        "naive_rss_mb_scaled": round(naive_rss * n / m / 1e6, 1),
        "naive_analytic_mb": round(UINT8_TRANSITION * n / 1e6, 1),
    }
    print(json.dumps(out, indent=1))
    print(
        f"{n} transitions: frame ring {out['ring_rss_mb']} MB resident vs naive uint8 "
        f"{out['naive_rss_mb_scaled']} MB (measured at {m}, scaled; analytic "
        f"{out['naive_analytic_mb']} MB): {naive_rss * n / m / max(ring_rss, 1):.1f}x smaller"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
