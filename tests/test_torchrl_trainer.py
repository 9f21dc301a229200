"""Stage 5 on TorchRL's DQNTrainer, from examples/torchrl_trainer's YAML."""

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import random_nets
from omegaconf import OmegaConf

from steer_torchrl.artifacts import load_network
from steer_torchrl.rl import epoch_row

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchrl_trainer"

# Three 8-frame batches (epochs), 2 updates each (one per 4 frames, as the YAML's 40 and 10),
# the first batch in policy evaluation. S alone never takes over (threshold -2): whoever
# drives is the policy-evaluation phase's doing.
TINY = [
    "stage5.frames=24",
    "stage5.epoch_frames=8",
    "stage5.policy_eval_frames=8",
    "collector.frames_per_batch=8",
    "trainer.optim_steps_per_batch=2",
    "replay_buffer.batch_size=4",
    "target_net_updater.value_network_update_interval=3",
    "safety_arbiter.threshold=-2.0",
    "trainer.progress_bar=false",
    "trainer.log_interval=0",
]


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    """Random P, R, S artifacts, as tests/test_rl.py's."""
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)


def test_the_yaml_holds_the_papers_settings():
    cfg = OmegaConf.load(EXAMPLE / "config.yaml")
    trainer, collector = cfg.trainer, cfg.collector
    assert collector.frames_per_batch == 4 * trainer.optim_steps_per_batch  # 1 update / 4 frames
    assert trainer.clip_grad_norm is False and trainer.clip_norm is None  # no clipping at all
    assert trainer.eps_init == trainer.eps_end == 0.05 and cfg.loss.gamma == 0.9
    assert cfg.loss.double_dqn and cfg.replay_buffer.capacity == 5000
    assert cfg.optimizer.lr == 1e-4 and cfg.optimizer.eps == 1e-8  # torch's Adam, as stage 5
    assert collector.init_random_frames == 0  # frames before it would never reach the replay


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_the_example_trains_an_arm_through_dqntrainer(nets, tmp_path):
    paths = [f"paths.{k}={v}" for k, v in nets.items()]
    env = {**os.environ, "SDL_VIDEODRIVER": "offscreen", "HYDRA_FULL_ERROR": "1"}
    res = subprocess.run(
        [sys.executable, str(EXAMPLE / "train.py"), *paths, *TINY, f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _rows(tmp_path / "metrics.csv")
    assert list(rows[0]) == list(epoch_row({}, 0, 0, 0))  # our stage 5's columns, in order
    assert [int(r["frames"]) for r in rows] == [8, 16, 24]
    assert [int(r["updates"]) for r in rows] == [2, 4, 6]
    assert [float(r["policy_evaluation_fraction"]) for r in rows] == [1.0, 0.0, 0.0]
    takeover = [float(r["takeover_fraction"]) for r in rows]
    # P drove the phase through the arbiter, then Q (the decision at the switch was stored
    # with the state, before it: still P's)
    assert takeover[0] == 1.0 and takeover[1] <= 1 / 8 and takeover[2] == 0.0
    for r in rows:
        assert -1 <= float(r["avg_reward"]) <= 1 and math.isfinite(float(r["avg_action_value"]))
        assert float(r["td_loss"]) >= 0 and 0 <= float(r["lane_fraction"]) <= 1
    q, art = load_network(tmp_path / "q.pt", head="q")
    assert art["extra"] == {"arm": "il_safety", "frames": 24, "trainer": "torchrl.DQNTrainer"}
    p, _ = load_network(nets["policy"], head="policy")
    # IL-initialised, frozen during the phase, then all of Q learned
    assert not torch.equal(q.features.conv1.weight, p.features.conv1.weight)
    assert (q.features.conv1.weight - p.features.conv1.weight).abs().max() < 1e-2
    scalars = tmp_path / "torchrl_logs" / "stage5_dqn_trainer" / "scalars"
    for name in ("r_training", "r_total", "loss", "avg_reward", "takeover_fraction"):
        assert (scalars / f"{name}.csv").stat().st_size > 0, name  # TorchRL's logger has both
    assert (tmp_path / "rl_curves.png").stat().st_size > 1000
