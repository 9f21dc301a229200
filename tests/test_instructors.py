"""The instructors: scripted demonstrator, reward labeller, safety driver, keyboard."""

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pygame
import pytest
import torch

from steer_torchrl.envs import make_env
from steer_torchrl.game import GameConfig, SteerGameEnv
from steer_torchrl.game.hud import read_speed
from steer_torchrl.instructors import DriverConfig, RewardLabeller, SafetyDriver, ScriptedDriver
from steer_torchrl.instructors.keyboard import KeyboardInstructor
from steer_torchrl.session import RecordConfig
from steer_torchrl.transforms import CruiseControl


def _demo_drive(seed: int, seconds: float = 300.0) -> tuple[int, int]:
    """Drive the county track with the default demonstrator; (decisions, off-road decisions).

    Stepped on the game directly (CruiseControl's pedal logic on the HUD reading) to keep ten
    five-minute drives fast; the same driver drives the TorchRL env in the other tests.
    """
    cfg = RecordConfig()
    game = SteerGameEnv(GameConfig(track="county"))
    screen, info = game.reset(seed=seed)
    driver = ScriptedDriver(
        track="county",
        seed=seed,
        config=DriverConfig(key_noise=cfg.key_noise, reaction_delay=cfg.reaction_delay),
    )
    cruise = CruiseControl(target_kmh=cfg.demo_kmh)
    off = 0
    steps = int(seconds * 10)
    for _ in range(steps):
        steer = driver.act(info["truth"])
        pedal = int(cruise.pedal(torch.tensor([float(read_speed(screen))])))
        screen, *_, info = game.step((steer, pedal))
        off += int(not info["truth"]["on_road"])
    return steps, off


def test_demonstrator_keeps_the_county_road_5_minutes_in_9_of_10_runs():
    # Ten 5-minute drives, two processes side by side (the machines have 2 cores); spawned,
    # so that no child inherits torch's OpenMP state from a fork.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=ctx) as pool:
        drives = list(pool.map(_demo_drive, range(10)))
    clean = sum(off == 0 for _, off in drives)
    assert clean >= 9, drives


def test_demonstrator_is_a_racer_ignoring_lanes_and_inconsistent():
    env = make_env()
    env.set_seed(0)
    driver = ScriptedDriver(env, DriverConfig(key_noise=0.05), seed=0)
    rollout = env.rollout(1200, driver)
    lanes = rollout["next", "truth", "lane_index"].unique()
    assert len(lanes) >= 3  # it drives across lanes, ignoring the marks
    keys = rollout["action"].argmax(-1)
    assert len(keys.unique()) == 3


def test_reward_labeller_labels_the_designated_lane_and_visits_others():
    env = make_env()
    env.set_seed(1)
    rollout = env.rollout(1000, RewardLabeller(env, seed=1), break_when_any_done=False)
    labels = rollout["label"]
    designated = rollout["truth", "in_designated_lane"][:, 0]
    assert torch.equal(labels == 1, designated)
    assert 0.1 < designated.float().mean() < 0.9  # both kinds of state are visited


def test_reward_labeller_watches_any_policy_and_explores():
    env = make_env()
    env.set_seed(2)
    still = lambda td: td.set("action", torch.tensor([1, 0, 0]))  # noqa: E731
    rollout = env.rollout(300, RewardLabeller(env, policy=still, explore=0.2, seed=2))
    keys = rollout["action"].argmax(-1)
    assert (keys == 0).float().mean() > 0.3 and (keys != 0).any()  # the policy, perturbed


def test_safety_driver_alternates_edges_and_safe_driving():
    env = make_env()
    env.set_seed(3)
    rollout = env.rollout(3000, SafetyDriver(env, seed=3), break_when_any_done=False)
    label = rollout["label"]
    truth = rollout["truth"]
    safe = truth["on_road"][:, 0] & ~truth["wrong_way"][:, 0]
    assert torch.equal(label == 1, safe)
    frac_unsafe = (label == -1).float().mean()
    assert 0.05 < frac_unsafe < 0.6
    assert rollout["next", "done"].sum() >= 3  # it got stuck / turned around, and restarted
    # Near-edge but safe states are there too: on the road within a metre of its edge.
    offset = truth["lateral_offset"][:, 0].abs()
    assert ((offset > 7.0) & safe).sum() > 10


