"""Benchmark one training step of the paper's CNN on this machine (run by hand, not a test).

Times forward + backward + Adam step on a batch of 32 (policy head with NLL, Q head with MSE),
puts it next to the FLOP bound (the network's forward+backward FLOPs divided by this machine's
large-matmul rate, measured in the same run), then tries what could make it faster, each
figure against the naive baseline of the same run. Medians over repeats: the machine is
shared and noisy, so the baseline is also re-measured at the end.

Examples:
    python tools/bench_train.py                       # ~2 minutes on 2 idle CPU cores
    python tools/bench_train.py --quick --no-compile  # a rough look in ~40 s
    python tools/bench_train.py --json bench.json     # also write the figures
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import random
import statistics
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset
from torch.utils.flop_counter import FlopCounterMode

from steer_torchrl.models import CNNConfig, PaperCNN, conv_output_shape, freeze_all_but

OBS = (6, 144, 192)


# --- machine and network figures ----------------------------------------------------------------


def timed(fn: Callable[[], object], repeats: int, warmup: int) -> list[float]:
    """Wall-clock seconds of ``fn`` over ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def matmul_gflops(n: int, repeats: int) -> float:
    """Median GFLOP/s of an ``n x n`` fp32 matmul (2 n^3 FLOPs) at the current thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    ts = timed(lambda: torch.mm(a, b), repeats=repeats, warmup=3)
    return 2 * n**3 / statistics.median(ts) / 1e9


def analytic_forward_macs(cfg: CNNConfig, batch: int) -> dict[str, int]:
    """Multiply-accumulates of one forward pass, layer by layer (pools and ReLUs are free)."""
    macs, h, w, c_in = {}, cfg.height, cfg.width, cfg.in_channels
    for i, c_out in enumerate(cfg.conv_channels, start=1):
        h, w = h - cfg.kernel_size + 1, w - cfg.kernel_size + 1
        macs[f"conv{i}"] = batch * c_out * c_in * cfg.kernel_size**2 * h * w
        h, w, c_in = h // cfg.pool_size, w // cfg.pool_size, c_out
    c, h, w = conv_output_shape(cfg)
    macs["fc"] = batch * c * h * w * cfg.fc_units
    macs["head"] = batch * cfg.fc_units * cfg.num_outputs
    return macs


def counted_train_flops(head: str, batch: int) -> tuple[int, int]:
    """(forward, forward+backward) FLOPs as counted by ``FlopCounterMode`` (conv + mm)."""
    net = PaperCNN(head=head)
    x = torch.rand(batch, *OBS)
    with FlopCounterMode(display=False) as fwd:
        out = net(x)
    with FlopCounterMode(display=False) as bwd:
        out.square().mean().backward()
    return fwd.get_total_flops(), fwd.get_total_flops() + bwd.get_total_flops()


# --- one training step, configurable ------------------------------------------------------------


@dataclass
class Case:
    """One benchmarked configuration; every field off is the naive baseline."""

    name: str
    head: str = "policy"
    batch: int = 32
    threads: int | None = None  # None: torch's default for this machine
    channels_last: bool = False
    compile: bool = False
    mkldnn: bool = True
    bf16: bool = False
    fused_adam: bool = False
    freeze_trunk: bool = False  # the paper's policy-evaluation phase: only FC100 + head learn
    data: str = "resident"  # resident | inprocess | worker
    note: str = ""
    result: dict = field(default_factory=dict)
    close: Callable[[], None] = field(default=lambda: None, repr=False, compare=False)


class FrameReplay(Dataset):
    """uint8 frame pairs, as a replay buffer would hold them; an item is a whole batch."""

    def __init__(self, n: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.frames = torch.randint(0, 256, (n, *OBS), dtype=torch.uint8, generator=g)
        self.labels = torch.randint(0, 3, (n,), generator=g)

    def __len__(self) -> int:
        return 10**9  # an endless stream of random batches

    def __getitem__(self, batch_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.frames[batch_idx], self.labels[batch_idx]


class RandomBatches(torch.utils.data.Sampler):
    """Endless uniform index batches (the paper samples its replay uniformly)."""

    def __init__(self, n: int, batch: int) -> None:
        self.n, self.batch = n, batch

    def __iter__(self) -> Iterator[torch.Tensor]:
        while True:
            yield torch.randint(0, self.n, (self.batch,))


def to_input(frames: torch.Tensor) -> torch.Tensor:
    # The input stays NCHW, as observations arrive from the transforms: with channels_last
    # weights the first convolution converts it, and that cost is part of the figure.
    return frames.float().div_(255.0)


@contextlib.contextmanager
def settings(case: Case) -> Iterator[None]:
    """Thread count and oneDNN flag for the case, restored afterwards."""
    threads = torch.get_num_threads()
    if case.threads is not None:
        torch.set_num_threads(case.threads)
    try:
        with torch.backends.mkldnn.flags(enabled=case.mkldnn):
            yield
    finally:
        torch.set_num_threads(threads)


def build_step(case: Case, replay: FrameReplay) -> tuple[Callable[[], None], Callable[[], None]]:
    """(step, close): ``step`` runs one forward + backward + Adam update for ``case``."""
    torch.manual_seed(0)
    net = PaperCNN(head=case.head)
    if case.channels_last:
        net = net.to(memory_format=torch.channels_last)
    params = list(net.parameters())
    if case.freeze_trunk:
        freeze_all_but(net, ("fc", "head"))
        params = [p for p in params if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-4, fused=case.fused_adam or None)
    model = torch.compile(net) if case.compile else net
    autocast = (
        (lambda: torch.autocast("cpu", dtype=torch.bfloat16))
        if case.bf16
        else contextlib.nullcontext
    )

    g = torch.Generator().manual_seed(1)
    targets = torch.rand(case.batch, 1, generator=g) * 2 - 1  # stand-in TD targets in [-1, 1]

    def update(x: torch.Tensor, labels: torch.Tensor) -> None:
        with autocast():
            out = model(x)
        out = out.float()
        if case.head == "q":  # TD regression against fixed targets, as in DQN
            loss = F.mse_loss(out.gather(1, labels[:, None]), targets)
        else:  # imitation NLL
            loss = F.cross_entropy(out, labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    close: Callable[[], None] = lambda: None  # noqa: E731
    if case.data == "resident":
        # Naive baseline: one float batch already in memory, reused every step.
        frames, labels = replay[torch.arange(case.batch)]
        x = to_input(frames)

        def step() -> None:
            update(x, labels)

    elif case.data == "inprocess":

        def step() -> None:
            frames, labels = replay[torch.randint(0, len(replay.frames), (case.batch,))]
            update(to_input(frames), labels)

    elif case.data == "worker":
        # A worker gathers the uint8 batch (4x less to ship than float) while we compute.
        loader = DataLoader(
            replay,
            batch_size=None,
            sampler=RandomBatches(len(replay.frames), case.batch),
            num_workers=1,
            prefetch_factor=4,
            persistent_workers=True,
        )
        it = iter(loader)

        def step() -> None:
            frames, labels = next(it)
            update(to_input(frames), labels)

        def close() -> None:
            it._shutdown_workers()  # type: ignore[attr-defined]

    else:
        raise ValueError(f"unknown data mode {case.data!r}")
    return step, close


def prepare(case: Case, replay: FrameReplay, warmup: int) -> Callable[[], None] | None:
    """Build the case and run its first call and warm-up; ``None`` (and the error) if it fails."""
    with settings(case):
        try:
            t0 = time.perf_counter()
            step, case.close = build_step(case, replay)
            step()  # first call: compilation, oneDNN primitive creation, worker start-up
            case.result["first_call_s"] = time.perf_counter() - t0
            for _ in range(warmup):
                step()
        except Exception as e:  # a variant that does not work here is a result, not a crash
            first = str(e).splitlines()[0][:120] if str(e) else ""
            case.result = {"error": f"{type(e).__name__}: {first}"}
            case.result["trace"] = traceback.format_exc(limit=3)
            return None
    return step


def _time_ms(case: Case, step: Callable[[], None]) -> float:
    with settings(case):
        t = time.perf_counter()
        step()
        return (time.perf_counter() - t) * 1e3


def measure(todo: list[Case], replay: FrameReplay, repeats: int, warmup: int) -> None:
    """Time every case ``repeats`` times, each step paired with a baseline step beside it.

    Pairing is what makes the figures comparable on a shared machine: a neighbour's burst of
    load slows both steps of a pair, so their ratio survives it. Each round visits the cases
    in a new random order and flips a coin for which of the pair runs first. ``todo[0]`` is
    the baseline; its row pools the baseline steps of all pairs.
    """
    steps = {}
    for case in todo:
        print(f"  preparing {case.name} ...", file=sys.stderr, flush=True)
        step = prepare(case, replay, warmup)
        if step is not None:
            steps[case.name] = (case, step)
    base_case, base_step = steps[todo[0].name]
    others = [cs for cs in steps.values() if cs[0] is not base_case]
    rng = random.Random(0)
    samples: dict[str, list[float]] = {name: [] for name in steps}
    ratios: dict[str, list[float]] = {name: [] for name in steps}
    for r in range(repeats):
        print(f"  round {r + 1}/{repeats}", file=sys.stderr, flush=True)
        rng.shuffle(others)
        for case, step in others:
            if rng.random() < 0.5:
                base_t, case_t = _time_ms(base_case, base_step), _time_ms(case, step)
            else:
                case_t, base_t = _time_ms(case, step), _time_ms(base_case, base_step)
            samples[case.name].append(case_t)
            samples[base_case.name].append(base_t)
            # Per-sample speedup of this pair: baseline time per 32 samples over the case's.
            ratios[case.name].append(base_t / (case_t * 32 / case.batch))
    ratios[base_case.name] = [1.0]
    for case, _ in steps.values():
        case.close()
        ms = sorted(samples[case.name])
        case.result.update(
            median_ms=statistics.median(ms),
            min_ms=ms[0],
            max_ms=ms[-1],
            samples_ms=ms,
            speedup=statistics.median(ratios[case.name]),
            speedup_samples=ratios[case.name],
        )


def cases(args: argparse.Namespace) -> list[Case]:
    """The baseline first, then each thing that might make the step faster."""
    default, n = torch.get_num_threads(), os.cpu_count() or 1
    out = [
        Case("baseline: policy, NLL, b32", note=f"naive: fp32, NCHW, eager, {default} threads"),
        Case("q head, MSE, b32", head="q"),
        *(Case(f"threads={t}", threads=t) for t in sorted({1, n}) if t != default),
        Case("channels_last", channels_last=True, note="weights; input converted by conv1"),
        Case("mkldnn disabled", mkldnn=False),
        Case("bf16 autocast", bf16=True, note="bf16 numerics"),
        Case("fused Adam", fused_adam=True),
        Case("channels_last + bf16", channels_last=True, bf16=True, note="bf16 numerics"),
        Case(
            "channels_last + bf16 + fused Adam",
            channels_last=True,
            bf16=True,
            fused_adam=True,
            note="bf16 numerics",
        ),
        Case("batch 128", batch=128),
        Case("channels_last, batch 128", batch=128, channels_last=True),
        Case("policy eval: fc+head only", head="q", freeze_trunk=True, note="paper's phase"),
        Case("data: in-process uint8->float", data="inprocess", note="random replay batch"),
        Case("data: DataLoader, 1 worker", data="worker", note="worker gathers uint8"),
    ]
    if args.compile:
        out += [
            Case("torch.compile", compile=True),
            Case("torch.compile + channels_last", compile=True, channels_last=True),
        ]
    return out


def grad_error(bf16: bool = False, channels_last: bool = False) -> float:
    """Relative error of one b32 NLL gradient under a variant, against plain fp32.

    Tells a numerics-neutral speedup (layout) from one that changes the training (bf16: near
    ties in ReLU and max-pool route gradients elsewhere, so a large figure is expected).
    """
    torch.manual_seed(0)
    ref = PaperCNN().eval()  # no dropout: both passes see the same network
    net = PaperCNN().eval()
    net.load_state_dict(ref.state_dict())
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    x, y = torch.rand(32, *OBS), torch.randint(0, 3, (32,))
    grads = []
    for model, variant in ((ref, False), (net, True)):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16 and variant):
            out = model(x)
        F.cross_entropy(out.float(), y).backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters()]))
    return float((grads[1] - grads[0]).norm() / grads[0].norm())


def cpu_seconds() -> tuple[float, float] | None:
    """(busy CPU-seconds of the whole machine, of this process and its children); Linux only."""
    if not os.path.exists("/proc/stat"):
        return None
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    busy = (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")
    t = os.times()
    return busy, t.user + t.system + t.children_user + t.children_system


def neighbour_share(start: tuple[float, float] | None, wall_s: float) -> float | None:
    """Fraction of the machine's CPU other processes used since ``start``: the noise level."""
    end = cpu_seconds()
    if start is None or end is None:
        return None
    others = (end[0] - start[0]) - (end[1] - start[1])
    return max(0.0, others / (wall_s * (os.cpu_count() or 1)))


