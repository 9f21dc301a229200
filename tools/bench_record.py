"""Benchmark: what recording to MCAP costs a session, against the same session not recording.

Both variants run the real session loop (``steer_torchrl.record.record``: make_env with
CruiseControl and RestartDetector, the scripted demonstrator), one writing the recording
(``out=path``), one a dry run (``out=None``), interleaved ``--repeats`` times. Reports the
median frames per second of each, the ratio (goal: recording keeps at least 90%), and the
bytes per 1000 samples of the files written.

Usage:
    python tools/bench_record.py --frames 1000 --repeats 5 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import torch  # noqa: E402

from steer_torchrl.record import record  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=1000, help="samples per session")
    parser.add_argument("--repeats", type=int, default=5, help="sessions per variant (median)")
    parser.add_argument("--kind", default="demos", choices=["demos", "reward-labels", "safety"])
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bare, rec, sizes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            bare.append(record(args.kind, None, frames=args.frames, seed=i, progress=False)["fps"])
            path = os.path.join(tmp, f"{i}.mcap")
            rec.append(record(args.kind, path, frames=args.frames, seed=i, progress=False)["fps"])
            sizes.append(os.path.getsize(path) / args.frames * 1000)
    mb, mr = statistics.median(bare), statistics.median(rec)
    print(f"session without recording: {mb:8.1f} frames/s (median of {args.repeats})")
    print(f"session recording MCAP:    {mr:8.1f} frames/s")
    print(f"ratio recording / bare:    {mr / mb:8.3f}   (goal >= 0.90)")
    print(f"bytes per 1000 samples:    {statistics.median(sizes) / 1e6:8.2f} MB")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"bare_fps": bare, "record_fps": rec, "bytes_per_1000": sizes, "ratio": mr / mb},
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
