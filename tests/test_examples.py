"""The examples run: a transform added through config alone, and a hand-written TorchRL DQN."""

import torch
from torchrl.envs.utils import check_env_specs

from examples import torchrl_dqn
from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.pipeline import load_recipe

OVERRIDE = "env.extra_transforms=[{_target_: examples.external_features.RoadEdges, threshold: 60}]"


def test_custom_transform_added_through_config_alone():
    cfg = load_recipe("imitation", [OVERRIDE])
    from omegaconf import OmegaConf

    env = make_env(EnvConfig.from_mapping(OmegaConf.to_container(cfg.env, resolve=True)))
    check_env_specs(env)
    rollout = env.rollout(20)
    edges = rollout["next", "features", "road_edges"]
    assert edges.shape == (20, 2) and edges.abs().sum() > 0  # it found the road's edges


def test_bad_transform_target_is_a_clear_error():
    import pytest

    with pytest.raises(ValueError, match="cannot build transform"):
        make_env(extra_transforms=[{"_target_": "examples.nope.Missing"}])


def test_stages_mixed_into_a_plain_torchrl_dqn():
    stats = torchrl_dqn.main(["--frames", "60"])
    assert stats["frames"] == 60 and stats["updates"] >= 1
    assert 0 <= stats["takeovers"] <= 60 and -1 <= stats["avg_reward"] <= 1
    assert torch.get_num_threads() >= 1
