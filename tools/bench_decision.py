"""Benchmark: decision latency, screen in, key out, at batch 1 (run by hand).

One decision of the RL agent on a real screen of the county track: Preprocess, the speed
mask, FramePair, then the RL stage's :class:`~steer_torchrl.rl.SafeAgent` (S and Q, and
P where the safety module takes over). R is not on this path: the RL stage scores collected
batches on the learner side (``LearnedReward.forward``), timed here per frame at the
collector's batch of 50.

Variants, interleaved in rounds so the machine's noise hits them alike:

* ``naive``: the same transforms, then S and Q one after the other with PyTorch's
  ``nn.MaxPool2d`` (what the stage did before);
* ``ours``: the SafeAgent as the stage runs it (fast inference pool, S and Q fused: conv1 once,
  conv2..conv4 as block-diagonal convolutions);
* ``ours, conv2-4 per network``: the same SafeAgent with only conv1 fused (the step before);
* ``ours, takeover``: every state unsafe, so P also runs;
* ``ours, no safety``: the IL / random arms (Q alone);
* ``ours, compiled``: the SafeAgent with ``compile=True`` (``rl.compile=true``): the networks'
  pass through ``torch.compile``, compiled during the warm-up (not timed; printed);
* ``ours, bf16``: copies of the networks with ``conv_dtype="bfloat16"``
  (``rl.conv_dtype=bfloat16``: the convolutions in mixed precision), eager and compiled.

Usage:
    python tools/bench_decision.py [--decisions 300] [--repeats 7] [--threads 1] [--json F]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402

from steer_torchrl.envs import make_env  # noqa: E402
from steer_torchrl.instructors import ScriptedDriver  # noqa: E402
from steer_torchrl.models import PaperCNN  # noqa: E402
from steer_torchrl.rl import SafeAgent  # noqa: E402
from steer_torchrl.transforms import FramePair, LearnedReward, Preprocess, SpeedIndicatorMask  # noqa: E402


def screens(n: int) -> list[torch.Tensor]:
    """``n`` consecutive raw screens (uint8 HxWx3) of the scripted driver on county."""
    env = make_env(restart=False)
    env.set_seed(0)
    return list(env.rollout(n, ScriptedDriver(env, seed=0))["pixels"].unbind(0))


def torch_pools(net: PaperCNN) -> PaperCNN:
    """The network with PyTorch's own ``nn.MaxPool2d`` (the naive baseline)."""
    for name, layer in list(net.features.named_children()):
        if isinstance(layer, nn.MaxPool2d):
            setattr(net.features, name, nn.MaxPool2d(2))
    return net


