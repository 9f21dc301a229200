"""The ``steer-torchrl`` command line: the user's workflow, one subcommand per step.

Errors a user can fix (a bad file, an unknown name: a :class:`~steer_torchrl.errors.UserError`)
print one line and exit with code 2. A failed write (a full disk, an unwritable ``--out``)
prints one line and exits with 1. A run stopped by a dead collector worker (exit 1), Ctrl-C
(130) or SIGTERM (143) prints one line: where its checkpoint is, and that the same command
resumes it. Anything else is a bug in steer-torchrl: one line saying so, exit 1, and
``--debug`` shows its traceback.

The SDL video driver is chosen where a window opens (:mod:`steer_torchrl.display`): a real
one for ``--instructor keyboard`` on a desktop, an error without a display.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

from steer_torchrl import __version__
from steer_torchrl.display import use_video_driver
from steer_torchrl.errors import RunStopped, Terminated, UserError, sigterm_as_interrupt
from steer_torchrl.instructors.kinds import INSTRUCTORS

__all__ = ["UserError", "build_parser", "main"]


def _cmd_tracks(args: argparse.Namespace) -> int:
    from steer_torchrl.game import TRACK_SPECS

    for name, spec in TRACK_SPECS.items():
        print(f"{name:<12} {spec.n_lanes} lanes  {spec.description}")
    return 0


def _check_track(name: str) -> None:
    from steer_torchrl.game import TRACK_SPECS

    if name not in TRACK_SPECS:
        raise UserError(f"unknown track {name!r}; choose one of {sorted(TRACK_SPECS)}")


def _cmd_drive(args: argparse.Namespace) -> int:
    _check_track(args.track)
    if args.lane != "racing" and not args.lane.isdigit():
        raise UserError(
            f"--lane must be a lane number from the right (0, 1, ...) or 'racing', got {args.lane!r}"
        )
    from steer_torchrl.drive import drive

    summary = drive(
        track=args.track,
        seconds=args.seconds,
        lane=None if args.lane == "racing" else int(args.lane),
        seed=args.seed,
        out=args.out,
        progress=not args.quiet,
    )
    for k, v in summary.items():
        print(f"{k}: {v}")
    return 0


def _load_driving_policy(path: str):
    """A policy that can drive, from a ``policy.pt`` (P) or any ``q.pt`` (greedy on Q)."""
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.models import make_policy_module, make_qvalue_module

    net, _ = load_network(path, what="policy or Q network")
    head = net.cfg.head.value if hasattr(net.cfg.head, "value") else str(net.cfg.head)
    if head == "policy":
        return make_policy_module(net)
    if head == "q":
        return make_qvalue_module(net)
    raise UserError(f"{path}: a {head} network cannot drive; give a policy.pt or a q.pt")


def _cmd_record(args: argparse.Namespace) -> int:
    from steer_torchrl.instructors.kinds import by_a_person

    keyboard = by_a_person(args.instructor)
    driver = use_video_driver(window=keyboard)  # before pygame loads; no display: one line
    if args.frames < 1:
        raise UserError("--frames must be at least 1")
    if args.kind == "corrections" and args.policy is None:
        raise UserError("record corrections needs --policy PATH (the policy.pt that drives)")
    if args.kind == "corrections" and keyboard:
        raise UserError(
            "record corrections takes the scripted instructor's keys; drop --instructor"
        )
    if args.policy is not None and args.kind in ("demos", "safety"):
        raise UserError(
            f"record {args.kind}: the instructor drives; --policy is for reward-labels and "
            "corrections"
        )
    _check_track(args.track)
    from steer_torchrl.session import record

    policy = None if args.policy is None else _load_driving_policy(args.policy)
    instructor = None
    if keyboard:
        from steer_torchrl.instructors import ScriptedDriver
        from steer_torchrl.instructors.keyboard import KeyboardInstructor

        if driver in ("offscreen", "dummy"):
            print(
                f"note: SDL_VIDEODRIVER={driver}: the keyboard window is not shown", file=sys.stderr
            )
        mode = {"demos": "drive", "reward-labels": "label", "safety": "safety"}[args.kind]
        watched = policy
        if mode == "label" and watched is None:  # the scripted driver, on a wandering line
            watched = ScriptedDriver(track=args.track, seed=args.seed)
        instructor = KeyboardInstructor(mode=mode, policy=watched, frames=args.frames)
    try:
        info = record(
            args.kind,
            args.out,
            track=args.track,
            frames=args.frames,
            seed=args.seed,
            instructor=instructor,
            policy=policy,
            progress=not args.quiet,
        )
    finally:
        if instructor is not None:
            instructor.close()
    _print_summary(info)
    return 0


def _print_summary(info: dict) -> None:
    labels = info["labels"]
    print(f"file:        {info.get('path', '')}")
    print(f"kind:        {info['kind']}   instructor: {info.get('instructor', '')}")
    print(
        f"samples:     {info['samples']}   duration: {info['duration_s']:.1f} s   episodes: {info['episodes']}"
    )
    print(
        f"tracks:      {', '.join(info['tracks'])}   frame: {info['frame_size'][0]}x{info['frame_size'][1]}"
    )
    if labels["pos"] + labels["neg"]:
        print(
            f"labels:      +1: {labels['pos']}  -1: {labels['neg']}  "
            f"(+1 fraction {labels['fraction_pos']:.3f}, labelled {labels['fraction_labelled']:.3f})"
        )
    else:
        print("labels:      none")
    if info.get("truncated"):
        print("truncated:   yes (the recorder was killed); read up to its last complete chunk")
    print("channels:")
    for ch in info["channels"]:
        print(f"  {ch['topic']:<16} {ch['schema']:<36} {ch['messages']} messages")


def _cmd_inspect(args: argparse.Namespace) -> int:
    from steer_torchrl.data import summarize

    for path in args.files:
        info = summarize(path)
        info.setdefault("path", path)
        _print_summary(info)
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from steer_torchrl.pipeline import builtin_recipe_dirs, list_recipes, recipe_paths

    paths = recipe_paths(args.recipes)
    for name, desc in list_recipes(args.recipes).items():
        where = "" if paths[name].parent == builtin_recipe_dirs()[0] else f"  [{paths[name]}]"
        print(f"{name:<14} {desc}{where}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from omegaconf import OmegaConf

    from steer_torchrl.pipeline import graph, load_recipe, run_dir_of

    cfg = load_recipe(args.recipe, args.overrides, args.recipes)
    print(OmegaConf.to_yaml(cfg), end="")
    print(f"# run directory: {run_dir_of(cfg)}")
    print("# stage graph:")
    for node in graph(cfg):
        needs = ", ".join(node.needs) or "-"
        print(f"#   {node.name:<24} needs {needs:<40} makes {', '.join(node.sdef.outputs) or '-'}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from steer_torchrl.pipeline import load_recipe, run_dir_of, run_recipe
    from steer_torchrl.pipeline.sweep import collect_results, grid, sweep

    if args.jobs != 1 and not args.multirun:
        raise UserError("--jobs runs a sweep's points side by side: add -m and a swept key")
    if args.multirun:
        points = sweep(
            args.recipe, args.overrides, from_stage=args.from_stage, progress=not args.quiet,
            recipe_dirs=args.recipes, results=args.results, jobs=args.jobs,
        )  # fmt: skip
        ran = sum(v["status"] == "ran" for summary in points.values() for v in summary.values())
        n = len(points) - ("shared" in points)
        where = run_dir_of(load_recipe(args.recipe, grid(args.overrides)[0], args.recipes))
        print(f"done: {n} point(s), {ran} stage run(s); points in {where / 'sweep'}/")
        return 0
    summary = run_recipe(
        args.recipe,
        args.overrides,
        from_stage=args.from_stage,
        progress=not args.quiet,
        recipe_dirs=args.recipes,
    )
    cfg = load_recipe(args.recipe, args.overrides, args.recipes)
    run_dir = run_dir_of(cfg)
    if args.results is not None:
        collect_results(run_dir, cfg, [], args.results)
    ran = sum(1 for v in summary.values() if v["status"] == "ran")
    print(f"done: {ran} stage(s) ran, {len(summary) - ran} up to date; results in {run_dir}/")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from steer_torchrl.pipeline import write_report

    path = write_report(args.run_dir, video_steps=args.video_steps)
    print(f"report: {path}")
    return 0


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_resources(text: str) -> dict:
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(
            f"""expected JSON such as '{{"collector_node": 1}}', got {text!r} ({err})"""
        ) from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(
            f"""expected a JSON object such as '{{"collector_node": 1}}', got {text!r}"""
        )
    return value


def rl_parser() -> argparse.ArgumentParser:
    """``steer-torchrl rl``'s options: one per :class:`~steer_torchrl.rl.RLConfig` field (its
    default, its choices), the artifacts, the track and the collector."""
    import dataclasses

    from steer_torchrl.envs import EnvConfig
    from steer_torchrl.models.cnn import CONV_DTYPES
    from steer_torchrl.rl.collectors import BACKENDS
    from steer_torchrl.rl.config import ARMS, RESTART_MODES, RLConfig

    parser = argparse.ArgumentParser(
        prog="steer-torchrl rl",
        description="Stage 5 alone, from artifacts: double DQN on the learned reward (rerun "
        "the command to resume). Prints the run's summary as one JSON line.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", required=True, help="run directory (rerun to resume)")
    for name in ("policy", "reward", "safety"):
        parser.add_argument(f"--{name}", help=f"{name}.pt from its stage")
    parser.add_argument("--track", default=EnvConfig().game.track, help="game track")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--collector", default="sync", choices=BACKENDS, help="who steps the env (collectors)"
    )
    parser.add_argument("--num-collectors", type=int, default=1, help="collector workers")
    parser.add_argument(
        "--ray-address",
        default=None,
        help="--collector ray: collector.ray_address (local, auto, HOST:6379, ray://HOST:10001; "
        "unset: RAY_ADDRESS, else the cluster last started here, else a new local instance)",
    )
    parser.add_argument(
        "--ray-worker-resources",
        type=_parse_resources,
        default={},
        help="--collector ray: collector.ray_worker_resources, Ray custom resources each actor "
        """reserves, as JSON: '{"collector_node": 1}' puts the actors on the nodes started """
        """with ray start --resources='{"collector_node": N}'""",
    )
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    parser.add_argument("--hook", action="append", default=[], metavar="CLASS",
                        help="a hook of the loop (steer_torchrl.rl.hooks), by class path; "
                        "repeat for more")  # fmt: skip
    for f in dataclasses.fields(RLConfig):
        if f.name not in ("env", "collector", "hooks"):
            kind = type(f.default) if f.default is not None else float
            if kind is bool:  # argparse's bool("false") is True
                kind = _parse_bool
            parser.add_argument(
                f"--{f.name.replace('_', '-')}",
                type=kind,
                default=f.default,
                choices={
                    "arm": ARMS,
                    "conv_dtype": ["auto", *sorted(CONV_DTYPES)],
                    "restart": RESTART_MODES,
                }.get(f.name),
                help="RLConfig." + f.name,
            )
    return parser


def _cmd_rl(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from steer_torchrl.envs import EnvConfig
    from steer_torchrl.rl import RLConfig, rl
    from steer_torchrl.rl.collectors import CollectorConfig

    parser = rl_parser()
    given = vars(parser.parse_args(args.rl_args))
    env = EnvConfig()
    env.game.track = given.pop("track")
    fields = {f.name for f in dataclasses.fields(RLConfig)}
    try:
        collector = CollectorConfig(
            given.pop("collector"),
            given.pop("num_collectors"),
            ray_address=given.pop("ray_address"),
            ray_worker_resources=given.pop("ray_worker_resources"),
        )
        cfg = RLConfig(
            env=env, collector=collector, **{k: v for k, v in given.items() if k in fields},
            hooks=[{"_target_": path} for path in given["hook"]],
        )  # fmt: skip
    except ValueError as err:  # one line, exit 2, as argparse's own errors
        parser.error(str(err))
    result = rl(
        cfg, given["out"], given["policy"], given["reward"], given["safety"],
        not given["no_progress"],
    )  # fmt: skip
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
    return 0


_DEBUG_HELP = "on an internal error, show its traceback"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="steer-torchrl",
        description="Teach a vision-only agent to steer from human supervision "
        "(Hilleli & El-Yaniv), with TorchRL.",
    )
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser(
        "run",
        help="run a recipe by name (stages already done with the same settings are skipped)",
        description="Run a recipe: its stages in order, each writing into <run_dir>/<stage>/. "
        "Hydra overrides change any setting, e.g. `steer-torchrl run quickstart env.game.track=imola "
        "stage.imitation.epochs=8`.",
    )
    p.add_argument("recipe", help="recipe name (see `steer-torchrl list`)")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
    p.add_argument("--from", dest="from_stage", default=None, help="rerun from this stage on")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "-m",
        "--multirun",
        action="store_true",
        help="sweep, as Hydra's --multirun: `-m rl.seed=0,1,2` runs a point per value, in "
        "<run_dir>/sweep/<key=value>/, sharing the stages no swept key reaches",
    )
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        metavar="DIR",
        help="copy stage 5's metrics to DIR/<arm>/seed<k>/ (what tools/table1.py reads)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="with -m: after the shared stages and the first point, run N points side by side, "
        "one process each (a stage-5 point uses about one core)",
    )
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser(
        "report",
        help="write RUN_DIR/report/report.md: the paper's Table 1, curves, frames and a video",
    )
    p.add_argument("run_dir", help="a run directory (e.g. runs/quickstart)")
    p.add_argument("--video-steps", type=int, default=300, help="decisions in the agent's video")
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("list", help="list the recipes and what they do")
    p.set_defaults(func=_cmd_list)
    p = sub.add_parser("show", help="print a recipe's resolved config and stage graph")
    p.add_argument("recipe")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
    p.set_defaults(func=_cmd_show)
    p = sub.add_parser("tracks", help="list the tracks")
    p.set_defaults(func=_cmd_tracks)
    p = sub.add_parser(
        "drive",
        help="watch the scripted instructor drive a track: writes an MP4 and a metrics CSV",
    )
    p.add_argument("--track", default="county", help="track name (see `steer-torchrl tracks`)")
    p.add_argument("--seconds", type=float, default=60.0, help="game time to drive")
    p.add_argument("--lane", default="1", help="lane to hold, from the right, or 'racing'")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/drive", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_drive)
    p = sub.add_parser(
        "record",
        help="record an instructor's session (demos, reward labels or safety labels) to MCAP",
        description="Record a session to MCAP: one sample per decision (10 Hz) with the "
        "screen, the keys, the instructor's label and the truth. See docs/recording-format.md.",
    )
    p.add_argument(
        "kind",
        choices=["demos", "reward-labels", "safety", "corrections"],
        help="what to record (corrections: P drives, the instructor's keys are recorded)",
    )
    p.add_argument(
        "--policy",
        default=None,
        metavar="PATH",
        help="the network that drives: a policy.pt (P) or a q.pt (corrections; reward-labels, "
        "where the default is the scripted driver)",
    )
    p.add_argument("--track", default="county", help="track name (see `steer-torchrl tracks`)")
    p.add_argument("--frames", type=int, default=1000, help="samples to record (10 per second)")
    p.add_argument("--out", required=True, help="the .mcap file to write")
    p.add_argument(
        "--instructor",
        choices=INSTRUCTORS,
        default=INSTRUCTORS[0],
        help="scripted stand-in, or you at the keyboard, in a window: arrows steer (demos, "
        "safety), hold G/B for good/bad (reward-labels) or B while unsafe (safety), P pauses, "
        "Esc ends and keeps the file",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_record)
    p = sub.add_parser(
        "rl",
        add_help=False,  # `steer-torchrl rl --help`: rl_parser's, with every RLConfig field
        help="stage 5 alone, from artifacts: one arm on a policy.pt, reward.pt and safety.pt "
        "(`steer-torchrl rl --help` lists every setting)",
    )
    p.set_defaults(func=_cmd_rl, rl_args=[])
    p = sub.add_parser("inspect", help="describe recordings: samples, duration, channels, labels")
    p.add_argument("files", nargs="+", help=".mcap recordings")
    p.set_defaults(func=_cmd_inspect)
    for name in ("run", "list", "show"):
        sub.choices[name].add_argument(
            "--recipes",
            action="append",
            default=[],
            metavar="DIR",
            help="a directory of your own recipes (and config groups), searched before the "
            "built-in ones; repeatable, and $STEER_TORCHRL_RECIPES adds more",
        )
    for p in sub.choices.values():  # `--debug` after the command too; SUPPRESS keeps the first
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=_DEBUG_HELP)
    return parser


def _is_write_failure(err: BaseException) -> bool:
    """A full disk, an unwritable ``--out``, a recording's writer gone: one line, exit 1.

    Looked up lazily: the CLI imports no torch before a command needs it, and a
    :class:`~steer_torchrl.data.RecordingWriteError` exists only once the recorder ran.
    """
    recorder = sys.modules.get("steer_torchrl.data.recording.recorder")
    return isinstance(err, OSError) or (
        recorder is not None and isinstance(err, recorder.RecordingWriteError)
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    # `rl`'s own options (rl_parser) are not the main parser's: all after `rl` goes to it.
    command = next((i for i, a in enumerate(argv) if not a.startswith("-")), None)
    rl_args = None
    if command is not None and argv[command] == "rl":
        argv, rl_args = argv[: command + 1], argv[command + 1 :]
    # Options may come between the overrides (`run quickstart --quiet seed=1`), as with Hydra:
    # argparse stops a positional list at the first option, so what it leaves are overrides.
    args, rest = parser.parse_known_args(argv)
    if rest:
        bad = rest if not hasattr(args, "overrides") else [r for r in rest if not _is_override(r)]
        if bad:
            parser.error(f"unrecognized arguments: {' '.join(bad)}")  # one line, exit 2
        args.overrides = [*args.overrides, *rest]
    if rl_args is not None:
        args.debug = args.debug or "--debug" in rl_args
        args.rl_args = [a for a in rl_args if a != "--debug"]
    func: Callable | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    # run and rl: SIGTERM unwinds as Ctrl-C does (workers shut down, one line says where to
    # resume)
    stop = sigterm_as_interrupt() if args.command in ("run", "rl") else contextlib.nullcontext()
    try:
        with stop:
            return int(func(args) or 0)
    except UserError as err:
        print(f"steer-torchrl {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except RunStopped as err:  # a dead worker, Ctrl-C or SIGTERM, the run saved: say where
        print(f"steer-torchrl {args.command}: {_one_line(err)}", file=sys.stderr)
        return err.exit_code
    except BrokenPipeError:  # `steer-torchrl show ... | head`: the reader left, as with cat
        with contextlib.suppress(OSError):  # stdout's flush at exit would raise again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt as err:  # outside stage 5's loop (which says where it saved)
        print(f"steer-torchrl {args.command}: interrupted", file=sys.stderr)
        return 143 if isinstance(err, Terminated) else 130
    except Exception as err:
        if _is_write_failure(err):
            keep = (
                "" if isinstance(err, OSError) else "; the file keeps what was recorded before it"
            )
            print(f"steer-torchrl {args.command}: error: {err}{keep}", file=sys.stderr)
            return 1
        if args.debug:
            traceback.print_exc()
        else:
            print(
                f"steer-torchrl {args.command}: internal error ({type(err).__name__}: "
                f"{_one_line(err)}); this is a bug, not your input: rerun with --debug for "
                "the traceback and report it",
                file=sys.stderr,
            )
        return 1


def _is_override(arg: str) -> bool:
    """A Hydra override (``key=value``, ``+key=v``, ``~key``), not an option."""
    return not arg.startswith("-") and ("=" in arg or arg.startswith("~"))


def _one_line(err: BaseException) -> str:
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(text.split())


if __name__ == "__main__":
    sys.exit(main())
