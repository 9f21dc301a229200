"""rl.pe_target: policy evaluation's TD target (max = double DQN, sarsa, expected under P)."""

import pytest
import torch
from conftest import random_nets
from tensordict import TensorDict

from steer_torchrl.models import PaperCNN
from steer_torchrl.rl import RLConfig, make_learner, rl
from steer_torchrl.rl.loss import PE_POLICY_KEY, pe_policy

GAMMA = 0.9


def _transitions():
    """Four hand-built transitions: s, a, r, s', the key logged at s' (none on the last)."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (4, 6, 144, 192), dtype=torch.uint8, generator=g)
    nxt = torch.randint(0, 256, (4, 6, 144, 192), dtype=torch.uint8, generator=g)
    eye = torch.eye(3, dtype=torch.long)
    return TensorDict(
        {
            "observation": obs,
            "action": eye[[0, 1, 2, 0]],
            "index": torch.arange(4),
            "next": {
                "observation": nxt,
                "reward": torch.tensor([[-0.5], [0.2], [1.0], [-1.0]]),
                "done": torch.zeros(4, 1, dtype=torch.bool),
                "terminated": torch.zeros(4, 1, dtype=torch.bool),
                "logged_action": eye[[2, 2, 1, 0]] * torch.tensor([[1], [1], [1], [0]]),
                "logged": torch.tensor([[True], [True], [True], [False]]),
            },
        },
        batch_size=[4],
    )


@pytest.mark.parametrize("target", ["max", "sarsa", "expected"])
def test_each_target_on_hand_built_transitions(target):
    torch.manual_seed(1)
    q, p = PaperCNN(head="q", dropout=0.0), PaperCNN(head="policy", dropout=0.0).eval()
    _, loss_fn, _, _ = make_learner(RLConfig(gamma=GAMMA), q)
    with torch.no_grad():  # perturb theta~ away from theta, so max's argmax is the online net's
        for t in loss_fn.target_value_network_params.values(True, True):
            t.add_(0.05 * torch.randn_like(t))
    td = _transitions()
    with torch.no_grad():
        q_s = q(td["observation"])
        with loss_fn.target_value_network_params.to_module(loss_fn.value_network):
            q_next_target = loss_fn.value_network(td["next"].clone())["action_value"]
        p_next = torch.softmax(p(td["next", "observation"]), -1)
        online_next = q(td["next", "observation"])
    if target == "max":  # double DQN: theta picks a', theta~ values it
        a_next = torch.nn.functional.one_hot(online_next.argmax(-1), 3).float()
    elif target == "sarsa":  # the logged key; P's greedy one on the last, where none was logged
        a_next = td["next", "logged_action"].float()
        a_next[3] = torch.nn.functional.one_hot(p_next[3].argmax(), 3).float()
    else:
        a_next = p_next
    want_target = td["next", "reward"].squeeze(-1) + GAMMA * (q_next_target * a_next).sum(-1)
    want = ((q_s * td["action"]).sum(-1) - want_target).pow(2).mean()
    policy = pe_policy(td, target, lambda s: p(s["next", "observation"]))
    if policy is not None:
        td.set(PE_POLICY_KEY, policy)
    got = loss_fn(td)["loss"]
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6), (target, got, want)


def test_targets_differ_so_the_test_above_can_fail():
    torch.manual_seed(2)
    p = PaperCNN(head="policy", dropout=0.0).eval()
    td = _transitions()
    sarsa = pe_policy(td, "sarsa", lambda s: p(s["next", "observation"]))
    expected = pe_policy(td, "expected", lambda s: p(s["next", "observation"]))
    assert not torch.allclose(sarsa, expected)
    with pytest.raises(ValueError, match="pe_target"):
        RLConfig(pe_target="mean")


@pytest.mark.parametrize(("target", "k"), [("sarsa", 0), ("expected", 4)])
def test_the_stage_runs_policy_evaluation_with_each_target(target, k, tmp_path_factory):
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)
    tiny = dict(frames=30, epoch_frames=10, frames_per_batch=10, checkpoint_frames=10,
                policy_eval_frames=20, batch_size=4, learning_starts=10, utd=0.5,
                target_update_interval=5)  # fmt: skip
    out = tmp_path_factory.mktemp("run")
    res = rl(RLConfig(arm="il", pe_target=target, frozen_layers=k, **tiny), out, **nets,
             progress=False)  # fmt: skip
    assert res["updates"] > 0 and res["td_loss"] >= 0


def test_policy_evaluation_takes_its_own_updates_per_frame(tmp_path_factory):
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)
    tiny = dict(frames=40, epoch_frames=20, frames_per_batch=10, checkpoint_frames=20,
                policy_eval_frames=20, batch_size=4, learning_starts=10, utd=0.5,
                target_update_interval=5)  # fmt: skip
    updates = {}
    for pe_utd in (None, 2.0):
        out = tmp_path_factory.mktemp("run")
        res = rl(RLConfig(arm="il", pe_utd=pe_utd, **tiny), out, **nets, progress=False)
        updates[pe_utd] = [row["updates"] for row in res["rows"]]
    # cumulative updates: PE's 20 frames at pe_utd (the credit from frame 0 is spent once
    # learning starts at 10), then 20 frames at utd 0.5
    assert updates[None] == [10, 20] and updates[2.0] == [40, 50]
