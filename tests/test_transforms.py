"""The transforms, each alone on hand-made data."""

import numpy as np
import torch
from tensordict import TensorDict

from steer_torchrl.game import GameConfig, SteerGameEnv
from steer_torchrl.game.hud import HudLayout, draw_speed
from steer_torchrl.transforms import (
    CruiseControl,
    FramePair,
    Preprocess,
    SpeedIndicatorMask,
    pair_indices,
)


def _frame(speed: float) -> np.ndarray:
    """A real game frame with the speedometer showing ``speed``."""
    env = SteerGameEnv(GameConfig(random_start=False, start_lane=1))
    env.reset(seed=0)
    car = env.car
    frame = env.screen.render(car.position, car.heading, [])
    draw_speed(frame, speed, env.layout)
    return frame


def test_preprocess_shape_range_and_colour():
    frame = torch.from_numpy(_frame(50))
    obs = Preprocess()(TensorDict(pixels=frame))["observation"]
    assert obs.shape == (3, 144, 192) and obs.dtype == torch.float32
    assert 0 <= obs.min() and obs.max() <= 1
    assert (obs[1] - obs[0]).abs().max() > 0.1  # RGB kept: grass is greener than it is red


def test_speed_mask_hides_the_speed_and_nothing_else():
    a, b = torch.from_numpy(_frame(37)), torch.from_numpy(_frame(128))
    assert not torch.equal(a, b)
    pre, mask = Preprocess(), SpeedIndicatorMask(screen_size=(288, 384))
    oa, ob = pre(TensorDict(pixels=a))["observation"], pre(TensorDict(pixels=b))["observation"]
    assert not torch.equal(oa, ob)  # the digits survive the resize...
    ma, mb = (
        mask(TensorDict(observation=oa))["observation"],
        mask(TensorDict(observation=ob))["observation"],
    )
    assert torch.equal(ma, mb)  # ...and not the mask
    x0, y0, x1, y1 = mask.box(144, 192)
    changed = (ma != oa).any(dim=0)
    inside = torch.zeros_like(changed)
    inside[y0:y1, x0:x1] = True
    assert changed.any() and not (changed & ~inside).any()
    assert inside.float().mean() < 0.03  # a small box, not the whole picture


def test_speed_mask_box_scales_with_the_native_screen():
    for h, w in ((288, 384), (768, 1024)):
        x0, y0, x1, y1 = HudLayout.for_screen(h, w).speed_box
        box = SpeedIndicatorMask(screen_size=(h, w)).box(144, 192)
        assert box[0] <= x0 * 192 / w and box[2] >= x1 * 192 / w
        assert box[1] <= y0 * 144 / h and box[3] >= y1 * 144 / h


def test_cruise_control_pedal_logic():
    cc = CruiseControl(target_kmh=50, band_kmh=1)
    speeds = torch.tensor([[-1.0], [0.0], [48.0], [49.5], [51.5], [52.5], [90.0]])
    assert cc.pedal(speeds).tolist() == [0, 1, 1, 0, 0, 2, 2]
    td = TensorDict(action=torch.tensor([0, 1, 0]), hud=TensorDict(speed=torch.tensor([30.0])))
    out = cc._inv_call(td.clone())["action"]
    assert out.tolist() == [[0, 1, 0], [0, 1, 0]]  # steer left, throttle


def test_pair_indices_respect_episode_starts():
    is_init = torch.tensor([1, 0, 0, 0, 0, 0, 0, 1, 0, 0], dtype=torch.bool)
    assert pair_indices(is_init, 5).tolist() == [0, 0, 0, 0, 0, 0, 1, 7, 7, 7]


def test_frame_pair_offline_matches_online_across_a_reset():
    frames = torch.arange(12.0).view(12, 1, 1, 1).expand(12, 3, 2, 2).clone()
    is_init = torch.zeros(12, dtype=torch.bool)
    is_init[[0, 8]] = True
    out = FramePair(gap=5)(TensorDict(observation=frames, is_init=is_init, batch_size=[12]))
    assert out["observation"][:, 0, 0, 0].tolist() == list(range(12))
    assert out["observation"][:, 3, 0, 0].tolist() == [0, 0, 0, 0, 0, 0, 1, 2, 8, 8, 8, 8]
