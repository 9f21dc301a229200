"""Figure for the README: each track's map and what the agent sees (native screen, network input).

Usage:
    python tools/plot_tracks.py --out docs/img/tracks.png
"""

from __future__ import annotations

import argparse

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from steer_torchrl.envs import EnvConfig, network_input_transforms  # noqa: E402
from steer_torchrl.game import TRACK_SPECS, GameConfig, SteerGameEnv  # noqa: E402
from steer_torchrl.game.dynamics import PEDAL_NONE, STEER_NONE  # noqa: E402


def panel(name: str) -> np.ndarray:
    env = SteerGameEnv(GameConfig(track=name, random_start=True, start_lane=1))
    env.reset(seed=3)
    for _ in range(6):
        screen, *_ = env.step((STEER_NONE, PEDAL_NONE))  # the observation is the screen
    td = TensorDict(pixels=torch.from_numpy(screen)[None], batch_size=[1])
    net = network_input_transforms(EnvConfig())(td)["observation"][0, :3]
    net = (net.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    m = env.screen.map
    scale = 288 / m.shape[0]
    small = cv2.resize(m, (int(m.shape[1] * scale), 288), interpolation=cv2.INTER_AREA)
    net = cv2.resize(net, (384, 288), interpolation=cv2.INTER_NEAREST)
    row = np.concatenate(
        [
            small,
            np.full((288, 8, 3), 255, np.uint8),
            screen,
            np.full((288, 8, 3), 255, np.uint8),
            net,
        ],
        axis=1,
    )
    cv2.putText(row, name, (6, 280), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="docs/img/tracks.png")
    args = parser.parse_args()
    rows = [panel(n) for n in TRACK_SPECS]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 8), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    cv2.imwrite(args.out, np.concatenate(rows)[..., ::-1])
    print(args.out)


if __name__ == "__main__":
    main()
