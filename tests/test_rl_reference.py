"""Stage 5's behaviour, pinned: a fixed-seed short run writes the reference ``metrics.csv``.

The quickstart's ``rl`` settings for one arm (IL + Safety: P, S, the margin, policy evaluation
and the hand-off all run), 400 frames in epochs of 100, one thread, float32 convolutions, on
seeded random P, R and S. A refactoring must reproduce the reference to float tolerance (the
wall-time column excluded). A change of behaviour on purpose regenerates it in the same commit,
saying why in the commit message:

    STEER_TORCHRL_UPDATE_REFERENCE=1 python -m pytest tests/test_rl_reference.py

Float32 kernels differ slightly between CPUs; a key pressed at a near-tie can then differ and
the trajectories part. Where that happens on a new machine the failure names the first row and
column that differ.
"""

import csv
import math
import os
from pathlib import Path

from steer_torchrl.pipeline import load_recipe, rl_config
from steer_torchrl.rl import rl
from tests.conftest import random_nets

REFERENCE = Path(__file__).parent / "data" / "rl_reference_metrics.csv"
WALL_TIME = {"seconds_per_frame"}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_a_fixed_seed_run_writes_the_reference_metrics(tmp_path):
    nets = random_nets(tmp_path, threshold=0.05)
    cfg = load_recipe("quickstart", ["rl.conv_dtype=float32"])
    run = rl_config(cfg, "il_safety", seed=0, epoch_frames=100, threads=1)
    rl(run, tmp_path / "rl", **nets, progress=False)
    got = _rows(tmp_path / "rl" / "metrics.csv")
    if os.environ.get("STEER_TORCHRL_UPDATE_REFERENCE"):
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text((tmp_path / "rl" / "metrics.csv").read_text())
    want = _rows(REFERENCE)
    assert len(got) == len(want) == 4
    assert list(got[0]) == list(want[0])  # the same columns, in the same order
    for i, (g, w) in enumerate(zip(got, want)):
        for key in w:
            if key in WALL_TIME:
                continue
            a, b = float(g[key]), float(w[key])
            same = (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-5,
                                                                     abs_tol=1e-6)  # fmt: skip
            assert same, f"row {i} ({w['frames']} frames), {key}: {a} != reference {b}"
