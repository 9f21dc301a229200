"""Our parts in TorchRL's config store build what the Python API builds."""

import dataclasses
import json
import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch
from conftest import random_nets
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

from steer_torchrl import torchrl_configs
from steer_torchrl.artifacts import load_network
from steer_torchrl.envs import EnvConfig, SteerGameEnvConfig, game_env, make_env
from steer_torchrl.game import GameConfig
from steer_torchrl.rl.replay import FramePairReplayBuffer, FrameReplay
from steer_torchrl.rl.trainer import (
    PaperQValueConfig,
    PolicyEvaluation,
    PolicyEvaluationConfig,
    ScoreReward,
    ScoreRewardConfig,
    Stage5Metrics,
    Stage5MetricsConfig,
    paper_q_actor,
    q_network,
)
from steer_torchrl.transforms import (
    CruiseControl,
    CruiseControlConfig,
    FramePair,
    FramePairConfig,
    LearnedReward,
    LearnedRewardConfig,
    Preprocess,
    PreprocessConfig,
    RestartDetector,
    RestartDetectorConfig,
    SafetyArbiter,
    SafetyArbiterConfig,
    SpeedIndicatorMask,
    SpeedIndicatorMaskConfig,
)


@pytest.fixture(scope="module")
def registered():
    torchrl_configs.register()
    from hydra.core.config_store import ConfigStore

    return ConfigStore.instance().repo


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    """Random P, R, S artifacts; S's stored threshold 0.05 splits its random scores."""
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=0.05)


ALONE = """
import json, sys
from omegaconf import OmegaConf
from hydra.core.config_store import ConfigStore
from steer_torchrl.pipeline import list_recipes, load_recipe
import steer_torchrl.envs, steer_torchrl.rl.replay, steer_torchrl.rl.trainer
import steer_torchrl.torchrl_configs as ours
from steer_torchrl.envs import SteerGameEnvConfig

imported = "torchrl.trainers.algorithms.configs" in sys.modules
groups = sorted(ConfigStore.instance().repo)
before = {n: OmegaConf.to_container(load_recipe(n), resolve=True) for n in list_recipes()}
from torchrl.trainers.algorithms.configs import CollectorConfig
schema = OmegaConf.structured(CollectorConfig)
def fits():  # our env in a field TorchRL types ConfigBase
    try:
        OmegaConf.merge(schema, {"create_env_fn": OmegaConf.structured(SteerGameEnvConfig)})
        return True
    except Exception:
        return False
fit_before = fits()
ours.register()
after = {n: OmegaConf.to_container(load_recipe(n), resolve=True) for n in list_recipes()}
print(json.dumps({"imported": imported, "groups": groups, "same": before == after,
                  "fit": [fit_before, fits()], "n": len(before),
                  "ours": "steer_game.yaml" in ConfigStore.instance().repo["env"]}))
"""


