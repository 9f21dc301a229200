"""Peak resident memory of stage 5 with screens in the replay against with features.

Runs ``rl()`` (arm ``random``, the quickstart-free defaults: memory of ``--memory`` frames)
once per ``--frozen-layers`` value, each in a fresh process, for ``--memory + 550`` frames, so
the memory is full and then overwritten, learning from frame ``--memory - 500`` at one update
per 4 frames. The figure is the child's peak RSS (``ru_maxrss``), the replay memory's own
allocation (``nbytes`` of every stream) beside it. RSS does not depend on the machine's load,
so this may run beside other work.

Examples:
    python tools/bench_stage_memory.py
    python tools/bench_stage_memory.py --frozen-layers 0 2 4 --json results/bench/stage_memory.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import sys
import tempfile


def _child(k: int, memory: int, queue) -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    import torch

    from steer_torchrl.models import PaperCNN
    from steer_torchrl.rl import RLConfig, rl
    from steer_torchrl.rl import loop as loop_module

    seen = {}
    real = loop_module.StreamReplay

    def spy(*args, **kwargs):  # the memory the loop builds, to read its size after
        seen["memory"] = real(*args, **kwargs)
        return seen["memory"]

    loop_module.StreamReplay = spy
    frames = memory + 550
    cfg = RLConfig(arm="random", frames=frames, epoch_frames=frames, checkpoint_frames=frames,
                   memory_frames=memory, learning_starts=memory - 500, frozen_layers=k,
                   conv_dtype="float32")  # fmt: skip
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as out:
        rl(cfg, out, reward=PaperCNN(head="reward"), progress=False)
    nbytes = sum(s.nbytes for s in seen["memory"].streams)
    queue.put({"frozen_layers": k, "replay_mb": round(nbytes / 1e6, 1),
               "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, 1)})  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frozen-layers", type=int, nargs="+", default=[0, 4])
    parser.add_argument("--memory", type=int, default=5000, help="rl.memory_frames")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    out = []
    for k in args.frozen_layers:
        queue = ctx.Queue()
        proc = ctx.Process(target=_child, args=(k, args.memory, queue))
        proc.start()
        out.append(queue.get())
        proc.join()
        print(json.dumps(out[-1]), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"memory_frames": args.memory, "runs": out}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
