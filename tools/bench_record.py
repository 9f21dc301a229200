"""Benchmark: what recording to MCAP costs a session, against the same session not recording.

Both variants run the real session loop (``steer_torchrl.session.record``: make_env with
CruiseControl and RestartDetector, the scripted demonstrator), one writing the recording
(``out=path``), one a dry run (``out=None``), interleaved ``--repeats`` times. Reports the
median frames per second of each, the ratio (goal: recording keeps at least 90%), and the
bytes per 1000 samples of the files written. ``--background`` compares where the Recorder
writes (its ``background`` argument; ``default``: what the Recorder picks), all interleaved.

Usage:
    python tools/bench_record.py --frames 1000 --repeats 5 [--json out.json]
    python tools/bench_record.py --frames 600 --repeats 5 --background process,inline
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import tempfile

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says

import torch  # noqa: E402

import steer_torchrl.session as session  # noqa: E402
from steer_torchrl.data import Recorder  # noqa: E402
from steer_torchrl.data.recording.recorder import default_background  # noqa: E402
from steer_torchrl.session import record  # noqa: E402

MODES = ("default", "process", "inline")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=1000, help="samples per session")
    parser.add_argument("--repeats", type=int, default=5, help="sessions per variant (median)")
    parser.add_argument("--kind", default="demos", choices=["demos", "reward-labels", "safety"])
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument(
        "--background",
        default="default",
        help=f"comma-separated Recorder background modes to compare, of {', '.join(MODES)}",
    )
    args = parser.parse_args()
    modes = args.background.split(",")
    if not set(modes) <= set(MODES):
        parser.error(f"--background: choose among {', '.join(MODES)}")
    torch.set_num_threads(1)
    bare: list[float] = []
    rec: dict[str, list[float]] = {m: [] for m in modes}
    sizes: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            bare.append(record(args.kind, None, frames=args.frames, seed=i, progress=False)["fps"])
            for mode in modes:
                session.Recorder = (
                    Recorder if mode == "default" else functools.partial(Recorder, background=mode)
                )
                path = os.path.join(tmp, f"{i}-{mode}.mcap")
                out = record(args.kind, path, frames=args.frames, seed=i, progress=False)
                rec[mode].append(out["fps"])
                sizes.append(os.path.getsize(path) / args.frames * 1000)
    session.Recorder = Recorder
    mb = statistics.median(bare)
    ratios = {m: statistics.median(v) / mb for m, v in rec.items()}
    tag = {m: "" if modes == ["default"] else f" ({m})" for m in modes}
    print(f"{'session without recording:':36s}{mb:8.1f} frames/s (median of {args.repeats})")
    for m in modes:
        label = f"session recording MCAP{tag[m]}:"
        print(f"{label:36s}{statistics.median(rec[m]):8.1f} frames/s")
    for m in modes:
        print(f"{f'ratio recording{tag[m]} / bare:':36s}{ratios[m]:8.3f}   (goal >= 0.90)")
    for m in modes:  # each recording session against the bare one run just before it
        paired = sorted(r / b for r, b in zip(rec[m], bare, strict=True))
        print(
            f"{f'  paired ratios{tag[m]}:':36s}{statistics.median(paired):8.3f}   median"
            f" (range {paired[0]:.3f}-{paired[-1]:.3f})"
        )
    print(f"{'load average (1 min) at the end:':36s}{os.getloadavg()[0]:8.2f}")
    print(f"{'Recorder default background:':36s}{default_background():>8s}")
    print(f"{'bytes per 1000 samples:':36s}{statistics.median(sizes) / 1e6:8.2f} MB")
    if args.json:
        figures = {"bare_fps": bare, "bytes_per_1000": sizes}
        if modes == ["default"]:
            figures |= {"record_fps": rec["default"], "ratio": ratios["default"]}
        else:
            figures |= {"record_fps": rec, "ratio": ratios}
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)


if __name__ == "__main__":
    main()
