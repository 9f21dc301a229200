"""Benchmark RL end to end: frames per second of stage 5 (``rl()``) against SB3's DQN.learn.

Both sides drive the same game (county by default) through the same TorchRL env,
``make_rl_env`` (game, CruiseControl, RestartDetector, Preprocess, mask, FramePair) and are
paid the same learned reward R(s) of a ``PaperCNN(head="reward")`` (same weights). SB3 gets
the env through a gymnasium adapter (``tools/sb3_baseline.py``), in two forms, both run in
every round at each of ``--sb3-threads``:

* stock SB3: R inside the env (``make_rl_env(cfg, R)``: one batch-1 forward per step), its
  network NCHW;
* the fair SB3: what an SB3 user would write to get our stage's two advantages, R scored on
  each collected batch by a replay-buffer wrapper (``BatchedRewardReplayBuffer``) and NHWC
  convolutions (``PaperCNNExtractor(channels_last=True)``). The goal is against this one.

``rl()`` scores R(s) itself, batched per collector batch on the learner side. Same network (the
paper's CNN, SB3 via a features extractor with the same parameters), same ratio of one
update (batch 32) per 4 frames, replay of 5000, learning from frame ``--learning-starts``
on, epsilon 0.05 constant, gamma 0.9, Adam 1e-4, target copied every 1000 updates (SB3 counts
env steps: 4000).

Each side uses the machine as it can. Ours overlaps collection with learning, as the stage
does with ``collector=async`` (``--collector``): a worker process steps the env and acts with
Q at batch 1 while this process learns, its updates on ``--learner-threads`` threads
(``collector.learner_threads``; all cores by default). SB3's loop is serial; its only way to use more cores is
torch's intra-op threads, so it runs at each of ``--sb3-threads`` (1 and 2 by default) every
round, and the headline ratio is against the fastest of them in that round.

Ours is ``rl(RLConfig(arm="random", ...), reward=PaperCNN(head="reward"), progress=False)``,
the stage's own loop, so speed-ups made there show up here. The third side is the same stage
on TorchRL's ``DQNTrainer`` (``examples/torchrl_trainer``'s YAML, arm random, the same R, at
each of ``--trainer-threads``): TorchRL's own path against ours, in the same rounds.

The figure is the steady state: a pass-through ``FrameClock`` transform (in both env stacks)
stamps every step, and the rate is taken between frame ``learning_starts`` and the first
frame of ours' last collector batch (a window of ``--window`` frames with ``window / 4``
updates on both sides). Outside it: env construction, the warm-up, ours' catch-up updates for
the warm-up frames (rl() gives the credit back at once), the end-of-run checkpoint. Whole-run
rates (and rl()'s own ``seconds_per_frame``) are printed too. Also timed each round: the limit
of the env alone (``SteerGameEnv`` step + render; ``make_rl_env`` with random keys) and both
loops with learning off, to split a frame's cost into env, acting/collection and learning.

Examples:
    python tools/bench_e2e.py                           # ~8 minutes on 2 cores
    python tools/bench_e2e.py --repeats 1               # a rough look
    python tools/bench_e2e.py --learning-starts 200 --window 800 --repeats 5  # fuller
    python tools/bench_e2e.py --collector sync --learner-threads 1  # the serial loop
    python tools/bench_e2e.py --profile 25              # + cProfile of one run of each side
    python tools/bench_e2e.py --conv-dtype bfloat16     # ours with rl.conv_dtype=bfloat16
    python tools/bench_e2e.py --trainer-threads         # without the DQNTrainer side
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import functools
import io
import json
import os
import platform
import pstats
import random
import statistics
import sys
import tempfile
import time

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import sb3_baseline  # noqa: E402
import torch  # noqa: E402
from sb3_baseline import FrameClock  # noqa: E402

from steer_torchrl.envs import EnvConfig  # noqa: E402
from steer_torchrl.game import SteerGameEnv  # noqa: E402
from steer_torchrl.models import PaperCNN  # noqa: E402
from steer_torchrl.models.cnn import CONV_DTYPES  # noqa: E402
from steer_torchrl.rl import RLConfig, make_rl_env, rl  # noqa: E402
from steer_torchrl.rl.collectors import CollectorConfig  # noqa: E402
from steer_torchrl.threads import torch_threads  # noqa: E402


def rl_config(
    args: argparse.Namespace,
    learn: bool = True,
    frames: int | None = None,
    clock: str | None = None,
    collector: str = "sync",
    frozen_layers: int = 0,
    utd: float | None = None,
    learner_threads: int | None = None,
) -> RLConfig:
    """The run's config; ``clock``: the file the env's FrameClock appends its stamps to."""
    env = EnvConfig(extra_transforms=[{"_target_": "sb3_baseline.FrameClock", "path": clock}])
    env.game.track = args.track
    frames = frames or args.learning_starts + args.window + args.frames_per_batch
    return RLConfig(
        arm="random",
        frames=frames,
        epoch_frames=frames,  # one epoch, one checkpoint: at the end, outside the window
        checkpoint_frames=frames,
        frames_per_batch=args.frames_per_batch,
        learning_starts=args.learning_starts,
        utd=(args.utd if utd is None else utd) if learn else 0.0,
        frozen_layers=frozen_layers,
        batch_size=args.batch,
        threads=args.threads,
        seed=args.seed,
        env=env,
        collector=CollectorConfig(
            collector,
            learner_threads=(args.learner_threads if learner_threads is None else learner_threads)
            or None,
        ),
        conv_dtype=args.conv_dtype,
    )


def reward_net(seed: int) -> PaperCNN:
    torch.manual_seed(seed)  # the same R on both sides
    return PaperCNN(head="reward")


def window_fps(args: argparse.Namespace, stamps: list[float]) -> float:
    """Frames per second between frame ``learning_starts`` and ``learning_starts + window``."""
    a, b = args.learning_starts, args.learning_starts + args.window
    if len(stamps) <= b:
        raise RuntimeError(f"only {len(stamps)} steps stamped, need {b + 1}")
    return args.window / (stamps[b] - stamps[a])


def run_ours(
    args: argparse.Namespace,
    learn: bool = True,
    frames: int | None = None,
    frozen_layers: int = 0,
    utd: float | None = None,
    learner_threads: int | None = None,
) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_e2e_") as out_dir:
        clock = os.path.join(out_dir, "clock.f64")  # stamped where the env steps
        cfg = rl_config(
            args, learn, frames, clock, args.collector, frozen_layers, utd, learner_threads
        )
        t0 = time.perf_counter()
        out = rl(cfg, out_dir, reward=reward_net(args.seed), progress=False)
        wall = time.perf_counter() - t0
        stamps = FrameClock.read(clock)
    res = {
        "wall_s": wall,
        "frames": cfg.frames,
        "fps_run": cfg.frames / wall,
        "updates": out.get("updates"),
        "episode_ends": out.get("restarts"),
        "rl_seconds_per_frame": out.get("seconds_per_frame"),
        "target_cache_hit_rate": out.get("target_cache_hit_rate"),
    }
    if learn:
        res["fps"] = window_fps(args, stamps)
    else:  # everything after the first batch: the loop's steady collection rate
        n = len(stamps) - 1 - args.frames_per_batch
        res["fps"] = n / (stamps[-1] - stamps[args.frames_per_batch])
    return res


def run_sb3(
    args: argparse.Namespace,
    learn: bool = True,
    frames: int | None = None,
    threads: int = 0,
    fair: bool = False,
) -> dict:
    """SB3's DQN.learn on the same env; ``fair``: NHWC convolutions and R per collected batch."""
    clock_dir = tempfile.TemporaryDirectory(prefix="bench_e2e_")
    clock = os.path.join(clock_dir.name, "clock.f64")
    cfg = rl_config(args, learn, frames, clock)
    with torch_threads(threads or cfg.threads):
        t0 = time.perf_counter()
        r = reward_net(args.seed)
        if fair:  # R scored by the replay buffer on each collected batch, NHWC as ours
            env = sb3_baseline.TorchRLGymEnv(make_rl_env(cfg))
            extra = {"fair": True, "reward_net": r.to_channels_last().eval()}
        else:  # R inside the env, one batch-1 pass a step
            env = sb3_baseline.TorchRLGymEnv(make_rl_env(cfg, r))
            extra = {}
        model = sb3_baseline.make_dqn(
            env,
            **extra,
            buffer_size=cfg.memory_frames,
            # Learning off: learning_starts 0 so that Q acts from the first step (before it,
            # SB3 draws random actions without a forward pass) and no gradient steps.
            learning_starts=cfg.learning_starts if learn else 0,
            batch_size=cfg.batch_size,
            gamma=cfg.gamma,
            learning_rate=cfg.lr,
            train_freq=round(1 / args.utd),
            gradient_steps=1 if learn else 0,
            # Ours copies the target every target_update_interval updates; SB3 counts steps.
            target_update_interval=round(cfg.target_update_interval / args.utd),
            exploration_initial_eps=cfg.epsilon,
            exploration_final_eps=cfg.epsilon,
            seed=cfg.seed,
        )
        model.learn(total_timesteps=cfg.frames, log_interval=10**9)
        wall = time.perf_counter() - t0
    stamps = FrameClock.read(clock)
    clock_dir.cleanup()
    res = {
        "wall_s": wall,
        "frames": cfg.frames,
        "fps_run": cfg.frames / wall,
        "updates": int(model._n_updates),
        "episode_ends": env.episodes_ended,
    }
    env.close()
    del model
    if learn:
        res["fps"] = window_fps(args, stamps)
    else:
        n = len(stamps) - 1 - args.frames_per_batch
        res["fps"] = n / (stamps[-1] - stamps[args.frames_per_batch])
    return res


