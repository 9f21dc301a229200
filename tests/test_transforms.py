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
    obs = Preprocess()(TensorDict(pixels=frame))["frame"]
    assert obs.shape == (3, 144, 192) and obs.dtype == torch.uint8  # the network divides
    assert obs.max() > 200 and obs.min() < 50  # the full range, not rescaled
    rg = obs[1].int() - obs[0].int()
    assert rg.abs().max() > 25  # RGB kept: grass is greener than it is red


def test_speed_mask_hides_the_speed_and_nothing_else():
    a, b = torch.from_numpy(_frame(37)), torch.from_numpy(_frame(128))
    assert not torch.equal(a, b)
    pre, mask = Preprocess(), SpeedIndicatorMask(screen_size=(288, 384))
    oa, ob = pre(TensorDict(pixels=a))["frame"], pre(TensorDict(pixels=b))["frame"]
    assert not torch.equal(oa, ob)  # the digits survive the resize...
    ma, mb = mask(TensorDict(frame=oa))["frame"], mask(TensorDict(frame=ob))["frame"]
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
    out = FramePair(gap=5)(TensorDict(frame=frames, is_init=is_init, batch_size=[12]))
    assert out["observation"][:, 0, 0, 0].tolist() == list(range(12))
    assert out["observation"][:, 3, 0, 0].tolist() == [0, 0, 0, 0, 0, 0, 1, 2, 8, 8, 8, 8]


def test_frame_pair_online_ring_matches_offline_with_a_partial_reset():
    # Two envs stepping together; env 1 alone is reset at t = 8. The circular ring must give
    # each env the frame 5 steps earlier in its own episode, as FramePair.forward does.
    fp, gap, T = FramePair(gap=5), 5, 20
    frames = torch.arange(2 * T, dtype=torch.float32).view(T, 2, 1, 1, 1).expand(T, 2, 3, 2, 2)
    is_init = torch.zeros(T, 2, dtype=torch.bool)
    is_init[0] = True
    is_init[8, 1] = True
    online = [fp._reset(None, TensorDict(frame=frames[0].clone(), batch_size=[2]))]
    for t in range(1, T):
        td = TensorDict(frame=frames[t].clone(), batch_size=[2])
        if not is_init[t].any():
            online.append(fp._call(td))
            continue
        # As TorchRL does it: every env steps (env 1 to a terminal frame, -1), then env 1
        # alone is reset and env 0's observation is passed through unchanged.
        terminal = td.clone()
        terminal["frame"][1] = -1.0
        stepped = fp._call(terminal)["observation"]
        out = fp._reset(TensorDict(_reset=is_init[t], batch_size=[2]), td)
        assert torch.equal(out["observation"][0], stepped[0])
        online.append(out)
    online = torch.stack([o["observation"] for o in online])
    for env in range(2):
        td = TensorDict(frame=frames[:, env], is_init=is_init[:, env], batch_size=[T])
        offline = FramePair(gap=gap)(td)["observation"]
        assert torch.equal(online[:, env], offline), env
