"""make_env: the pixels-only TorchRL env, its specs, its transforms in the loop."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from steer_torchrl.envs import EnvConfig, TruthReader, make_env, network_input_transforms
from steer_torchrl.game import TRACK_SPECS, TRUTH_KEYS, GameConfig
from steer_torchrl.game.hud import read_speed
from steer_torchrl.instructors import ScriptedDriver
from steer_torchrl.transforms import RESTART_STUCK, RESTART_WRONG_WAY


@pytest.mark.parametrize("network_input", [False, True])
def test_check_env_specs(network_input):
    env = make_env(network_input=network_input)
    check_env_specs(env)
    assert env.action_spec.shape == (3,)
    assert env.observation_spec["pixels"].shape == (288, 384, 3)
    if network_input:
        assert env.observation_spec["observation"].shape == (6, 144, 192)
        assert env.observation_spec["observation"].dtype == torch.uint8  # the network divides
        assert env.observation_spec["frame"].shape == (3, 144, 192)


def test_truth_comes_from_info_through_the_info_dict_reader():
    # The gym game's observation is the screen alone; TorchRL's info-dict reader puts
    # info["truth"] back under ("truth", ...), on the specs, at reset and at every step.
    env = make_env(network_input=True)
    base = env.base_env
    assert not isinstance(base._env.observation_space, gym.spaces.Dict)
    assert [type(r) for r in base.info_dict_reader] == [TruthReader]
    truth_keys = {("truth", k) for k in TRUTH_KEYS}
    assert set(env.observation_spec.keys(True, True)) == {
        "pixels",
        ("hud", "speed"),
        "restart_reason",
        "frame",
        "observation",
        *truth_keys,
    }
    for k in TRUTH_KEYS:
        assert env.observation_spec["truth", k].shape == (1,)
    assert env.observation_spec["truth", "lane_index"].dtype == torch.int64
    assert env.observation_spec["truth", "on_road"].dtype == torch.bool
    assert env.observation_spec["truth", "speed"].dtype == torch.float32
    env.set_seed(0)
    rollout = env.rollout(30, break_when_any_done=False)
    assert env.observation_spec["truth"].is_in(rollout[0]["truth"])
    game = base._env
    truth = game._truth()  # the game's state now, as info last carried it (events aside)
    for k in set(TRUTH_KEYS) - {"off_road_event", "crash_event"}:
        assert rollout[-1]["next", "truth", k].item() == pytest.approx(truth[k].item(), abs=1e-6)
    assert rollout["next", "truth", "speed"].std() > 0  # it moves: read every step


@pytest.mark.parametrize("track", sorted(TRACK_SPECS))
def test_200_step_rollout_on_every_track_with_real_frames(track):
    env = make_env(game=GameConfig(track=track), restart=False)
    env.set_seed(0)
    rollout = env.rollout(200, ScriptedDriver(env, seed=0))
    assert rollout.shape == (200,)
    pixels = rollout["next", "pixels"]
    assert pixels.dtype == torch.uint8
    # Not blank: every frame has road, grass and marks (many distinct colours, real spread).
    for f in pixels[::50]:
        assert f.float().std() > 20
        assert len(torch.unique(f.reshape(-1, 3), dim=0)) > 20
    # The view moves: consecutive frames differ.
    assert (pixels[1:].float() - pixels[:-1].float()).abs().mean(dim=(1, 2, 3)).min() > 0


def test_hud_speed_from_pixels_equals_true_speed_on_500_frames():
    # Vary the speed over its range with throttle/brake phases on the raw game.
    env = make_env(
        cruise_kmh=0,
        restart=False,
        game=GameConfig(start_speed_kmh=0, random_start=False, start_lane=1),
    )
    driver = ScriptedDriver(env, seed=1, target_lane=1)
    td = env.reset()
    read, true = [], []
    for i in range(500):
        td = driver(td)
        pedal = 1 if (i // 60) % 2 == 0 else (2 if i % 3 == 0 else 0)
        td["action"] = torch.stack(
            [td["action"], torch.nn.functional.one_hot(torch.tensor(pedal), 3)]
        )
        td = env.step(td)["next"]
        read.append(int(read_speed(td["pixels"])))
        true.append(int(round(float(td["truth", "speed"]))))
    read, true = np.array(read), np.array(true)
    assert true.max() - true.min() > 40  # varied speeds
    assert (read == true).mean() >= 0.99


def test_cruise_control_holds_50_from_5s_after_reset():
    for start in (0.0, 80.0):
        env = make_env(game=GameConfig(start_speed_kmh=start, start_lane=1))
        env.set_seed(0)
        rollout = env.rollout(600, ScriptedDriver(env, seed=0, target_lane=1))
        speed = rollout["next", "truth", "speed"][:, 0]
        assert speed.shape[0] == 600
        after = speed[50:]  # 5 s at 10 decisions per second
        assert after.min() >= 47 and after.max() <= 53, (start, after.min(), after.max())
        # CruiseControl read the speed off the HUD, not from truth: the two agree.
        assert torch.equal(rollout["next", "hud", "speed"][:, 0], speed.round())


def test_restart_detector_fires_on_a_stuck_car():
    env = make_env(game=GameConfig(random_start=False, start_lane=0))
    td = env.reset()
    right = torch.tensor([0, 0, 1])
    for step in range(300):
        td["action"] = right if step < 15 else torch.tensor([1, 0, 0])
        td = env.step(td)
        if td["next", "done"].item():
            break
        td = td["next"]
    assert td["next", "restart_reason"].item() == RESTART_STUCK
    assert not td["next", "truth", "on_road"].item()
    assert td["next", "truth", "speed"].item() == 0


def test_restart_detector_fires_on_a_car_turned_around():
    env = make_env(game=GameConfig(random_start=False, start_lane=1, start_heading_deg=180))
    rollout = env.rollout(50)
    assert rollout["next", "done"][-1].item()
    assert rollout["next", "restart_reason"][-1].item() == RESTART_WRONG_WAY
    assert rollout.shape[0] <= 6  # within the 0.5 s patience


def test_restart_detector_quiet_during_60s_of_normal_driving():
    env = make_env()
    env.set_seed(4)
    rollout = env.rollout(600, ScriptedDriver(env, seed=4), break_when_any_done=True)
    assert rollout.shape[0] == 600
    assert not rollout["next", "done"].any()


def test_frame_pair_halves_are_exactly_5_decisions_apart():
    env = make_env(network_input=True, restart=False)
    env.set_seed(0)
    rollout = env.rollout(30, ScriptedDriver(env, seed=0))
    obs = torch.cat([rollout["observation"][:1], rollout["next", "observation"]])  # t = 0..30
    now, before = obs[:, :3], obs[:, 3:]
    # The frames can be told apart: no two of the first 30 are equal.
    flat = now.reshape(now.shape[0], -1).float()
    assert (torch.cdist(flat[:30], flat[:30]) + torch.eye(30) * 1e9).min() > 0
    for t in range(obs.shape[0]):
        assert torch.equal(before[t], now[max(0, t - 5)]), t


def test_truth_never_reaches_the_observation():
    env = make_env(network_input=True)
    env.set_seed(0)
    rollout = env.rollout(20, ScriptedDriver(env, seed=0))
    # No transform of the agent's side reads a truth key.
    for t in env.transform:
        for key in list(t.in_keys) + list(getattr(t, "in_keys_inv", [])):
            assert "truth" not in (key if isinstance(key, tuple) else (key,)), t
    # The observation is a function of the pixels alone: recompute it offline from pixels only.
    pixels = torch.cat([rollout["pixels"][:1], rollout["next", "pixels"]])
    is_init = torch.zeros(pixels.shape[0], dtype=torch.bool)
    is_init[0] = True
    td = TensorDict(pixels=pixels, is_init=is_init, batch_size=[pixels.shape[0]])
    offline = network_input_transforms(EnvConfig())(td)["observation"]
    live = torch.cat([rollout["observation"][:1], rollout["next", "observation"]])
    assert torch.equal(offline, live)
    # And scrambling the truth changes nothing in it.
    td2 = td.clone()
    td2["truth"] = torch.cat([rollout["truth"][:1], rollout["next", "truth"]]).apply(
        torch.zeros_like
    )
    assert torch.equal(network_input_transforms(EnvConfig())(td2)["observation"], live)


def test_unknown_env_key_is_an_error_naming_the_allowed_keys():
    with pytest.raises(KeyError, match="allowed"):
        make_env({"game": {"trak": "county"}})
    with pytest.raises(KeyError, match="unknown track"):
        make_env({"game": {"track": "monza"}})
