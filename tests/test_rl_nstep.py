"""rl.n_step: n-step transitions in the fast path's memory, and the TD target they make."""

import pytest
import torch
from conftest import TINY_RL, random_nets
from tensordict import TensorDict

from steer_torchrl.models import PaperCNN
from steer_torchrl.rl import RLConfig, make_learner, rl
from steer_torchrl.rl.replay import FeatureReplay

GAMMA = 0.5


def _stream(steps=8, done_at=4):
    """One env's steps: reward t + 1 at step t, the episode ending after step ``done_at``;
    each screen's feature row is filled with its frame's first byte (distinct per screen)."""
    g = torch.Generator().manual_seed(0)
    screens = torch.randperm(200, generator=g)[: steps + 2].to(torch.uint8)
    frames = screens.view(-1, 1, 1, 1).expand(-1, 3, 4, 4).contiguous()
    # episode 1: screens 0..done_at+1 (the last never acted in); episode 2 from the next
    first = torch.cat([torch.arange(done_at + 1), torch.arange(done_at + 2, steps + 1)])
    root, nxt = frames[first], frames[first + 1]
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[done_at] = True

    def feats(f):
        return f[:, :1, :2, :2].float()

    return TensorDict(
        {"frame": root, "features": feats(root), "action": torch.eye(3)[torch.arange(steps) % 3].long(),
         "next": {"frame": nxt, "features": feats(nxt), "reward": (torch.arange(steps) + 1.0).view(-1, 1),
                  "done": done, "terminated": done.clone()}},
        batch_size=[steps],
    )  # fmt: skip


def test_n_step_transitions_sum_the_discounted_rewards_up_to_the_episodes_end():
    batch = _stream()
    memory = FeatureReplay(100, dtype="float32", n_step=3, gamma=GAMMA)
    at = memory.extend(batch)
    assert at.tolist() == [0, 1, 2, 3, 4, 6, 7, 8]  # slot 5: the episode's last screen
    # sampleable: the steps whose 3 successors are written (not the new episode's yet)
    assert len(memory) == 5
    got = memory.get(torch.tensor([0, 3, 4]))
    assert got["next", "reward"].squeeze(-1).tolist() == [1 + 0.5 * 2 + 0.25 * 3, 4 + 0.5 * 5, 5]
    assert got["steps_to_next_obs"].squeeze(-1).tolist() == [3, 2, 1]
    assert got["next", "done"].squeeze(-1).tolist() == [False, True, True]
    want_next = torch.stack(
        [batch["features"][3], batch["next", "features"][4], batch["next", "features"][4]]
    )
    assert torch.equal(got["next", "features"], want_next)
    # n = 1 is the one-step memory, the paper's
    one = FeatureReplay(100, dtype="float32")
    one.extend(batch)
    assert one.get(torch.tensor([0]))["next", "reward"].item() == 1.0
    assert "steps_to_next_obs" not in one.get(torch.tensor([0])).keys()
    assert len(one) == 7


def test_the_target_discounts_the_bootstrap_by_gamma_to_the_steps():
    torch.manual_seed(0)
    q = PaperCNN(head="q", dropout=0.0)
    _, loss_fn, _, _ = make_learner(RLConfig(gamma=GAMMA, frozen_layers=4), q)
    feats = q.features_at(torch.rand(4, 6, 144, 192), 4).detach()
    sample = TensorDict({"features": feats[:2], "action": torch.eye(3)[[0, 1]].long(),
                         "index": torch.tensor([0, 1]),
                         "next": {"features": feats[2:], "reward": torch.tensor([[1.0], [2.0]]),
                                  "done": torch.zeros(2, 1, dtype=torch.bool),
                                  "terminated": torch.zeros(2, 1, dtype=torch.bool)}}, [2])  # fmt: skip
    one = loss_fn(sample.clone())["loss"]
    sample.set("steps_to_next_obs", torch.tensor([[3.0], [3.0]]))
    loss_fn._cache.clear()
    three = loss_fn(sample)["loss"]
    with torch.no_grad():
        q_s, q_next = q.from_features(feats[:2], 4), q.from_features(feats[2:], 4)
    a_next = q_next.argmax(-1)  # theta~ = theta here: the online argmax, the same values
    boot = q_next.gather(-1, a_next.view(-1, 1)).squeeze(-1)
    want = (q_s[[0, 1], [0, 1]] - (torch.tensor([1.0, 2.0]) + GAMMA**3 * boot)).pow(2).mean()
    assert torch.allclose(three, want, rtol=1e-4, atol=1e-6)
    assert not torch.allclose(one, three)


def test_n_step_needs_the_fast_path_and_runs_the_stage(tmp_path_factory):
    with pytest.raises(ValueError, match="rl.n_step=3 needs the fast path"):
        RLConfig(n_step=3)
    with pytest.raises(ValueError, match="restart=penalty"):
        RLConfig(n_step=3, frozen_layers=4, restart="penalty")
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    res = rl(RLConfig(arm="il_safety", n_step=3, frozen_layers=4, **TINY_RL),
             tmp_path_factory.mktemp("run"), **nets, progress=False)  # fmt: skip
    assert res["updates"] > 0 and res["rows"][-1]["td_loss"] > 0
