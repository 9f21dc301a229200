"""The hand-off from P to Q: rl.pe_epsilon, rl.init_value, rl.jump_start, rl.demo_share (not
in the paper)."""

import dataclasses

import pytest
import torch
from conftest import TINY_RL, random_nets
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network
from steer_torchrl.models import PaperCNN, init_q_from_policy
from steer_torchrl.rl import RLConfig, SafeAgent, rl
from steer_torchrl.rl.loss import margin_loss


def _nets(seed=0):
    torch.manual_seed(seed)
    p = PaperCNN(head="policy", dropout=0.0).eval()
    q = PaperCNN(head="q", dropout=0.0)
    init_q_from_policy(q, p, bound=1.0)  # a head far from P's: Q's keys differ from P's
    return q, p


def _obs(n=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 6, 144, 192), dtype=torch.uint8, generator=g)


def _step(agent, obs, is_init):
    td = TensorDict(observation=obs, is_init=is_init.reshape(-1, 1), batch_size=[len(obs)])
    return agent(td)["action"].argmax(-1)


@pytest.mark.parametrize("k", [0, 4])
def test_p_drives_each_episodes_first_decisions_of_the_jump_start(k):
    q, p = _nets()
    obs = _obs(8)
    with torch.no_grad():
        q_keys, p_keys = q.eval()(obs).argmax(-1), p(obs).argmax(-1)
    assert not torch.equal(q_keys, p_keys)  # the test can tell who drove
    agent = SafeAgent(q, 0.0, p, trunk_layers=k)
    agent.jump_horizon = 2
    start = torch.ones(8, dtype=torch.bool)
    cont = torch.zeros(8, dtype=torch.bool)
    assert torch.equal(_step(agent, obs, start), p_keys)  # decision 0 of each episode: P
    assert torch.equal(_step(agent, obs, cont), p_keys)  # decision 1: P
    assert torch.equal(_step(agent, obs, cont), q_keys)  # decision 2: Q
    # envs 0-3 start new episodes: P there again, Q on the others
    again = torch.arange(8) < 4
    want = torch.where(again, p_keys, q_keys)
    assert torch.equal(_step(agent, obs, again), want)
    agent.jump_horizon = 0  # off: Q everywhere, whatever the episode's age
    assert torch.equal(_step(agent, obs, start), q_keys)
    # with a period of 3, decisions 3 and 4 of an episode are P's again, 5 Q's
    periodic = SafeAgent(q, 0.0, p, trunk_layers=k, jump_period=3)
    periodic.jump_horizon = 2
    got = [_step(periodic, obs, start if i == 0 else cont) for i in range(6)]
    assert [torch.equal(g, p_keys) for g in got] == [True, True, False, True, True, False]
    assert torch.equal(got[2], q_keys)
    # the deployed agent (greedy evaluation) never jump-starts
    deployed = SafeAgent.deployed(q, None, p, trunk_layers=k)
    deployed.jump_horizon = 5
    assert torch.equal(_step(deployed, obs, start), q_keys)


def test_pe_epsilon_explores_ps_keys_while_it_drives():
    q, p = _nets(1)
    obs = _obs(64, seed=2)
    with torch.no_grad():
        p_keys = p(obs).argmax(-1)
    greedy = SafeAgent(q, 0.05, p)
    greedy.p_drives = True
    assert torch.equal(_step(greedy, obs, torch.zeros(64, dtype=torch.bool)), p_keys)
    explored = SafeAgent(q, 0.05, p, pe_epsilon=1.0)
    explored.p_drives = True
    torch.manual_seed(0)
    keys = _step(explored, obs, torch.zeros(64, dtype=torch.bool))
    assert 10 < int((keys != p_keys).sum()) < 64  # uniform keys: about 2/3 differ from P's


def test_the_margin_counts_only_the_masked_rows():
    values = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    keys = torch.tensor([[1, 0, 0], [1, 0, 0]])
    assert margin_loss(values, keys, 0.8).item() == pytest.approx(0.65)
    mask = torch.tensor([False, True])  # the first row's key was not P's
    assert margin_loss(values, keys, 0.8, mask).item() == pytest.approx(1.3 / 2)
    assert margin_loss(values, keys, 0.8, ~mask).item() == pytest.approx(0.0)


def test_the_jump_starts_horizon_shrinks_after_policy_evaluation():
    cfg = RLConfig(arm="il_safety", policy_eval_frames=100, jump_start=10, jump_start_frames=100)
    assert [cfg.jump_horizon_at(f) for f in (0, 100, 150, 200, 1000)] == [0, 10, 5, 0, 0]
    assert RLConfig(arm="il", jump_start=10).jump_horizon_at(10**6) == 10  # frames 0: it stays
    assert RLConfig(arm="random_safety", jump_start=10).jump_horizon_at(10**6) == 0
    with pytest.raises(ValueError, match="rl.pe_epsilon"):
        RLConfig(pe_epsilon=1.5)


