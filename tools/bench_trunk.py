"""Where the frozen trunk of stage 5's fast path (rl.frozen_layers) runs fastest, per decision.

Times one decision's network work at batch 1 (uint8 6x144x192, NHWC weights as stage 5 uses
them, float32 unless --conv-dtype), for the safety arm's networks (Q initialised from P, S,
P) with the trunk at ``--blocks`` conv blocks, in three ways, interleaved in every round:

* ``paper`` (rl.frozen_layers=0): today's fused S + Q pass (conv1 shared), P's whole network
  on a takeover;
* ``transform``: the trunk as an env transform writing ``features`` (``models.FrozenTrunk``,
  as TorchRL's R3MTransform / VIPTransform), then S on its own, Q's rest on the features, and
  on a takeover P's rest on the features;
* ``fused``: what stage 5 keeps: the trunk tapped off the fused S + Q pass
  (``FusedCNNs(tap=k)``), P's rest on the features on a takeover.

Each at takeover fraction 0 and 1 (P's key needed on no decision or on every one). Median of
``--repeats`` rounds of ``--decisions`` decisions; ratios within each round.

Examples:
    python tools/bench_trunk.py
    python tools/bench_trunk.py --blocks 2 --repeats 7
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import torch

from steer_torchrl.models import FrozenTrunk, FusedCNNs, PaperCNN, init_q_from_policy


def networks(blocks: int, conv_dtype: str):
    torch.manual_seed(0)
    p = PaperCNN(head="policy", dropout=0.0)
    s = PaperCNN(head="safety")
    q = PaperCNN(head="q", dropout=0.0)
    init_q_from_policy(q, p)
    for net in (p, s, q):
        net.eval().to_channels_last().set_conv_dtype(conv_dtype).requires_grad_(False)
    return p, s, q


def variants(p, s, q, k):
    paper_pass, fused_pass, trunk = FusedCNNs([q, s]), FusedCNNs([q, s], tap=k), FrozenTrunk(q, k)

    def paper(obs, takeover):
        values, score = paper_pass(obs)
        return p(obs) if takeover else values

    def transform(obs, takeover):
        features = trunk._apply_transform(obs)  # in the env
        _score, values = s(obs), q.from_features(features, k)  # in the agent
        return p.from_features(features, k) if takeover else values

    def fused(obs, takeover):
        values, score, features = fused_pass(obs)
        return p.from_features(features, k) if takeover else values

    return {"paper": paper, "transform": transform, "fused": fused}


def time_one(fn, obs, takeover: bool, n: int) -> float:
    with torch.no_grad():
        for _ in range(5):
            fn(obs, takeover)
        t0 = time.perf_counter()
        for _ in range(n):
            fn(obs, takeover)
    return (time.perf_counter() - t0) / n * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--blocks", type=int, default=4, help="the trunk's conv blocks (k)")
    parser.add_argument("--repeats", type=int, default=5, help="rounds (median)")
    parser.add_argument("--decisions", type=int, default=200, help="decisions a round")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (acting: 1)")
    parser.add_argument("--conv-dtype", default="float32", choices=("float32", "bfloat16"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    p, s, q = networks(args.blocks, args.conv_dtype)
    fns = variants(p, s, q, args.blocks)
    obs = torch.randint(0, 256, (1, 6, 144, 192), dtype=torch.uint8)
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, {args.threads} thread(s), trunk k={args.blocks}, "
          f"{args.conv_dtype}, load {os.getloadavg()[0]:.2f}")  # fmt: skip
    ms = {(name, t): [] for name in fns for t in (False, True)}
    for _ in range(args.repeats):
        for takeover in (False, True):
            for name, fn in fns.items():
                ms[name, takeover].append(time_one(fn, obs, takeover, args.decisions))
    print(
        f"{'decision path':12} {'takeover':>8} {'median ms':>10} {'vs paper':>9} {'vs transform':>12}"
    )
    for takeover in (False, True):
        for name in fns:
            xs = ms[name, takeover]
            rel = [a / b for a, b in zip(xs, ms["paper", takeover])]
            rel_t = [a / b for a, b in zip(xs, ms["transform", takeover])]
            print(f"{name:12} {int(takeover):8d} {statistics.median(xs):10.3f} "
                  f"{statistics.median(rel):8.2f}x {statistics.median(rel_t):11.2f}x")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
