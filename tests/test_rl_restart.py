"""rl.restart: how a restart (stuck, wrong way) enters double DQN's TD target."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from steer_torchrl.envs import EnvConfig
from steer_torchrl.game import GameConfig
from steer_torchrl.models import PaperCNN
from steer_torchrl.rl import RLConfig, make_learner, make_rl_env, restart_penalty
from steer_torchrl.transforms.restart_detector import RESTART_WRONG_WAY

GAMMA = 0.9


def _restart_transition(terminated: bool) -> TensorDict:
    """One transition whose next state is a restart (done), R(s) = -0.5."""
    torch.manual_seed(0)
    return TensorDict(
        {
            "observation": torch.rand(1, 6, 144, 192),
            "action": torch.tensor([[0, 1, 0]]),
            "next": {
                "observation": torch.rand(1, 6, 144, 192),
                "reward": torch.tensor([[-0.5]]),
                "done": torch.tensor([[True]]),
                "terminated": torch.tensor([[terminated]]),
                "truncated": torch.tensor([[not terminated]]),
            },
        },
        batch_size=[1],
    )


@pytest.mark.parametrize("mode", ["truncate", "terminal", "penalty"])
def test_each_restart_mode_gives_its_td_target(mode):
    torch.manual_seed(1)
    q = PaperCNN(head="q", dropout=0.0)
    _, loss_fn, _, _ = make_learner(RLConfig(gamma=GAMMA, restart=mode), q)
    td = _restart_transition(terminated=mode != "truncate")  # what the env marks in this mode
    if mode == "penalty":
        restart_penalty(td, GAMMA)
    target = loss_fn.value_estimator.value_estimate(
        td.clone(), target_params=loss_fn.target_value_network_params
    ).item()
    with torch.no_grad():  # double DQN: theta picks a', theta~ (a copy of theta here) values it
        nxt = q(td["next", "observation"])
        bootstrap = nxt[0, nxt[0].argmax()].item()
    expected = {
        "truncate": -0.5 + GAMMA * bootstrap,  # bootstraps from s'
        "terminal": -0.5,  # the return ends: worth more than driving on at R < 0
        "penalty": -0.5 + GAMMA * (-1 / (1 - GAMMA)),  # r - 9 at gamma 0.9
    }[mode]
    assert target == pytest.approx(expected, abs=1e-5)
    assert mode != "truncate" or abs(bootstrap) > 1e-4  # the bootstrap term is really there


@pytest.mark.parametrize("mode", ["truncate", "terminal"])
def test_the_env_truncates_or_terminates_at_a_restart(mode):
    # Turned around at the start: the WRONG WAY banner shows and the detector restarts.
    game = GameConfig(start_heading_deg=180, random_start=False, start_lane=1)
    env = make_rl_env(RLConfig(restart=mode, env=EnvConfig(game=game), frames_per_batch=1))
    env.set_seed(0)
    roll = env.rollout(40, break_when_any_done=True)
    nxt = roll["next"]
    assert nxt["restart_reason"][-1].item() == RESTART_WRONG_WAY and nxt["done"][-1].item()
    assert nxt["terminated"][-1].item() == (mode == "terminal")
    assert nxt["truncated"][-1].item() == (mode == "truncate")
    assert not nxt["done"][:-1].any()


def test_an_unknown_restart_mode_is_refused():
    with pytest.raises(ValueError, match="rl.restart must be one of"):
        RLConfig(restart="crash")