class _Keys:
    """A hook that keeps each batch's keys, P's greedy keys and the frames it ends at."""

    def __init__(self, p):
        self.p, self.rows = p, []

    def on_batch(self, batch, frames):
        with torch.no_grad():
            p_keys = self.p(batch["observation"].reshape(-1, 6, 144, 192)).argmax(-1)
        self.rows.append((frames, batch["action"].reshape(-1, 3).argmax(-1), p_keys))


def test_the_stage_runs_the_hand_off_options(tmp_path_factory):
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    p, _ = load_network(nets["policy"], head="policy")
    # P drives frames 0-9 (policy evaluation) and, by the jump start, the one episode's
    # decisions 10-14; Q (epsilon 0) drives the rest
    cfg = RLConfig(arm="il_safety", pe_epsilon=1.0, init_value=-3.0, jump_start=15, lr=0.0,
                   epsilon=0.0, frozen_layers=4, **TINY_RL)  # fmt: skip
    keys = _Keys(p.eval())
    res = rl(cfg, tmp_path_factory.mktemp("run"), **nets, progress=False, hooks=[keys])
    assert res["updates"] > 0
    _, pe_keys, pe_p = keys.rows[0]  # the policy-evaluation batch: P's keys, explored
    assert (pe_keys != pe_p).any()
    _, after, after_p = keys.rows[1]  # frames 10-19
    assert torch.equal(after[:5], after_p[:5]) and not torch.equal(after[5:], after_p[5:])
    q, _ = load_network(res["artifact"], head="q")  # lr 0: Q is as it started
    assert torch.allclose(q.head.bias, torch.full((3,), -3.0))


class _Samples:
    """A hook that keeps each update's (policy evaluation?, streams, keys of the sample)."""

    def __init__(self):
        self.rows = []

    def on_loss(self, sample, loss, evaluating):
        self.rows.append((evaluating, sample["stream"].clone(), sample["action"].argmax(-1)))
        return loss


def test_dqfd_keeps_ps_transitions_in_a_share_of_every_batch_after_the_hand_off(tmp_path_factory):
    from steer_torchrl.checkpoint import load_artifact

    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    out = tmp_path_factory.mktemp("run")
    cfg = RLConfig(arm="il_safety", demo_share=0.5, frozen_layers=4, **TINY_RL)
    seen = _Samples()
    res = rl(cfg, out, **nets, progress=False, hooks=[seen])
    assert res["updates"] > 0
    during = [streams for pe, streams, _ in seen.rows if pe]
    after = [streams for pe, streams, _ in seen.rows if not pe]
    assert during and after
    assert all((st == 0).all() for st in during)  # policy evaluation: the one memory
    # after it: the minibatch's second half from P's kept transitions (their own stream id)
    half = TINY_RL["batch_size"] // 2
    assert all((st[:half] == 0).all() and (st[half:] == 1).all() for st in after)
    kept = load_artifact(out / "checkpoint.pt")["demos"]["streams"][0]
    assert int(kept["written"]) == TINY_RL["policy_eval_frames"]  # P's 10 decisions, no end
    # a resume restores them: 10 more frames, and the kept share is still P's
    more = _Samples()
    again = rl(dataclasses.replace(cfg, frames=40), out, **nets, progress=False, hooks=[more])
    assert again["resumed_from"] == 30 and again["updates"] > res["updates"]
    assert all((st[half:] == 1).all() for _, st, _ in more.rows)
    with pytest.raises(ValueError, match="rl.demo_share"):
        RLConfig(demo_share=1.0)


def test_what_goes_out_with_the_weights_keeps_each_workers_decision_counters():
    """push_policy_weights sends the policy's parameters and buffers: the jump start's horizon
    must go with them, each env's episode age and safety hold must not (the learner's copy
    would reset a worker's every batch)."""
    from tensordict import TensorDict as TD

    q, p = _nets()
    agent = SafeAgent(q, 0.0, p, PaperCNN(head="safety").eval(), threshold=2.0, hold=3)
    agent.jump_horizon = 4
    sent = TD.from_module(agent).flatten_keys(".").keys()
    assert "_jump" in sent
    assert not any(k.endswith(("_hold_left", "_age")) for k in sent)
    # and the worker's counters survive an update from the learner's weights
    obs = _obs(2)
    _step(agent, obs, torch.ones(2, dtype=torch.bool))
    learner = SafeAgent(q, 0.0, p, PaperCNN(head="safety").eval(), threshold=2.0, hold=3)
    TD.from_module(learner).to_module(agent)
    assert agent._hold_left.tolist() == [3, 3] and agent._age.tolist() == [1, 1]
    assert agent.jump_horizon == 0  # the learner's horizon arrived
