"""Stage 5 on TorchRL's ``DQNTrainer``, from a YAML in TorchRL's own config schema.

As TorchRL's ``sota-implementations/*_trainer/train.py``: the trainer is built from
``config.yaml`` by ``hydra.utils.instantiate`` and trained. Our parts come in as TorchRL config
entries (``steer_torchrl.torchrl_configs.register``).

    python examples/torchrl_trainer/train.py                          # runs/quickstart's P, R, S
    python examples/torchrl_trainer/train.py paths.run=$PWD/runs/paper stage5.frames=30000
"""

import hydra
from torchrl.trainers.algorithms.configs import *  # noqa: F401, F403  (TorchRL's own configs)

from steer_torchrl.display import use_video_driver
from steer_torchrl.torchrl_configs import register

use_video_driver(window=False)  # the game renders offscreen
register()  # env/steer_game, transform/steer_*, replay_buffer/steer_frame_pair, hook/steer_*


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg):
    trainer = hydra.utils.instantiate(cfg.trainer)
    trainer.train()


if __name__ == "__main__":
    main()
