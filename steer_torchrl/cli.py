"""The ``steer-torchrl`` command line: the user's workflow, one subcommand per step.

Errors a user can fix (a bad file, an unknown name) print one line and exit with code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # pygame-ce: "dummy" renders black frames


class UserError(Exception):
    """An error the user can fix; the CLI prints its one-line message and exits with 2."""


def _cmd_tracks(args: argparse.Namespace) -> int:
    from steer_torchrl.game import TRACK_SPECS

    for name, spec in TRACK_SPECS.items():
        print(f"{name:<12} {spec.n_lanes} lanes  {spec.description}")
    return 0


def _cmd_drive(args: argparse.Namespace) -> int:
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="steer-torchrl",
        description="Teach a vision-only agent to steer from human supervision "
        "(Hilleli & El-Yaniv), with TorchRL.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except (UserError, KeyError, FileNotFoundError, ValueError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
        print(f"steer-torchrl {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"steer-torchrl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