class Path:
    """Screen -> observation (the env's transforms, as the RL env chains them) -> decision."""

    def __init__(self, decide):
        self.pre, self.mask, self.pair = Preprocess(), SpeedIndicatorMask(), FramePair(gap=5)
        self.decide, self.started = decide, False

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        td = self.mask(self.pre(TensorDict(pixels=pixels)))
        if not self.started:
            td, self.started = self.pair._reset(None, td), True
        else:
            td = self.pair._call(td)
        td.set("is_init", torch.zeros(1, dtype=torch.bool))
        return self.decide(td)["action"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--decisions", type=int, default=300, help="decisions per timing")
    parser.add_argument("--repeats", type=int, default=7, help="rounds (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    # As the RL stage builds them (RLConfig.channels_last): NHWC convolutions.
    q, s, p = (PaperCNN(head=h, dropout=0.0).to_channels_last() for h in ("q", "safety", "policy"))
    frames = screens(args.decisions)
    naive_s, naive_q = torch_pools(PaperCNN(head="safety")).eval(), torch_pools(PaperCNN(head="q"))

    def naive(td):
        with torch.no_grad():
            naive_s(td["observation"])
            td["action_value"] = naive_q(td["observation"])
        td["action"] = nn.functional.one_hot(td["action_value"].argmax(-1), 3)
        return td

    per_network = SafeAgent(q, 0.05, p, s, threshold=-2.0)
    fused = per_network.fused
    fused.forward = lambda x: (lambda z, b: (fused.tail(0, z, b), fused.tail(1, z, b)))(
        *fused.first(x)
    )
    bf16 = [copy.deepcopy(n).set_conv_dtype("bfloat16") for n in (q, s, p)]
    variants = {
        "naive (S then Q, nn.MaxPool2d)": naive,
        "ours (S+Q fused)": SafeAgent(q, 0.05, p, s, threshold=-2.0),
        "ours, conv2-4 per network": per_network,
        "ours, takeover (S+Q fused, then P)": SafeAgent(q, 0.05, p, s, threshold=2.0),
        "ours, no safety (Q)": SafeAgent(q, 0.05, p),
        "ours, compiled (rl.compile=true)": SafeAgent(q, 0.05, p, s, threshold=-2.0, compile=True),
        "ours, compiled, no safety (Q)": SafeAgent(q, 0.05, p, compile=True),
        "ours, bf16 (rl.conv_dtype=bfloat16)": SafeAgent(bf16[0], 0.05, bf16[2], bf16[1], -2.0),
        "ours, bf16, compiled": SafeAgent(bf16[0], 0.05, bf16[2], bf16[1], -2.0, compile=True),
        "ours, bf16, takeover (then P)": SafeAgent(bf16[0], 0.05, bf16[2], bf16[1], 2.0),
    }
    t = time.perf_counter()
    for name, decide in variants.items():  # compile outside the timed rounds
        if "compiled" in name:
            Path(decide)(frames[0])
    print(f"torch.compile of the compiled variants: {time.perf_counter() - t:.0f} s")
    times: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, decide in variants.items():
            path = Path(decide)
            for f in frames[:10]:  # warm-up
                path(f)
            t, c = time.perf_counter(), time.process_time()
            for f in frames:
                path(f)
            times[name].append((time.perf_counter() - t) / len(frames) * 1e3)
            cpu[name].append((time.process_time() - c) / len(frames) * 1e3)
    # R on the learner side: one batch of 50 collected observations at once.
    r_net = PaperCNN(head="reward").to_channels_last()
    rewards = {"float32": LearnedReward(r_net),
               "bfloat16": LearnedReward(copy.deepcopy(r_net).set_conv_dtype("bfloat16"))}  # fmt: skip
    batch = TensorDict(observation=torch.randint(0, 256, (50, 6, 144, 192), dtype=torch.uint8),
                       batch_size=[50])  # fmt: skip
    r_runs: dict[str, list[float]] = {k: [] for k in rewards}
    for _ in range(args.repeats):
        for k, reward in rewards.items():
            t = time.perf_counter()
            reward(batch)
            r_runs[k].append((time.perf_counter() - t) / 50 * 1e3)
    r_ms = {k: statistics.median(v) for k, v in r_runs.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    base = med["naive (S then Q, nn.MaxPool2d)"]
    base_cpu = med_cpu["naive (S then Q, nn.MaxPool2d)"]
    load = os.getloadavg()[0]
    print(f"decision latency, batch 1, {args.threads} torch thread(s), load {load:.2f}")
    from steer_torchrl.models.precision import resolve_conv_dtype

    print(f"rl.conv_dtype=auto resolves to {resolve_conv_dtype('auto')} on this CPU")
    print("(CPU ms: the process's CPU time per decision, less sensitive to a busy machine)")
    print(f"{'variant':40s} {'wall ms':>8s} {'vs naive':>9s} {'CPU ms':>8s} {'vs naive':>9s}")
    for k, v in med.items():
        c = med_cpu[k]
        print(f"{k:40s} {v:8.3f} {base / v:8.2f}x {c:8.3f} {base_cpu / c:8.2f}x")
    for k, v in r_ms.items():
        print(f"{f'R per frame, batched 50 (learner), {k}':40s} {v:8.3f}")
    print("goal: ours (with takeover) median <= 3 ms")
    if args.json:
        out = {"ms": med, "cpu_ms": med_cpu, "r_batched_ms": r_ms, "load": load,
               "threads": args.threads, "runs": times}  # fmt: skip
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
