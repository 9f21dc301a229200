"""``python -m steer_torchrl.rl --out DIR --reward R.pt ...``: stage 5 alone, from artifacts."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any

from steer_torchrl.envs import EnvConfig
from steer_torchrl.errors import RunStopped, sigterm_as_interrupt
from steer_torchrl.models.cnn import CONV_DTYPES
from steer_torchrl.rl.collectors import BACKENDS, CollectorConfig
from steer_torchrl.rl.config import ARMS, RESTART_MODES, RLConfig
from steer_torchrl.rl.loop import rl


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """``python -m steer_torchrl.rl --out DIR --reward R.pt ...`` (``--help`` lists all)."""
    parser = argparse.ArgumentParser(
        prog="python -m steer_torchrl.rl",
        description="Stage 5: double DQN on the learned reward (rerun the command to resume).",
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
    for f in dataclasses.fields(RLConfig):
        if f.name not in ("env", "collector"):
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
    args = vars(parser.parse_args(argv))
    env = EnvConfig()
    env.game.track = args.pop("track")
    collector = CollectorConfig(args.pop("collector"), args.pop("num_collectors"))
    fields = {f.name for f in dataclasses.fields(RLConfig)}
    try:
        cfg = RLConfig(
            env=env, collector=collector, **{k: v for k, v in args.items() if k in fields}
        )
    except ValueError as err:  # one line, exit 2, as argparse's own errors
        parser.error(str(err))
    try:  # SIGTERM unwinds as Ctrl-C does: the workers shut down, one line says where to resume
        with sigterm_as_interrupt():
            nets = (args["policy"], args["reward"], args["safety"])
            result = rl(cfg, args["out"], *nets, not args["no_progress"])
    except RunStopped as err:  # a dead worker, Ctrl-C or SIGTERM: one line, where to resume
        print(f"{parser.prog}: {err}", file=sys.stderr)
        raise SystemExit(err.exit_code) from None
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
    return result


if __name__ == "__main__":
    main()
