"""LearnedReward and SafetyArbiter: R(s_t) in env and replay buffer alike; the key pressed is stored."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs.utils import check_env_specs

from steer_torchrl.envs import make_env
from steer_torchrl.models import PaperCNN
from steer_torchrl.transforms import LearnedReward, SafetyArbiter

NONE, LEFT, RIGHT = torch.eye(3, dtype=torch.long)


class ScriptedScore(nn.Module):
    """A safety network stub: the next score of a script at each call (one call per state)."""

    def __init__(self, scores):
        super().__init__()
        self.scores, self.calls = list(scores), 0

    def forward(self, obs):
        score = self.scores[self.calls % len(self.scores)]
        self.calls += 1
        return torch.full((*obs.shape[:-3], 1), float(score))


class FixedKey(nn.Module):
    """A policy stub whose logits always favour one key."""

    def __init__(self, key: int):
        super().__init__()
        self.key = key

    def forward(self, obs):
        logits = torch.zeros(*obs.shape[:-3], 3)
        logits[..., self.key] = 10.0
        return logits


def always(key):
    return TensorDictModule(
        lambda obs: key.expand(*obs.shape[:-3], 3).clone(), ["observation"], ["action"]
    )


def takeovers(arbiter, n):
    td = arbiter._reset(None, TensorDict(observation=torch.zeros(6, 4, 4)))
    flags = [bool(td["safety", "takeover"])]
    for _ in range(n - 1):
        td = arbiter._call(TensorDict(observation=torch.zeros(6, 4, 4)))
        flags.append(bool(td["safety", "takeover"]))
    return flags


@pytest.mark.parametrize(
    "hold, expected",
    [
        (0, [False, True, False, False, False, True, False]),
        (2, [False, True, True, True, False, True, True]),
    ],
)
def test_arbiter_threshold_and_hold(hold, expected):
    # 0.0 sits on the threshold: safe (the paper's unsafe is S < threshold).
    scores = [0.5, -0.2, 0.0, 0.4, 0.6, -0.9, 0.8]
    arbiter = SafetyArbiter(ScriptedScore(scores), FixedKey(2), threshold=0.0, hold=hold)
    assert takeovers(arbiter, len(scores)) == expected
    # A reset forgets the hold.
    arbiter = SafetyArbiter(ScriptedScore([-1.0, 1.0]), FixedKey(2), threshold=0.0, hold=5)
    assert takeovers(arbiter, 2) == [True, True] and takeovers(arbiter, 1) == [True]
    assert takeovers(SafetyArbiter(ScriptedScore([1.0]), FixedKey(2), 0.0, hold=5), 1) == [False]


def test_arbiter_inverse_overwrites_the_action_in_place():
    arbiter = SafetyArbiter(ScriptedScore([1.0]), FixedKey(RIGHT.argmax()), threshold=0.0)
    td = TensorDict(
        {"observation": torch.zeros(2, 6, 4, 4), "action": LEFT.repeat(2, 1)}, batch_size=[2]
    )
    td["safety", "takeover"] = torch.tensor([[True], [False]])
    arbiter._inv_call(td.clone(False))  # what Compose.inv hands it: a shallow clone
    assert td["action"].tolist() == [RIGHT.tolist(), LEFT.tolist()]


def _spy_on_game(env):
    """Record the steering key each step sends to the game (below every transform)."""
    sent, step = [], env.base_env._step

    def spy(td):
        sent.append(td["action"][..., 0, :].clone())  # [steer, pedal] one-hots
        return step(td)

    env.base_env._step = spy
    return sent


def _arbitrated_env():
    env = make_env(network_input=True)
    env.append_transform(SafetyArbiter(ScriptedScore([-1.0, 1.0, 1.0]), FixedKey(2), 0.0))
    return env


def test_rollout_stores_the_key_actually_pressed():
    env = _arbitrated_env()
    check_env_specs(env)
    sent = _spy_on_game(env)
    td = env.rollout(9, always(LEFT))
    takeover = td["safety", "takeover"].squeeze(-1)
    assert takeover.any() and not takeover.all()
    expected = torch.where(takeover.unsqueeze(-1), RIGHT, LEFT)
    assert torch.equal(td["action"], expected)  # the 3-key one-hot, P's key where it drove
    assert torch.equal(torch.stack(sent), td["action"])  # and that is what the game got
    assert td["safety", "score"].shape == (9, 1) and td["next", "safety", "takeover"].shape == (
        9,
        1,
    )


def test_collector_stores_the_key_actually_pressed():
    env = _arbitrated_env()
    sent = _spy_on_game(env)
    collector = Collector(
        env,
        always(LEFT),
        frames_per_batch=6,
        total_frames=12,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    actions = torch.cat([b["action"] for b in batches])
    takeover = torch.cat([b["safety", "takeover"] for b in batches])
    assert takeover.any() and not takeover.all()
    assert torch.equal(actions, torch.where(takeover, RIGHT, LEFT))
    assert torch.equal(torch.stack(sent), actions)


def test_learned_reward_is_r_of_the_state_acted_in_in_env_and_replay_buffer():
    torch.manual_seed(0)
    r = PaperCNN(head="reward")
    env = make_env(network_input=True).append_transform(LearnedReward(r))
    check_env_specs(env)
    assert isinstance(env.reward_spec, Bounded)
    assert env.reward_spec.space.low.item() == -1 and env.reward_spec.space.high.item() == 1
    roll = env.rollout(10)
    assert not r.training  # the transform keeps R's dropout off
    with torch.no_grad():
        expected = torch.cat([r(o.unsqueeze(0)) for o in roll["observation"]])  # R(s_t)
    torch.testing.assert_close(roll["next", "reward"], expected, atol=1e-6, rtol=0)
    # Batched, as a replay-buffer transform, on the same transitions.
    rb = ReplayBuffer(
        storage=LazyTensorStorage(10),
        sampler=SamplerWithoutReplacement(),
        transform=LearnedReward(r),
        batch_size=10,
    )
    rb.extend(roll.exclude(("next", "reward")))
    batch, info = rb.sample(return_info=True)
    torch.testing.assert_close(
        batch["next", "reward"], roll["next", "reward"][info["index"]], atol=1e-6, rtol=0
    )
