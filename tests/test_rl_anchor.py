"""rl.anchor_tau / rl.anchor_beta: P anchors Q's greedy step, in acting and in the TD target."""

import csv
import json

import pytest
import torch
from conftest import TINY_RL, random_nets
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network
from steer_torchrl.checkpoint import ArtifactError
from steer_torchrl.models import PaperCNN, init_q_from_policy
from steer_torchrl.rl import RLConfig, SafeAgent, make_learner, rl
from steer_torchrl.rl.anchor import ANCHOR_KEY, anchor_of, anchor_offset

GAMMA = 0.9


def _nets(seed=0):
    torch.manual_seed(seed)
    p = PaperCNN(head="policy", dropout=0.0).eval()
    q = PaperCNN(head="q", dropout=0.0)
    init_q_from_policy(q, p, bound=1.0)  # a head far from P's: Q's keys differ from P's
    with torch.no_grad():  # a confident P, as a trained one is: some keys fall under tau
        p.head.weight.mul_(30.0)
        p.head.bias.copy_(torch.tensor([0.0, 1.0, -1.0]))
    return q, p


def _obs(n=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 6, 144, 192), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("k", [0, 4])
@pytest.mark.parametrize("safety", [False, True])
def test_the_anchored_agent_takes_the_best_key_p_allows(k, safety):
    q, p = _nets()
    s = PaperCNN(head="safety").eval() if safety else None
    obs = _obs()
    with torch.no_grad():
        values, logits = q.eval()(obs), p(obs)
    tau = 0.5
    agent = SafeAgent(q, 0.0, p, s, threshold=-1e9, trunk_layers=k, anchor=(tau, 0.0))
    got = agent(TensorDict(observation=obs, batch_size=[16]))["action"].argmax(-1)
    probs = torch.softmax(logits, -1)
    allowed = probs >= tau * probs.max(-1, keepdim=True).values
    want = values.masked_fill(~allowed, -torch.inf).argmax(-1)
    assert torch.equal(got, want)
    # the anchor changed decisions here (the test could fail), and tau = 1 is P itself
    assert not torch.equal(want, values.argmax(-1))
    only_p = SafeAgent(q, 0.0, p, s, threshold=-1e9, trunk_layers=k, anchor=(1.0, 0.0))
    keys = only_p(TensorDict(observation=obs, batch_size=[16]))["action"].argmax(-1)
    assert torch.equal(keys, logits.argmax(-1))


def test_beta_adds_log_p_and_zero_is_the_paper():
    q, p = _nets(2)
    with torch.no_grad():  # P prefers key 1 where Q prefers another
        p.head.bias.copy_(torch.tensor([-3.0, 3.0, 0.0]))
    obs = _obs(seed=3)
    with torch.no_grad():
        values, logits = q.eval()(obs), p(obs)
    beta = 3.0
    td = SafeAgent(q, 0.0, p, anchor=(0.0, beta))(TensorDict(observation=obs, batch_size=[16]))
    want = (values + beta * torch.log_softmax(logits, -1)).argmax(-1)
    assert torch.equal(td["action"].argmax(-1), want)
    assert not torch.equal(want, values.argmax(-1))
    plain = SafeAgent(q, 0.0, p)(TensorDict(observation=obs, batch_size=[16]))
    assert torch.equal(plain["action"].argmax(-1), values.argmax(-1))
    assert torch.equal(anchor_offset(logits, 0.0, 0.0), torch.zeros_like(logits))