def test_importing_our_parts_leaves_the_store_alone_and_recipes_load_after_register():
    res = subprocess.run([sys.executable, "-c", ALONE], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert not out["imported"]  # TorchRL's config package is not imported by ours
    assert not {"env", "transform", "replay_buffer", "collector"} & set(out["groups"])
    assert out["same"] and out["n"] >= 3 and out["ours"]  # every recipe, before and after
    assert out["fit"] == [False, True]  # register() makes our configs TorchRL's ConfigBase


def test_every_entry_is_in_torchrls_store_under_its_base(registered):
    import importlib

    for group, name, node, base in torchrl_configs.ENTRIES:
        assert f"{name}.yaml" in registered[group], (group, name)
        module, cls = base.rsplit(".", 1)
        base_cls = getattr(importlib.import_module(f"{torchrl_configs._TORCHRL}.{module}"), cls)
        assert issubclass(node, base_cls), node
        theirs = {f.name for f in dataclasses.fields(base_cls)}
        ours = {f.name for f in dataclasses.fields(node)}
        # the field TorchRL's collector and batched-env configs set on what they hold
        assert ("_partial_" in ours) == ("_partial_" in theirs), node
        assert "_target_" in ours and not node.__module__.startswith("torchrl"), node


class Keys:
    """A fixed key sequence as a policy: none, left, right, ..."""

    def __init__(self):
        self.t = 0

    def __call__(self, td):
        td.set("action", torch.nn.functional.one_hot(torch.tensor(self.t % 3), 3))
        self.t += 1
        return td


TORCHRL_ENV_YAML = """
defaults:
  - env@env: transformed_env
  - env@env.base_env: steer_game
  - transform@env.transform: compose
  - transform@t.cruise: steer_cruise_control
  - transform@t.restart: steer_restart_detector
  - transform@t.pre: steer_preprocess
  - transform@t.mask: steer_speed_indicator_mask
  - transform@t.pair: steer_frame_pair
  - transform@t.reward: steer_learned_reward
  - transform@t.safety: steer_safety_arbiter
  - _self_
env:
  base_env: {track: imola, start_lane: 1}
  transform:
    transforms:
      - ${t.cruise}
      - ${t.restart}
      - ${t.pre}
      - ${t.mask}
      - ${t.pair}
      - ${t.reward}
      - ${t.safety}
t:
  reward: {path: REWARD}
  safety: {safety: SAFETY, policy: POLICY, threshold: THRESHOLD}
"""


def test_an_env_from_a_torchrl_yaml_is_make_envs(registered, nets, tmp_path):
    """The user's path: our names in a TorchRL YAML, composed and instantiated by Hydra."""
    game = GameConfig(track="imola", start_lane=1)
    ours = make_env(EnvConfig(game=game, network_input=True))
    ours.set_seed(11)
    s, p = load_network(nets["safety"])[0], load_network(nets["policy"])[0]
    with torch.no_grad():  # a threshold that splits S's scores on this drive
        threshold = float(s(ours.rollout(12, Keys())["next", "observation"]).median())
    ours.append_transform(LearnedReward(load_network(nets["reward"], head="reward")[0]))
    ours.append_transform(SafetyArbiter(s, p, threshold))
    yaml = TORCHRL_ENV_YAML.replace("THRESHOLD", repr(threshold))
    for key in ("reward", "safety", "policy"):
        yaml = yaml.replace(key.upper(), nets[key])
    (tmp_path / "env.yaml").write_text(yaml)
    with initialize_config_dir(str(tmp_path), version_base=None):
        theirs = instantiate(compose("env").env)
    for spec in ("observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert getattr(theirs, spec) == getattr(ours, spec), spec
    rollouts = []
    for env in (theirs, ours):
        env.set_seed(11)
        rollouts.append(env.rollout(12, Keys(), break_when_any_done=False))
    a, b = rollouts
    takeover = a["next", "safety", "takeover"]
    assert 0 < takeover.sum() < takeover.numel()  # the arbiter both let Q drive and took over
    for key in ("observation", "action", ("hud", "speed"), "restart_reason", ("safety", "score")):
        assert torch.equal(a["next", key] if key != "action" else a[key], b["next", key]
                           if key != "action" else b[key]), key  # fmt: skip
    assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_the_game_env_config_is_game_env(registered):
    cfg = SteerGameEnvConfig(track="nurburgring", traffic=2, latency_ms=20.0)
    theirs, ours = instantiate(cfg), game_env(GameConfig(track="nurburgring", traffic=2,
                                                         latency_ms=20.0))  # fmt: skip
    assert theirs.observation_spec == ours.observation_spec
    assert theirs.full_action_spec == ours.full_action_spec
    pixels = []
    for env in (theirs, ours):
        env.set_seed(5)
        td = env.reset()
        td["action"] = torch.tensor([[0, 1, 0], [1, 0, 0]])  # left, no pedal
        pixels.append(env.step(td)["next", "pixels"])
    assert torch.equal(*pixels)
    with pytest.raises(ValueError, match="latency_ms"):  # GameConfig's own checks run
        instantiate(SteerGameEnvConfig(latency_ms=33.0))


def _transition_batch(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (n, 6, 144, 192), generator=g, dtype=torch.uint8)
    is_init = torch.zeros(n, 1, dtype=torch.bool)
    is_init[0] = True
    return TensorDict(
        observation=obs,
        frame=obs[:, :3].clone(),
        pixels=torch.randint(0, 256, (n, 288, 384, 3), generator=g, dtype=torch.uint8),
        is_init=is_init.squeeze(-1),
        action=torch.nn.functional.one_hot(torch.arange(n) % 3, 3),
        hud={"speed": torch.tensor([[0.0], [45.0], [50.0], [53.0], [60.0], [-1.0]])[:n]},
        batch_size=[n],
    )


def _settings(transform):
    """A transform's plain settings (target speed, gap, hold, threshold, keys, ...)."""
    plain = (int, float, bool, str, tuple, list)
    return {k: v for k, v in vars(transform).items() if isinstance(v, plain)} | {
        "in_keys": transform.in_keys, "out_keys": transform.out_keys}  # fmt: skip


def _configs(nets):
    """(config, what the Python API builds with the same settings, how to compare)."""
    s, art = load_network(nets["safety"], head="safety")
    p = load_network(nets["policy"], head="policy")[0]
    r = load_network(nets["reward"], head="reward")[0]
    return [
        (CruiseControlConfig(target_kmh=52.0, band_kmh=2.0), CruiseControl(52.0, 2.0), "inv"),
        (PreprocessConfig(height=72, width=96), Preprocess(height=72, width=96), "pixels"),
        (SpeedIndicatorMaskConfig(margin=2), SpeedIndicatorMask(margin=2), "obs"),
        (FramePairConfig(gap=2), FramePair(gap=2), "obs"),
        (LearnedRewardConfig(path=nets["reward"]), LearnedReward(r), "obs"),
        (
            SafetyArbiterConfig(safety=nets["safety"], policy=nets["policy"], hold=2),
            SafetyArbiter(s, p, art["extra"]["threshold"], hold=2),
            "obs",
        ),  # fmt: skip
    ]


def test_each_transform_config_gives_its_constructors_output(registered, nets):
    for cfg, ours, how in _configs(nets):
        theirs = instantiate(cfg)
        assert type(theirs) is type(ours), cfg
        assert _settings(theirs) == _settings(ours), cfg
        a, b = _transition_batch(), _transition_batch()
        if how == "inv":  # the game's action for the agent's key at each displayed speed
            a, b = theirs._inv_call(a), ours._inv_call(b)
        else:
            if how == "pixels":
                a, b = a.exclude("observation", "frame"), b.exclude("observation", "frame")
            a, b = theirs(a), ours(b)
        assert (a == b).all(), cfg
        assert set(a.keys(True)) == set(b.keys(True)), cfg
    detector = instantiate(RestartDetectorConfig(stuck_seconds=1.0, terminal=True))
    expect = RestartDetector(stuck_seconds=1.0, terminal=True)
    assert (detector.stuck_steps, detector.wrong_way_steps, detector.terminal) == (
        expect.stuck_steps, expect.wrong_way_steps, expect.terminal)  # fmt: skip


def _steps(n=12, seed=1):
    """One env's steps in time order, FramePair-paired (t, t-5), an episode ending at 6."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n + 1, 3, 144, 192), generator=g, dtype=torch.uint8)
    prev = torch.tensor([0, 0, 0, 0, 0, 0, 1, 7, 7, 7, 7, 7, 7])[: n + 1]
    obs = torch.cat([frames, frames[prev]], 1)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[6:7] = True
    nxt = obs[1:].clone()
    return TensorDict(
        {
            "frame": frames[:n],
            "observation": obs[:n],
            "action": torch.nn.functional.one_hot(torch.arange(n) % 3, 3),
            "collector": {"traj_ids": (torch.arange(n) > 6).long()},
            "next": {"frame": frames[1 : n + 1], "observation": nxt,
                     "reward": torch.rand(n, 1, generator=g),
                     "done": done, "terminated": done.clone()},
        },
        batch_size=[n],
    )  # fmt: skip


def test_the_frame_pair_replay_config_builds_our_ring_as_a_torchrl_buffer(registered, tmp_path):
    (tmp_path / "rb.yaml").write_text(
        "defaults:\n  - replay_buffer@rb: steer_frame_pair\n  - _self_\n"
        "rb: {capacity: 100, batch_size: 4}\n"
    )
    with initialize_config_dir(str(tmp_path), version_base=None):
        buffer = instantiate(compose("rb").rb)
    assert isinstance(buffer, (ReplayBuffer, FramePairReplayBuffer))
    ring = FrameReplay(capacity=100)
    at = buffer.extend(_steps())
    assert torch.equal(at, ring.extend(_steps())) and len(buffer) == len(ring) == 11
    assert (buffer.frames.get(at) == ring.get(at)).all()
    torch.manual_seed(0)
    theirs = buffer.sample()
    torch.manual_seed(0)
    assert (theirs == ring.sample(4)).all()
    assert next(iter(buffer)).shape == (4,)  # ReplayBufferTrainer(iterate=True) draws so
    assert buffer.nbytes == ring.nbytes > 100 * 3 * 144 * 192
    two_envs = torch.cat([_steps(5), _steps(5, seed=2)])  # [envs, T] flattened, as DQNTrainer
    two_envs["collector", "traj_ids"] = torch.arange(10) // 5
    with pytest.raises(ValueError, match="one env's stream"):
        buffer.extend(two_envs)


def test_the_q_config_is_the_papers_il_initialisation(registered, nets):
    torch.manual_seed(4)
    theirs = instantiate(PaperQValueConfig(policy=nets["policy"]))
    torch.manual_seed(4)
    ours = paper_q_actor(nets["policy"])
    p = load_network(nets["policy"], head="policy")[0]
    q = q_network(theirs)
    assert torch.equal(q.features.conv1.weight, p.features.conv1.weight)
    assert torch.equal(q.fc.weight, p.fc.weight) and q.head.weight.abs().max() <= 1e-3
    obs = TensorDict(observation=torch.rand(2, 6, 144, 192), batch_size=[2])
    assert torch.equal(theirs(obs.clone())["action_value"], ours(obs.clone())["action_value"])


def test_the_hook_configs_build_the_hooks(registered, nets, tmp_path):
    score = instantiate(ScoreRewardConfig(reward=LearnedRewardConfig(path=nets["reward"])))
    assert isinstance(score, ScoreReward) and isinstance(score.reward, LearnedReward)
    assert isinstance(instantiate(ScoreRewardConfig(reward=nets["reward"])).reward, LearnedReward)
    pe = instantiate(PolicyEvaluationConfig(frames=40))
    assert isinstance(pe, PolicyEvaluation) and (pe.frames, pe.layers) == (40, ("fc", "head"))
    metrics = instantiate(Stage5MetricsConfig(out_dir=str(tmp_path), policy=nets["policy"]))
    assert isinstance(metrics, Stage5Metrics) and metrics.p_net is not None


class FakeTrainer(SimpleNamespace):
    def register_op(self, dest, op):
        self.ops.setdefault(dest, []).append(op)

    def register_module(self, name, module):
        self.modules[name] = module


def test_policy_evaluation_lets_p_drive_then_hands_q_the_keys(nets):
    env = make_env(network_input=True)
    s, p = load_network(nets["safety"])[0], load_network(nets["policy"])[0]
    env.append_transform(SafetyArbiter(s, p, threshold=-2.0))  # S alone never takes over
    q_actor = paper_q_actor(nets["policy"])
    resets = []
    trainer = FakeTrainer(
        ops={}, modules={}, collected_frames=0,
        loss_module=SimpleNamespace(value_network=q_actor),
        collector=SimpleNamespace(env=env, reset=lambda: resets.append(1)),
    )  # fmt: skip
    hook = PolicyEvaluation(frames=20)
    hook.register(trainer)
    q = q_network(q_actor)
    trainable = {n for n, w in q.named_parameters() if w.requires_grad}
    assert trainable == {"fc.weight", "fc.bias", "head.weight", "head.bias"} and resets == [1]
    td = env.rollout(5, q_actor)  # Q's keys, overridden by P's greedy ones
    with torch.no_grad():
        expect = p(td["observation"]).argmax(-1)
    assert td["next", "safety", "takeover"].all() and torch.equal(td["action"].argmax(-1), expect)
    trainer.collected_frames = 10
    trainer.ops["post_steps"][0]()
    assert hook.active  # not yet
    trainer.collected_frames = 20
    trainer.ops["post_steps"][0]()
    assert not hook.active and all(w.requires_grad for w in q.parameters())
    td = env.rollout(4, q_actor)
    assert not td["next", "safety", "takeover"].any()  # Q drives: the threshold is back