EXAMPLE = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "examples", "torchrl_trainer"
)


def run_trainer(args: argparse.Namespace, threads: int = 0) -> dict:
    """Our stage 5 as TorchRL's ``DQNTrainer`` (``examples/torchrl_trainer``), arm ``random``.

    The example's YAML, composed in this process, with what makes it the same run as ours:
    Q random (no IL initialisation, no policy evaluation), no safety arbiter, the same R (its
    ``ScoreReward`` hook scores each batch, as ours does), the FrameClock after FramePair as
    ``extra_transforms`` puts it in ours, ``--trainer-frames-per-batch`` frames and
    ``fpb * utd`` updates a batch (``optim_steps_per_batch`` is an integer), torch at
    ``threads``. Its loop is serial (collect, then train) and learns from the first batch:
    ``DQNTrainer`` has no ``learning_starts``.
    """
    import hydra
    import torchrl.trainers.algorithms.configs  # noqa: F401  (registers TorchRL's configs)
    from hydra import compose, initialize_config_dir

    from steer_torchrl.artifacts import save_network
    from steer_torchrl.torchrl_configs import register

    register()
    fpb = args.trainer_frames_per_batch
    frames = args.learning_starts + args.window + fpb
    frames += -frames % fpb
    with tempfile.TemporaryDirectory(prefix="bench_e2e_") as out_dir:
        clock = os.path.join(out_dir, "clock.f64")
        reward = save_network(
            reward_net(args.seed), os.path.join(out_dir, "reward.pt"), "reward_induction"
        )
        overrides = [
            f"paths.run={out_dir}", f"paths.reward={reward}",
            "paths.policy=null", "paths.safety=null",
            f"training_env.base_env.track={args.track}",
            "models.qvalue_model.policy=null",
            "trainer_hooks.policy_evaluation.frames=0", "stage5.policy_eval_frames=0",
            "stage5.arm=random", f"stage5.frames={frames}", f"stage5.epoch_frames={frames}",
            "trainer_hooks.metrics.policy=null", f"trainer_hooks.metrics.out_dir={out_dir}",
            f"collector.frames_per_batch={fpb}",
            f"trainer.optim_steps_per_batch={round(fpb * args.utd)}",
            f"replay_buffer.batch_size={args.batch}",
            "trainer.progress_bar=false", f"trainer.seed={args.seed}",
            f"logger.log_dir={out_dir}",
            "+clock._target_=sb3_baseline.FrameClock", f"+clock.path={clock}",
            "training_env.transform.transforms=[${cruise_control},${restart_detector},"
            "${preprocess},${speed_indicator_mask},${frame_pair},${clock},${init_tracker},"
            "${exclude_pixels}]",
        ]  # fmt: skip
        with initialize_config_dir(config_dir=os.path.abspath(EXAMPLE), version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        with torch_threads(threads or args.threads):
            t0 = time.perf_counter()
            trainer = hydra.utils.instantiate(cfg.trainer)
            trainer.train()
            wall = time.perf_counter() - t0
        stamps = FrameClock.read(clock)
        trainer.collector.shutdown()
    return {"wall_s": wall, "frames": frames, "fps_run": frames / wall,
            "updates": frames // fpb * round(fpb * args.utd), "episode_ends": None,
            "fps": window_fps(args, stamps)}  # fmt: skip


def game_fps(args: argparse.Namespace, steps: int) -> float:
    """The game alone: ``SteerGameEnv.step`` (physics + screen + HUD), random steering keys."""
    cfg = EnvConfig()
    cfg.game.track = args.track
    env = SteerGameEnv(cfg.game)
    env.reset(seed=args.seed)
    rng = random.Random(args.seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step((rng.randrange(3), 0))
    return steps / (time.perf_counter() - t0)


def rl_env_fps(args: argparse.Namespace, steps: int, with_reward: bool) -> float:
    """``make_rl_env`` (with R(s) inside or not) stepped with random one-hot keys, no policy."""
    cfg = rl_config(args, learn=False)
    with torch_threads(cfg.threads):
        env = make_rl_env(cfg, reward_net(args.seed) if with_reward else None)
        env.set_seed(args.seed)
        td = env.reset()
        keys = torch.eye(3, dtype=env.full_action_spec["action"].dtype)
        rng = random.Random(args.seed)
        for _ in range(5):  # first steps: oneDNN primitive creation
            td["action"] = keys[rng.randrange(3)]
            _, td = env.step_and_maybe_reset(td)
        t0 = time.perf_counter()
        for _ in range(steps):
            td["action"] = keys[rng.randrange(3)]
            _, td = env.step_and_maybe_reset(td)
        fps = steps / (time.perf_counter() - t0)
        env.close()
    return fps


def profile(args: argparse.Namespace, top: int) -> str:
    """cProfile of one learning run of each side: the ``top`` functions by own time."""
    out = io.StringIO()
    for name, fn in (("ours: rl()", run_ours), ("SB3: DQN.learn", run_sb3)):
        prof = cProfile.Profile()
        prof.enable()
        fn(args)
        prof.disable()
        out.write(f"\n=== {name}: top {top} by own time ===\n")
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(top)
    return out.getvalue()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Goal: ours >= 2x the fair SB3's frames per second at one update per 4 frames.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--repeats", type=int, default=3, help="paired rounds (median)")
    parser.add_argument("--window", type=int, default=400, help="steady-state frames timed")
    parser.add_argument("--learning-starts", type=int, default=100, help="warm-up frames")
    parser.add_argument("--frames-per-batch", type=int, default=50, help="ours' collector batch")
    parser.add_argument("--utd", type=float, default=0.25, help="updates per frame")
    parser.add_argument("--batch", type=int, default=32, help="minibatch")
    parser.add_argument("--threads", type=int, default=RLConfig.threads, help="torch threads")
    cores = os.cpu_count() or 1
    parser.add_argument(
        "--learner-threads",
        type=int,
        default=cores,
        help="ours' update threads (collector.learner_threads; 0: rl()'s default, --threads "
        "in-process, TorchRL's rule with a worker)",
    )
    parser.add_argument(
        "--sb3-threads",
        type=int,
        nargs="+",
        default=sorted({1, cores}),
        help="SB3's torch thread counts, each run every round; the ratio is against the "
        "fastest of them in that round (SB3 at its best on this machine)",
    )
    parser.add_argument(
        "--trainer-threads",
        type=int,
        nargs="*",
        default=[cores],
        help="also time our stage 5 as TorchRL's DQNTrainer (examples/torchrl_trainer) at each "
        "of these torch thread counts (none: skip it)",
    )
    parser.add_argument(
        "--trainer-frames-per-batch",
        type=int,
        default=40,
        help="the trainer's collector batch (frames_per_batch * utd updates must be whole)",
    )
    parser.add_argument("--track", default=EnvConfig().game.track, help="game track")
    parser.add_argument(
        "--collector",
        choices=("sync", "async"),
        default="async",
        help="ours' collector: sync (collect, then learn, in this process) or async (one "
        "worker process collects the next batch while this one learns)",
    )
    parser.add_argument(
        "--conv-dtype",
        choices=sorted(CONV_DTYPES),
        default="float32",
        help="ours' rl.conv_dtype: bfloat16 runs Q's, R's convolutions in mixed precision "
        "(SB3 has no such option and stays float32)",
    )
    parser.add_argument("--env-steps", type=int, default=300, help="steps of the env-only rates")
    parser.add_argument(
        "--no-learning-runs",
        type=int,
        default=300,
        help="frames of each side's loop with learning off (0: skip)",
    )
    parser.add_argument(
        "--fast",
        nargs="*",
        default=[],
        metavar="K:UTD[:THREADS]",
        help="also time ours with rl.frozen_layers=K (the frozen-trunk fast path) at UTD "
        "updates a frame and THREADS learner threads (default --learner-threads), each every "
        "round, e.g. 4:0.25:1 2:0.25 4:1 4:4; each is given as a ratio to ours "
        "(frozen_layers 0, --utd) and to the fastest fair SB3 of its round",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also cProfile one run of each side, print the top N")  # fmt: skip
    parser.add_argument("--json", metavar="PATH", help="write every figure to this JSON file")
    args = parser.parse_args(argv)
    try:
        fast = [
            (int(f[0]), float(f[1]), int(f[2]) if len(f) > 2 else args.learner_threads)
            for f in (v.split(":") for v in args.fast)
        ]
    except (ValueError, IndexError):
        parser.error("--fast takes K:UTD[:THREADS], e.g. 4:0.25 or 4:0.25:1")
    for name in ("window", "learning_starts"):
        if getattr(args, name) % args.frames_per_batch:
            parser.error(f"--{name.replace('_', '-')} must be a multiple of --frames-per-batch")
    if round(1 / args.utd) * args.utd != 1:
        parser.error("--utd must be 1/k (SB3's train_freq is an integer)")

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch threads {args.threads} (ours' acting), "
        f"{args.learner_threads or args.threads} (ours' updates), "
        f"{'/'.join(map(str, args.sb3_threads))} (SB3); ours' collector {args.collector}, "
        f"ours' convolutions in {args.conv_dtype}, "
        f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )
    frames = args.learning_starts + args.window + args.frames_per_batch
    print(
        f"track {args.track}; {frames} frames a run: warm-up {args.learning_starts}, timed "
        f"window {args.window} frames = {args.window * args.utd:.0f} updates of batch "
        f"{args.batch} on each side"
    )
    if args.no_learning_runs and args.no_learning_runs <= args.frames_per_batch:
        parser.error("--no-learning-runs must exceed --frames-per-batch")

    rng = random.Random(args.seed)
    keys = ("game", "rl_env", "rl_env_reward", "ours_nolearn", "sb3_nolearn")
    samples: dict[str, list] = {k: [] for k in keys}
    sb3_keys = [f"sb3_t{t}" for t in args.sb3_threads]
    fair_keys = [f"sb3fair_t{t}" for t in args.sb3_threads]
    trainer_keys = [f"trainer_t{t}" for t in args.trainer_threads]
    fast_keys = [f"fast_k{k}_utd{u:g}_t{t}" for k, u, t in fast]
    runs: dict[str, list] = {
        k: [] for k in ["ours", *fast_keys, *sb3_keys, *fair_keys, *trainer_keys]
    }
    fast_ratios: dict[str, dict[str, list[float]]] = {
        k: {"ours": [], "fair_sb3": [], "ceiling": []} for k in fast_keys
    }
    ratios: list[float] = []  # ours / the fastest stock SB3 of the round
    fair_ratios: list[float] = []  # ours / the fastest fair SB3 of the round
    per_threads: dict[str, list[float]] = {k: [] for k in sb3_keys + fair_keys}
    for r in range(args.repeats):
        print(f"  round {r + 1}/{args.repeats}", file=sys.stderr, flush=True)
        samples["game"].append(game_fps(args, args.env_steps))
        samples["rl_env"].append(rl_env_fps(args, args.env_steps, with_reward=False))
        samples["rl_env_reward"].append(rl_env_fps(args, args.env_steps, with_reward=True))
        if args.no_learning_runs:
            pair = [("ours_nolearn", run_ours), ("sb3_nolearn", run_sb3)]
            rng.shuffle(pair)
            for key, fn in pair:
                samples[key].append(fn(args, learn=False, frames=args.no_learning_runs)["fps"])
        order = (
            [("ours", run_ours)]
            + [
                (key, functools.partial(run_ours, frozen_layers=k, utd=u, learner_threads=t))
                for key, (k, u, t) in zip(fast_keys, fast)
            ]
            + [
                (k, functools.partial(run_sb3, threads=t))
                for k, t in zip(sb3_keys, args.sb3_threads)
            ]
            + [
                (k, functools.partial(run_sb3, threads=t, fair=True))
                for k, t in zip(fair_keys, args.sb3_threads)
            ]
            + [
                (k, functools.partial(run_trainer, threads=t))
                for k, t in zip(trainer_keys, args.trainer_threads)
            ]
        )
        rng.shuffle(order)
        got = {}
        for key, fn in order:
            print(f"    {key} ...", file=sys.stderr, flush=True)
            got[key] = fn(args)
            runs[key].append(got[key])
        ratios.append(got["ours"]["fps"] / max(got[k]["fps"] for k in sb3_keys))
        fair_ratios.append(got["ours"]["fps"] / max(got[k]["fps"] for k in fair_keys))
        for k in sb3_keys + fair_keys:
            per_threads[k].append(got["ours"]["fps"] / got[k]["fps"])
        for k in fast_keys:
            fast_ratios[k]["ours"].append(got[k]["fps"] / got["ours"]["fps"])
            fast_ratios[k]["fair_sb3"].append(got[k]["fps"] / max(got[f]["fps"] for f in fair_keys))
            if args.no_learning_runs:  # ours with learning off, this round: the loop's ceiling
                fast_ratios[k]["ceiling"].append(got[k]["fps"] / samples["ours_nolearn"][-1])

    def med(xs):
        return statistics.median(xs) if xs else float("nan")

    print()
    header = f"{'what':58} {'median fps':>10} {'per frame':>10}"
    print(header)
    print("-" * len(header))

    def row(name: str, xs: list[float], extra: str = "") -> None:
        m = med(xs)
        print(f"{name:58} {m:10.1f} {1e3 / m:8.1f}ms {extra}")

    row("game alone: SteerGameEnv.step (+ screen, HUD)", samples["game"])
    row("make_rl_env(cfg), random keys: the env rl() steps", samples["rl_env"])
    row("make_rl_env(cfg, R), random keys: SB3's env (+ R(s) a step)", samples["rl_env_reward"])
    if args.no_learning_runs:
        row("ours rl(), learning off (+ Q acting, batched R, replay)", samples["ours_nolearn"])
        row("SB3 DQN.learn, learning off (+ Q acting, its buffer)", samples["sb3_nolearn"])
    row(f"ours rl(), 1 update / {1 / args.utd:.0f} frames, steady state",
        [x["fps"] for x in runs["ours"]])  # fmt: skip
    for key, (k, u, t) in zip(fast_keys, fast):
        row(f"ours rl(), frozen_layers={k}, utd {u:g}, {t} learner thr., steady state",
            [x["fps"] for x in runs[key]])  # fmt: skip
    for k, t in zip(sb3_keys, args.sb3_threads):
        row(f"SB3 DQN.learn at {t} thread(s), steady state", [x["fps"] for x in runs[k]])
    for k, t in zip(fair_keys, args.sb3_threads):
        row(f"fair SB3 (NHWC, R per batch) at {t} thread(s), steady state",
            [x["fps"] for x in runs[k]])  # fmt: skip
    for k, t in zip(trainer_keys, args.trainer_threads):
        row(f"ours as TorchRL's DQNTrainer at {t} thread(s), steady state",
            [x["fps"] for x in runs[k]])  # fmt: skip
    for k, t in zip(trainer_keys, args.trainer_threads):
        ratio = [o["fps"] / x["fps"] for o, x in zip(runs["ours"], runs[k])]
        print(f"{f'ours rl() / DQNTrainer at {t} thread(s)':58} {med(ratio):9.2f}x   rounds: "
              + ", ".join(f"{x:.2f}" for x in ratio))  # fmt: skip
    for k, t in zip(sb3_keys + fair_keys, args.sb3_threads * 2):
        name = "fair SB3" if k in fair_keys else "SB3"
        print(
            f"{f'ours / {name} at {t} thread(s)':58} {med(per_threads[k]):9.2f}x   rounds: "
            + ", ".join(f"{x:.2f}" for x in per_threads[k])
        )
    for key, (k, u, t) in zip(fast_keys, fast):
        for what, name in (("ours", "ours frozen_layers=0"), ("fair_sb3", "the best fair SB3"),
                           ("ceiling", "ours' learning-off rate")):  # fmt: skip
            xs = fast_ratios[key][what]
            print(f"{f'frozen_layers={k} utd {u:g} t{t} / {name}':58} {med(xs):9.2f}x   rounds: "
                  + ", ".join(f"{x:.2f}" for x in xs))  # fmt: skip
    speedup, fair_speedup = med(ratios), med(fair_ratios)
    for name, m, xs in (("SB3", speedup, ratios), ("fair SB3", fair_speedup, fair_ratios)):
        print(
            f"{f'ours / {name} at its best (median of per-round ratios)':58} {m:9.2f}x   rounds: "
            + ", ".join(f"{x:.2f}" for x in xs)
        )
    print()
    labels = [("ours", "ours rl()")] + [(k, k) for k in fast_keys]
    labels += [(k, f"SB3 {k[4:]}") for k in sb3_keys]
    labels += [(k, f"fair {k[8:]}") for k in fair_keys]
    for key, label in labels:
        xs = runs[key]
        print(
            f"{label:10} whole run {med([x['fps_run'] for x in xs]):6.1f} fps "
            f"({med([x['wall_s'] for x in xs]):5.1f} s for {frames} frames, with set-up, warm-up"
            f"{', catch-up, checkpoint' if key == 'ours' or key in fast_keys else ''}); updates "
            f"{[x['updates'] for x in xs]}"
            + (
                f"; rl() seconds_per_frame {med([x['rl_seconds_per_frame'] for x in xs]):.4f}"
                f", target-value cache hits {med([x['target_cache_hit_rate'] for x in xs]):.0%}"
                if key == "ours" or key in fast_keys
                else ""
            )
            + f"; episode ends {[x['episode_ends'] for x in xs]}"
        )
    goal = fair_speedup >= 2.0
    load1 = os.getloadavg()
    print(
        f"\nGoal ours >= 2x the fair SB3's frames/s: {'met' if goal else 'NOT met'} "
        f"({fair_speedup:.2f}x; stock SB3 {speedup:.2f}x). "
        f"load average after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; "
        f"total {time.perf_counter() - t_start:.0f} s"
    )
    prof = profile(args, args.profile) if args.profile else ""
    if prof:
        print(prof)
    if args.json:
        out = {
            "args": vars(args),
            "torch": torch.__version__,
            "cores": os.cpu_count(),
            "loadavg_before": load0,
            "loadavg_after": load1,
            "env_rates_fps": samples,
            "runs": runs,
            "ratios": ratios,
            "fair_ratios": fair_ratios,
            "ratios_per_sb3_threads": per_threads,
            "speedup": speedup,
            "fair_speedup": fair_speedup,
            "fast_ratios": fast_ratios,
            "config": dataclasses.asdict(rl_config(args)),
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=str)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