def test_keyboard_instructor_headless_from_posted_key_events():
    env = make_env()
    td = env.reset()
    kb = KeyboardInstructor(mode="drive", realtime=False)
    for key, expected in ((pygame.K_RIGHT, 2), (pygame.K_LEFT, 0)):
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key))
        got = int(kb(td)["action"].argmax())
        assert got == (expected if key == pygame.K_RIGHT else 0)  # both held: none
    pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_RIGHT))
    assert int(kb(td)["action"].argmax()) == 1  # left still held
    assert pygame.display.get_surface() is not None  # the live window exists (offscreen)
    labeller = KeyboardInstructor(mode="label", env=env, realtime=False)
    td = env.reset()
    assert "label" not in labeller(td.clone()).keys()
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_g))
    assert int(labeller(td.clone())["label"]) == 1
    pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_g))
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_b))
    assert int(labeller(td.clone())["label"]) == -1
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE))
    labeller(td.clone())
    assert labeller.stopped


def test_window_shows_the_screen():
    env = make_env()
    td = env.reset()
    kb = KeyboardInstructor(mode="drive", realtime=False, scale=1)
    kb(td)
    shown = pygame.surfarray.array3d(pygame.display.get_surface()).transpose(1, 0, 2)
    h, w = td["pixels"].shape[:2]
    assert shown.shape[1] == w and shown.shape[0] > h  # the status panel sits below the screen
    assert np.array_equal(shown[:h], td["pixels"].numpy())


@pytest.mark.parametrize("bad", [{"target_lan": 1}])
def test_unknown_driver_setting(bad):
    with pytest.raises(TypeError):
        ScriptedDriver(track="county", **bad)


def test_corrector_executes_the_learners_key_and_mixes_at_beta():
    from steer_torchrl.instructors import Corrector

    env = make_env()
    env.set_seed(3)

    def left(td):
        return td.set("action", torch.nn.functional.one_hot(torch.tensor(1), 3))

    rollout = env.rollout(60, Corrector(env, left, seed=3), break_when_any_done=False)
    assert set(rollout["action"].argmax(-1).tolist()) == {1}
    # The instructor's key is the scripted driver's on the same states.
    driver = ScriptedDriver(env, DriverConfig(), seed=3)
    expected = [driver.act(rollout[i]["truth"]) for i in range(60)]
    assert rollout["instructor_action"].argmax(-1).tolist() == expected
    mixed = env.rollout(200, Corrector(env, left, beta=0.5, seed=3), break_when_any_done=False)
    drove = mixed["instructor_drove"]
    assert 0.3 < drove.float().mean() < 0.7
    assert torch.equal(mixed["action"][drove], mixed["instructor_action"][drove])
    with pytest.raises(ValueError, match="probability"):
        Corrector(env, left, beta=1.5)


def test_corrector_lapses_hold_a_random_key_while_the_instructor_labels_every_state():
    from steer_torchrl.instructors import Corrector

    env = make_env()

    def straight(td):  # the learner never steers
        return td.set("action", torch.nn.functional.one_hot(torch.tensor(0), 3))

    env.set_seed(5)
    corrector = Corrector(env, straight, seed=5, lapses=0.1)
    rollout = env.rollout(300, corrector, break_when_any_done=False)
    keys = rollout["action"].argmax(-1).tolist()
    # A lapse is one steering key held for 3-8 decisions, where the learner pressed none (two
    # lapses of the same key back to back make one longer run).
    runs, i = [], 0
    while i < len(keys):
        j = i
        while j < len(keys) and keys[j] == keys[i]:
            j += 1
        if keys[i] != 0:
            runs.append(j - i)
        i = j
    inner = runs[1:-1]  # the first and last may be cut by the rollout's ends
    assert len(runs) >= 5 and corrector.lapsed == sum(runs)
    assert all(n >= 3 for n in inner) and any(n <= 8 for n in inner)
    assert not rollout["instructor_drove"].any()
    # The instructor labels every state, lapses included: its keys are its own on the states.
    driver = ScriptedDriver(env, DriverConfig(), seed=5)
    expected = [driver.act(rollout[i]["truth"]) for i in range(300)]
    assert rollout["instructor_action"].argmax(-1).tolist() == expected
    # The lapses take the car off its line: the instructor corrects more states than it would.
    env.set_seed(5)
    calm = env.rollout(300, Corrector(env, straight, seed=5), break_when_any_done=False)
    spread = rollout["truth", "lateral_offset"].abs().mean()
    assert spread > calm["truth", "lateral_offset"].abs().mean()
    with pytest.raises(ValueError, match="lapses is a probability"):
        Corrector(env, straight, lapses=2.0)