def acting_latency_ms(repeats: int) -> float:
    """Median forward time of one observation, as the driving loop runs it (70 ms budget)."""
    net = PaperCNN(head="q").eval()
    x = torch.rand(1, *OBS)
    with torch.inference_mode():
        return statistics.median(timed(lambda: net(x), repeats=repeats * 3, warmup=5)) * 1e3


# --- report -------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Each case step runs beside a baseline step (random order, shuffled rounds) and the "
        "speedup is the median ratio per sample, so a neighbour's load bursts cancel. "
        "FLOP bound = counted forward+backward FLOPs / measured matmul rate.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=8,
        help="timed rounds (one step per case, plus its baseline)",
    )
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps per case")
    parser.add_argument("--matmul-size", type=int, default=1024, help="n of the n x n matmul")
    parser.add_argument("--replay", type=int, default=512, help="uint8 frames held for data cases")
    parser.add_argument(
        "--compile", action=argparse.BooleanOptionalAction, default=True, help="try torch.compile"
    )
    parser.add_argument("--quick", action="store_true", help="repeats=5, warmup=2")
    parser.add_argument(
        "--only",
        nargs="*",
        help="run only the cases whose name contains one of these substrings (see --list)",
    )
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--json", metavar="PATH", help="write every figure to this JSON file")
    args = parser.parse_args(argv)
    # mkldnn.flags() re-sets the (GPU-only) TF32 flag and warns about it on every case.
    warnings.filterwarnings("ignore", message="TF32 acceleration on top of oneDNN")
    if args.quick:
        args.repeats, args.warmup = 5, 2
    if args.list:
        for c in cases(args):
            print(c.name)
        return 0

    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    mm_repeats = max(10, args.repeats)
    gflops = {t: 0.0 for t in sorted({1, threads})}
    for t in gflops:
        torch.set_num_threads(t)
        gflops[t] = matmul_gflops(args.matmul_size, repeats=mm_repeats)
    torch.set_num_threads(threads)

    cfg = CNNConfig()
    macs = analytic_forward_macs(cfg, 32)
    total_macs = sum(macs.values())
    fwd_flops, train_flops = counted_train_flops("policy", 32)
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, {threads} threads"
    )
    rates = ", ".join(f"{v:.1f} GFLOP/s @ {t} thr" for t, v in gflops.items())
    print(f"matmul fp32 {args.matmul_size}x{args.matmul_size}, before the cases: {rates}")
    shares = ", ".join(f"{k} {v / total_macs:.0%}" for k, v in macs.items())
    print(f"forward MACs per sample: {total_macs / 32 / 1e6:.1f} M ({shares})")
    print(
        f"FLOPs batch 32: forward {fwd_flops / 1e9:.2f} G (analytic 2*MACs "
        f"{2 * total_macs / 1e9:.2f} G), forward+backward {train_flops / 1e9:.2f} G (counted)"
    )
    act_ms = acting_latency_ms(args.repeats)
    print(f"acting: one forward, batch 1, inference_mode: {act_ms:.2f} ms")
    grad_err = {"channels_last": grad_error(channels_last=True), "bf16": grad_error(bf16=True)}
    print(
        "gradient relative error vs fp32 NCHW: "
        + ", ".join(f"{k} {v:.1e}" for k, v in grad_err.items())
    )

    replay = FrameReplay(args.replay)
    todo = cases(args)
    if args.only:
        # The baseline always runs: the speedups are against it.
        todo = [todo[0], *[c for c in todo[1:] if any(s in c.name for s in args.only)]]
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    measure(todo, replay, args.repeats, args.warmup)
    others = neighbour_share(cpu0, time.perf_counter() - t0)
    base_ms = todo[0].result["median_ms"]
    # Measured again after the cases: under a neighbour's load any figure can be low, and the
    # bound is what the hardware can do, so the highest one measured is the rate.
    rate_after = matmul_gflops(args.matmul_size, repeats=mm_repeats)
    print(f"matmul fp32 again, after the cases: {rate_after:.1f} GFLOP/s @ {threads} thr")
    rate = max(*gflops.values(), rate_after) * 1e9
    bound_ms = train_flops / rate * 1e3
    print(
        f"FLOP bound of a b32 step at {rate / 1e9:.0f} GFLOP/s: {bound_ms:.1f} ms; "
        f"baseline {base_ms:.1f} ms = {base_ms / bound_ms:.1f}x the bound\n"
    )

    header = f"{'case':34} {'batch':>5} {'ms/step':>8} {'min':>6} {'ms/32 smp':>9} "
    header += f"{'speedup':>7} {'bound%':>6} {'first call':>10}  note"
    print(header)
    print("-" * len(header))
    for c in todo:
        r = c.result
        if "error" in r:
            print(f"{c.name:34} {c.batch:5}  FAILED {r['error']}")
            continue
        per32 = r["median_ms"] * 32 / c.batch
        # bound% = FLOP-bound time / measured time; it scales with the batch. Not shown for
        # the frozen trunk, which skips the convolutions' backward.
        bound_pct = 100 * bound_ms * c.batch / 32 / r["median_ms"]
        r.update(ms_per_32=per32, bound_pct=bound_pct)
        bound = "" if c.freeze_trunk else f"{bound_pct:5.1f}%"
        print(
            f"{c.name:34} {c.batch:5} {r['median_ms']:8.1f} {r['min_ms']:6.1f} {per32:9.1f} "
            f"{r['speedup']:6.2f}x {bound:>6} {r['first_call_s']:9.1f}s  {c.note}"
        )
    elapsed = time.perf_counter() - t_start
    print(
        f"\nspeedup: median over {args.repeats} rounds of (baseline step / case step) per "
        "sample, each case step paired with a baseline step beside it"
    )
    if others is not None:
        noisy = " (noisy: rerun when the machine is quieter)" if others > 0.1 else ""
        print(f"other processes used {others:.0%} of the CPUs while the cases ran{noisy}")
    print(f"total run {elapsed:.0f} s")

    if args.json:
        out = {
            "torch": torch.__version__,
            "cores": os.cpu_count(),
            "threads": threads,
            "matmul_gflops_before": {str(t): v for t, v in gflops.items()},
            "matmul_gflops_after": rate_after,
            "forward_macs_b32": macs,
            "flops_b32": {"forward": fwd_flops, "forward_backward": train_flops},
            "flop_bound_ms_b32": bound_ms,
            "acting_forward_b1_ms": act_ms,
            "grad_rel_error": grad_err,
            "baseline_ms": base_ms,
            "neighbour_cpu_share": others,
            "cases": [{k: v for k, v in asdict(c).items() if k != "close"} for c in todo],
            "elapsed_s": elapsed,
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
