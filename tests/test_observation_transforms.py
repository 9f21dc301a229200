"""One observation-transform chain for the three paths: live env, recorded data, replayed data.

A recipe's ``env.extra_transforms`` change the network's input. They must reach the live env's
``observation``, a recorded dataset's (``FrameDataset``) and a replayed sample's alike, or the
networks would train on one input and act on another. Here the chain is TorchRL's own
``DTypeCastTransform`` (uint8 -> float32) and ``ObservationNorm`` (x * scale + loc): a float
observation, which the network then takes as it is (it divides only uint8 by 255).
"""

import pytest
import torch
from tensordict import TensorDict

from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.envs import EnvConfig, make_env, observation_transforms
from steer_torchrl.game import GameConfig
from steer_torchrl.models import PaperCNN
from steer_torchrl.rl.replay import FrameReplay


def _dtype(name):
    return {"_target_": "hydra.utils.get_object", "path": f"torch.{name}"}


FLOAT_CHAIN = [
    {"_target_": "torchrl.envs.transforms.DTypeCastTransform", "dtype_in": _dtype("uint8"),
     "dtype_out": _dtype("float32"), "in_keys": ["observation"]},
    {"_target_": "torchrl.envs.transforms.ObservationNorm", "loc": 0.25, "scale": 0.5 / 255,
     "in_keys": ["observation"]},
]  # fmt: skip


@pytest.fixture(scope="module")
def live():
    # Episodes of 1.2 s: the rollout crosses episode ends, so pairs are clipped at starts.
    cfg = EnvConfig(game=GameConfig(duration=1.2), network_input=True,
                    extra_transforms=FLOAT_CHAIN)  # fmt: skip
    env = make_env(cfg)
    env.set_seed(0)
    return cfg, env.rollout(30, break_when_any_done=False)


def test_the_chain_changes_the_observation_to_floats(live):
    _, roll = live
    obs = roll["observation"]
    assert obs.dtype == torch.float32
    untransformed = torch.cat([roll["frame"], roll["frame"]], 1)  # t = 0: both halves frame 0
    assert torch.allclose(obs[0], untransformed[0].float() * 0.5 / 255 + 0.25)
    assert obs.min() >= 0.25 and obs.max() <= 0.75  # not the network's usual [0, 1]


def test_the_recorded_path_gives_the_live_tensors(live):
    cfg, roll = live
    # What a recording holds: the screens and where episodes start (no network input).
    done = roll["next", "done"].reshape(-1)
    is_init = torch.zeros(len(roll), dtype=torch.bool)
    is_init[0] = True
    is_init[1:] = done[:-1]
    recorded = TensorDict(pixels=roll["pixels"], is_init=is_init, batch_size=[len(roll)])
    data = FrameDataset(recorded, env=cfg)
    assert torch.equal(data.observation(torch.arange(len(roll))), roll["observation"])
    assert torch.equal(data.batch(torch.arange(len(roll)))["observation"], roll["observation"])
    # Without the recipe's chain the dataset would disagree: the test can fail.
    plain = FrameDataset(recorded, env=EnvConfig(game=cfg.game))
    assert plain.observation(torch.arange(3)).dtype == torch.uint8


@pytest.mark.parametrize("channels_last", [False, True])
def test_the_replayed_path_gives_the_live_tensors(live, channels_last):
    cfg, roll = live
    memory = FrameReplay(capacity=100, transform=observation_transforms(cfg, offline=True),
                         channels_last=channels_last)  # fmt: skip
    at = torch.cat([memory.extend(roll[i : i + 7]) for i in range(0, len(roll), 7)])
    steps = torch.arange(len(roll) - 1)  # the newest step waits for its next frame
    got = memory.get(at[steps])
    for key in ("observation", ("next", "observation")):
        assert got[key].dtype == torch.float32
        assert torch.equal(got[key], roll[key][steps]), key
    sample = memory.sample(16)
    rows = torch.searchsorted(at, sample["index"])
    assert torch.equal(sample["observation"], roll["observation"][rows])


def test_the_network_divides_uint8_and_takes_floats_as_they_are():
    net = PaperCNN(head="q", dropout=0.0).eval()
    u8 = torch.randint(0, 256, (2, 6, 144, 192), dtype=torch.uint8)
    assert torch.equal(net(u8), net(u8.float() / 255))
    assert not torch.allclose(net(u8.float()), net(u8.float() / 255))  # floats: no division


def test_a_transform_that_reads_the_screen_runs_live_and_is_skipped_offline():
    # The example's RoadEdges reads pixels and adds a feature: the live env has it, a
    # recorded or replayed batch has no screen to read, so the chain passes over it there.
    edges = {"_target_": "examples.external_features.RoadEdges", "threshold": 60}
    cfg = EnvConfig(game=GameConfig(duration=1.2), network_input=True, extra_transforms=[edges])
    env = make_env(cfg)
    env.set_seed(0)
    roll = env.rollout(12, break_when_any_done=False)
    assert ("features", "road_edges") in roll.keys(True)
    is_init = torch.arange(12) == 0  # one episode: 1.2 s is 12 decisions
    recorded = TensorDict(pixels=roll["pixels"], is_init=is_init, batch_size=[12])
    assert torch.equal(FrameDataset(recorded, env=cfg).observation(torch.arange(3)),
                       roll["observation"][:3])  # fmt: skip
    memory = FrameReplay(capacity=50, transform=observation_transforms(cfg, offline=True))
    memory.extend(roll)
    assert memory.sample(4)["observation"].dtype == torch.uint8
    with pytest.raises(KeyError):  # not tolerant: the live env's chain must find its inputs
        observation_transforms(cfg)(TensorDict(observation=roll["observation"][:2], batch_size=[2]))