def _panel(kb):
    """The window's status panel (below the game's screen), as an RGB array."""
    shown = pygame.surfarray.array3d(pygame.display.get_surface()).transpose(1, 0, 2)
    return shown[kb._frame.shape[0] * kb.scale :]


def _has(img, colour) -> bool:
    return bool((img == np.array(colour, np.uint8)).all(-1).sum() > 100)


def test_keyboard_safety_session_drives_and_labels_together():
    from steer_torchrl.instructors.keyboard import BAD_COLOUR, GOOD_COLOUR

    env = make_env()
    td = env.reset()
    kb = KeyboardInstructor(mode="safety", realtime=False, scale=1, frames=50)
    out = kb(td.clone())  # nothing held: the person drives straight, the state is safe
    assert int(out["action"].argmax()) == 0 and int(out["label"]) == 1
    assert _has(_panel(kb), GOOD_COLOUR) and not _has(_panel(kb), BAD_COLOUR)
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RIGHT))
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_b))
    out = kb(td.clone())  # steering off the road and holding B: unsafe, in one session
    assert int(out["action"].argmax()) == 2 and int(out["label"]) == -1
    assert _has(_panel(kb), BAD_COLOUR) and not _has(_panel(kb), GOOD_COLOUR)
    pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_b))
    out = kb(td.clone())
    assert int(out["action"].argmax()) == 2 and int(out["label"]) == 1
    assert kb.frames_done == 3


def test_keyboard_label_panel_shows_the_held_label_and_not_the_recorded_screen():
    from steer_torchrl.instructors.keyboard import BAD_COLOUR, GOOD_COLOUR

    env = make_env()
    td = env.reset()
    kb = KeyboardInstructor(mode="label", env=env, realtime=False, scale=1)
    pixels = td["pixels"].clone()
    kb(td.clone())
    assert not _has(_panel(kb), GOOD_COLOUR) and not _has(_panel(kb), BAD_COLOUR)
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_g))
    out = kb(td.clone())
    assert int(out["label"]) == 1 and _has(_panel(kb), GOOD_COLOUR)
    assert torch.equal(out["pixels"], pixels)  # the panel is drawn on the window only


def test_keyboard_pause_holds_the_session_until_p_again():
    import threading
    import time

    env = make_env()
    td = env.reset()
    kb = KeyboardInstructor(mode="drive", realtime=False)
    kb(td.clone())
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_p))
    threading.Timer(
        0.5, lambda: pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_p))
    ).start()
    t0 = time.perf_counter()
    kb(td.clone())  # paused on this frame until the timer presses P again
    assert time.perf_counter() - t0 >= 0.45 and not kb.paused
    assert kb.frames_done == 2 and kb.elapsed < 0.3  # paused time is not session time
    assert pygame.K_p not in kb.held  # P is no steering key


def test_keyboard_instructor_without_a_display_is_one_user_error(monkeypatch):
    from steer_torchrl.display import NoDisplayError, choose_video_driver
    from steer_torchrl.errors import UserError

    for var in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(NoDisplayError, match="needs a display") as err:
        KeyboardInstructor(mode="drive")
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)
    assert choose_video_driver(window=False) == "offscreen"
    assert choose_video_driver(window=True, environ={"WAYLAND_DISPLAY": "wayland-0"}) is None
    assert choose_video_driver(window=True, environ={"SDL_VIDEODRIVER": "x11"}) == "x11"