def test_the_target_takes_the_anchored_argmax_at_s_next():
    torch.manual_seed(4)
    q = PaperCNN(head="q", dropout=0.0)
    _, loss_fn, _, _ = make_learner(RLConfig(gamma=GAMMA), q)
    with torch.no_grad():  # theta~ away from theta
        for t in loss_fn.target_value_network_params.values(True, True):
            t.add_(0.05 * torch.randn_like(t))
    obs, nxt = _obs(4, 5), _obs(4, 6)
    eye = torch.eye(3, dtype=torch.long)
    td = TensorDict({"observation": obs, "action": eye[[0, 1, 2, 0]], "index": torch.arange(4),
                     "next": {"observation": nxt, "reward": torch.tensor([[-0.5], [0.2], [1.0], [-1.0]]),
                              "done": torch.zeros(4, 1, dtype=torch.bool),
                              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])  # fmt: skip
    with torch.no_grad():
        q_s, online = q(obs), q(nxt)
        with loss_fn.target_value_network_params.to_module(loss_fn.value_network):
            q_target = loss_fn.value_network(td["next"].clone())["action_value"]
    # the offset removes the online argmax's key at every s': a' is the next best
    offset = torch.zeros(4, 3).scatter(-1, online.argmax(-1, keepdim=True), -torch.inf)
    a_next = torch.nn.functional.one_hot((online + offset).argmax(-1), 3).float()
    want_t = td["next", "reward"].squeeze(-1) + GAMMA * (q_target * a_next).sum(-1)
    want = ((q_s * td["action"]).sum(-1) - want_t).pow(2).mean()
    plain = loss_fn(td.clone())["loss"]
    td.set(ANCHOR_KEY, offset)
    got = loss_fn(td)["loss"]
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(plain, want)


def test_the_stage_runs_anchored_and_records_it(tmp_path_factory):
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    out = tmp_path_factory.mktemp("run")
    cfg = RLConfig(arm="il_safety", anchor_tau=0.5, anchor_beta=0.1, frozen_layers=4,
                   eval_every=30, eval_runs=1, eval_seconds=1.0, eval_p_decisions=10, **TINY_RL)  # fmt: skip
    res = rl(cfg, out, **nets, progress=False)
    assert res["updates"] > 0 and res["anchor_tau"] == 0.5
    _, art = load_network(out / "q.pt", head="q")
    assert art["metrics"]["anchor_beta"] == 0.1
    # a random arm's Q learns without P's policy: the anchor does not apply there
    assert RLConfig(arm="random_safety", anchor_tau=0.5).anchor == (0.0, 0.0)
    with pytest.raises(ValueError, match="anchor_tau"):
        RLConfig(anchor_tau=1.5)


def test_the_agents_anchor_is_a_buffer_it_acts_with():
    q, p = _nets()
    obs = _obs(8)
    with torch.no_grad():
        values, logits = q.eval()(obs), p(obs)
    assert not torch.equal(values.argmax(-1), logits.argmax(-1))  # the test could fail
    agent = SafeAgent(q, 0.0, p, anchor=(0.0, 50.0))  # log P dominates: P's keys
    td = TensorDict(observation=obs, batch_size=[8])
    assert torch.equal(agent(td.clone())["action"].argmax(-1), logits.argmax(-1))
    assert "_anchor" in agent.state_dict()  # collector workers receive it with the weights
    agent.anchor = (0.0, 0.0)  # annealed away: Q's own greedy keys
    assert agent.anchor == (0.0, 0.0) and agent.anchoring
    assert torch.equal(agent(td.clone())["action"].argmax(-1), values.argmax(-1))
    with pytest.raises(ValueError, match="without an anchor"):
        SafeAgent(q, 0.0, p).anchor = (0.0, 1.0)


def _p_eval(path, mean_reward, decisions=30):
    """A P evaluation with P's R fixed (the loop does not evaluate P where the file exists)."""
    run = {"decisions": decisions, "mean_reward": mean_reward}
    path.mkdir(parents=True, exist_ok=True)
    (path / "p_eval.json").write_text(json.dumps({"greedy": {"runs_detail": [run]}}))


ANNEAL = dict(anchor_beta=2.0, anchor_anneal=0.5, frozen_layers=4, eval_every=10, eval_runs=1,
              eval_seconds=3.0, eval_p_decisions=30)  # fmt: skip


@pytest.mark.parametrize("p_reward, scales", [(-1.0, [1.0, 1.0, 0.5]), (1.0, [1.0, 1.0, 1.0])])
def test_the_anchor_anneals_while_q_holds_ps_level(tmp_path_factory, p_reward, scales):
    """R is in [-1, 1]: every evaluation holds a P at -1 (the anchor halves after each one
    past the hand-off at 10 frames: not the one at 10, which is policy evaluation's Q, nor the
    run's last, 30) and none holds a P at +1 (it stays the recipe's)."""
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    out = tmp_path_factory.mktemp("run")
    _p_eval(out, p_reward)
    cfg = RLConfig(arm="il_safety", **{**TINY_RL, "frames": 30}, **ANNEAL)
    res = rl(cfg, out, **nets, progress=False)
    evals = list(csv.DictReader(open(out / "eval.csv")))
    assert [int(r["frames"]) for r in evals] == [10, 20, 30]
    assert [float(r["anchor_scale"]) for r in evals] == scales
    assert [float(r["anchor_beta"]) for r in evals] == [2.0 * s for s in scales]
    last = scales[-1]  # the run's last evaluation leaves the anchor as Q used it
    assert res["anchor_beta"] == 2.0 * last and res["anchor_scale"] == last
    _, art = load_network(out / "q.pt", head="q")  # what eval_final and the report deploy
    assert anchor_of(art["metrics"], cfg.anchor) == (0.0, 2.0 * last)


def test_a_resumed_run_anneals_on_from_its_last_evaluation(tmp_path_factory):
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    out = tmp_path_factory.mktemp("run")
    _p_eval(out, -1.0)
    rl(RLConfig(arm="il", **{**TINY_RL, "frames": 20}, **ANNEAL), out, **nets, progress=False)
    res = rl(RLConfig(arm="il", **{**TINY_RL, "frames": 40}, **ANNEAL), out, **nets,
             progress=False)  # fmt: skip
    assert res["resumed_from"] == 20
    evals = list(csv.DictReader(open(out / "eval.csv")))
    assert [float(r["anchor_scale"]) for r in evals] == [1.0, 1.0, 0.5, 0.25]
    assert res["anchor_scale"] == 0.25


def test_annealing_needs_evaluations_and_a_readable_p_evaluation(tmp_path_factory):
    with pytest.raises(ValueError, match="rl.anchor_anneal=0.5 follows the greedy evaluations"):
        RLConfig(anchor_beta=1.0, anchor_anneal=0.5)
    with pytest.raises(ValueError, match="anchor_anneal"):
        RLConfig(anchor_anneal=0.0, eval_every=10, frames_per_batch=10)
    nets = random_nets(tmp_path_factory.mktemp("nets"), threshold=-1e9)
    out = tmp_path_factory.mktemp("run")
    out.joinpath("p_eval.json").write_text('{"greedy": ')  # a write cut short
    with pytest.raises(ArtifactError, match="p_eval.json is not P's evaluation.*delete it"):
        rl(RLConfig(arm="il", **TINY_RL, **ANNEAL), out, **nets, progress=False)
