#!/usr/bin/env bash
# The GPU check of the frozen-trunk fast path, at most ~10 minutes on one GPU:
# 1. the device=cuda tests; 2. stage 5's frames per second, frozen_layers 0 and 4, at 8 and 16
# collector workers (multiprocess: the learner, its batched R and Q on the GPU; the envs on
# the CPUs). Run it from the repository root on a machine with a GPU, e.g. via the device tool:
#   bash tools/gpu_check.sh 2>&1 | tee gpu_check.log
# Prints one line per setting: frames, seconds, frames per second (whole run, set-up included).
set -euo pipefail
export SDL_VIDEODRIVER=offscreen
python -m pip install --quiet -e ".[dev]" >/dev/null 2>&1 || true
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
python -m pytest -q -x tests/test_devices.py tests/test_rl_frozen.py -k "gpu or cuda or device"
python - <<'PY'
import os, tempfile, time
import torch
from steer_torchrl.models import PaperCNN
from steer_torchrl.rl import RLConfig, rl
from steer_torchrl.rl.collectors import CollectorConfig

assert torch.cuda.is_available(), "no GPU here"
print("gpu:", torch.cuda.get_device_name(0), "cpus:", os.cpu_count())
for workers in (8, 16):
    for k in (0, 4):
        frames = 6400  # a multiple of both batches (50 frames a worker)
        cfg = RLConfig(arm="random", frames=frames, epoch_frames=frames, checkpoint_frames=frames,
                       policy_eval_frames=frames, frames_per_batch=50 * workers, learning_starts=1600,
                       frozen_layers=k, device="cuda", conv_dtype="float32",
                       collector=CollectorConfig("multiprocess", num_collectors=workers))
        torch.manual_seed(0)
        with tempfile.TemporaryDirectory() as out:
            t = time.perf_counter()
            rl(cfg, out, reward=PaperCNN(head="reward"), progress=False)
            s = time.perf_counter() - t
        print(f"workers {workers:2d} frozen_layers {k}: {frames} frames in {s:.1f} s, {frames / s:.1f} fps")
PY
