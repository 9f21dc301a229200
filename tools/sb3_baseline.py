"""Stable-Baselines3 baseline pieces shared by ``bench_learner.py`` and ``bench_e2e.py``.

Benchmark-only (``pip install -e .[bench]``): nothing under ``steer_torchrl/`` may import SB3
or this module. What is here:

* :class:`PaperCNNExtractor`: the paper's network as an SB3 features extractor, written out
  independently of ``steer_torchrl.models`` (plain ``nn.Conv2d``/``nn.MaxPool2d``) so SB3
  runs stock PyTorch layers. With ``net_arch=[]`` SB3's ``QNetwork`` adds the last linear
  layer (100 -> 3): the same parameters as ``PaperCNN(head="q")``; :func:`copy_paper_weights`
  loads a ``PaperCNN``'s weights into it and :func:`check_same_network` proves the match.
* :func:`make_dqn`: SB3's ``DQN`` with that network and the settings of our RL stage.
* The *fair* SB3 (``make_dqn(..., fair=True)``): SB3 given the two advantages our stage has,
  written as an SB3 user would write them. Its network's convolutions are NHWC
  (``PaperCNNExtractor(channels_last=True)``: the weights channels-last, the input converted
  in ``forward``), and R(s) is scored on the collected batch instead of per step inside the
  env: :class:`BatchedRewardReplayBuffer`, a ``ReplayBuffer`` that scores every transition
  added since its last ``sample`` in one batch before sampling (SB3 samples once per
  ``train_freq`` steps, so a batch of 4 at our update ratio).
* :class:`TorchRLGymEnv`: a ``gymnasium.Env`` over our TorchRL env (``make_rl_env``), so SB3
  steps exactly the same env work (game, preprocessing, mask, frame pair, learned R(s)).
  Observations are handed to SB3 as the env's uint8 ``[6, 144, 192]``: SB3 treats a uint8
  Box as an image and divides by 255 (``normalize_images``), as our network does, so both
  sides' networks see the same [0, 1] floats, and SB3's replay memory holds uint8.
* :class:`FrameClock`: a pass-through TorchRL transform that stamps every env step, used to
  time the steady state of both sides from the same place in the env.
"""

from __future__ import annotations

import os
import struct
import time
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.transforms import Transform

from steer_torchrl.models import CNNConfig, PaperCNN, conv_output_shape

OBS_SHAPE = (6, 144, 192)


class PaperCNNExtractor(BaseFeaturesExtractor):
    """4 x (conv 4x4 + ReLU + max-pool 2x2), flatten, FC 100 + ReLU: ``PaperCNN``'s trunk.

    Args:
        observation_space: SB3's (a uint8 Box ``[6, 144, 192]``; SB3 divides it by 255).
        cfg: the sizes; the paper's (``CNNConfig()``) by default.
        channels_last: NHWC convolutions: the conv weights channels-last and the input
            converted first (oneDNN's convolutions with so few channels prefer NHWC).
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        cfg: CNNConfig | None = None,
        channels_last: bool = False,
    ) -> None:
        cfg = cfg or CNNConfig()
        super().__init__(observation_space, features_dim=cfg.fc_units)
        layers: list[nn.Module] = []
        c_in = cfg.in_channels
        for c_out in cfg.conv_channels:
            layers += [nn.Conv2d(c_in, c_out, cfg.kernel_size), nn.ReLU()]
            layers.append(nn.MaxPool2d(cfg.pool_size))
            c_in = c_out
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        c, h, w = conv_output_shape(cfg)
        self.linear = nn.Sequential(nn.Linear(c * h * w, cfg.fc_units), nn.ReLU())
        self.channels_last = channels_last
        if channels_last:
            self.cnn.to(memory_format=torch.channels_last)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            observations = observations.contiguous(memory_format=torch.channels_last)
        return self.linear(self.cnn(observations))


def policy_kwargs(cfg: CNNConfig | None = None, channels_last: bool = False) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` giving ``QNetwork`` = extractor + ``Linear(100, 3)``."""
    return {
        "features_extractor_class": PaperCNNExtractor,
        "features_extractor_kwargs": {"cfg": cfg or CNNConfig(), "channels_last": channels_last},
        "net_arch": [],
        "normalize_images": True,
    }


def _paper_to_sb3_names(q_net: nn.Module) -> dict[str, str]:
    """``PaperCNN`` parameter name -> SB3 ``QNetwork`` parameter name."""
    convs = [i for i, m in enumerate(q_net.features_extractor.cnn) if isinstance(m, nn.Conv2d)]
    names = {}
    for p in ("weight", "bias"):
        for k, i in enumerate(convs, start=1):
            names[f"features.conv{k}.{p}"] = f"features_extractor.cnn.{i}.{p}"
        names[f"fc.{p}"] = f"features_extractor.linear.0.{p}"
        names[f"head.{p}"] = f"q_net.0.{p}"
    return names


def copy_paper_weights(model: DQN, q: PaperCNN) -> None:
    """Load ``q``'s weights into SB3's online and target Q-networks."""
    names = _paper_to_sb3_names(model.q_net)
    src = q.state_dict()
    state = {names[k]: v.detach().clone().contiguous() for k, v in src.items()}
    for net in (model.q_net, model.q_net_target):
        net.load_state_dict(state, strict=True)


def check_same_network(model: DQN, q: PaperCNN, batch: int = 4) -> dict[str, float]:
    """Parameter counts of both (must match) and the largest output gap on one uint8 batch."""
    n_ours = sum(p.numel() for p in q.parameters())
    n_sb3 = sum(p.numel() for p in model.q_net.parameters())
    if n_ours != n_sb3:
        raise AssertionError(f"parameter counts differ: ours {n_ours}, SB3 {n_sb3}")
    ref = PaperCNN(q.cfg)  # a copy: the caller's network keeps its training state
    ref.load_state_dict(q.state_dict())
    ref.eval()
    copy_paper_weights(model, ref)
    g = torch.Generator().manual_seed(0)
    u8 = torch.randint(0, 256, (batch, *OBS_SHAPE), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        ours = ref(u8.float() / 255.0)
        theirs = model.q_net(u8)  # SB3 preprocesses: float() / 255
    return {
        "params_ours": n_ours,
        "params_sb3": n_sb3,
        "max_abs_output_diff": float((ours - theirs).abs().max()),
    }


class BatchedRewardReplayBuffer(ReplayBuffer):
    """SB3's ``ReplayBuffer`` that pays R(s) per collected batch rather than per env step.

    ``add`` stores the transition with the env's reward and remembers its slot; ``sample``
    first scores every slot added since the last sample with ``reward_net`` on its
    observation s_t, in one batch, and writes R(s_t) as the reward. The values are those of
    an env that computes R(s_t) each step (the paper's reward of the state acted in). Needs
    ``optimize_memory_usage=True`` or not, either way (it reads ``observations[slot]``, s_t).

    Args:
        reward_net: R, from uint8 observations ``[n, 6, 144, 192]`` to ``[n, 1]``.
        The rest: SB3's ``ReplayBuffer``'s.
    """

    def __init__(self, *args: Any, reward_net: nn.Module, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.reward_net = reward_net
        self._unscored: list[int] = []

    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        self._unscored.append(self.pos)
        super().add(obs, next_obs, action, reward, done, infos)

    def score(self) -> None:
        """R(s) of every transition added since the last call, as one batch."""
        if not self._unscored:
            return
        slots = np.asarray(self._unscored)
        self._unscored = []
        with torch.no_grad():
            r = self.reward_net(torch.from_numpy(self.observations[slots, 0]))
        self.rewards[slots, 0] = r.reshape(-1).numpy()

    def sample(self, batch_size: int, env=None):
        self.score()
        return super().sample(batch_size, env)


def make_dqn(
    env: gym.Env,
    fair: bool = False,
    reward_net: nn.Module | None = None,
    **overrides: Any,
) -> DQN:
    """SB3 DQN with the paper's network and our RL stage's settings (override any of them).

    Defaults: buffer 5000, batch 32, gamma 0.9, Adam lr 1e-4, epsilon 0.05 constant, one
    update per 4 env steps, ``optimize_memory_usage`` (one uint8 copy of each observation).
    SB3's own choices stay: vanilla DQN target (max of the target network, not double DQN),
    Huber loss, gradient-norm clipping at 10.

    ``fair``: NHWC convolutions (``PaperCNNExtractor(channels_last=True)``), and, with
    ``reward_net``, R scored per collected batch (:class:`BatchedRewardReplayBuffer`; the env
    then pays no R itself: build it without one).
    """
    kwargs: dict[str, Any] = {
        "policy": "CnnPolicy",
        "env": env,
        "learning_rate": 1e-4,
        "buffer_size": 5000,
        "learning_starts": 200,
        "batch_size": 32,
        "gamma": 0.9,
        "train_freq": 4,
        "gradient_steps": 1,
        "target_update_interval": 4000,
        "exploration_initial_eps": 0.05,
        "exploration_final_eps": 0.05,
        "optimize_memory_usage": True,
        "replay_buffer_kwargs": {"handle_timeout_termination": False},
        "policy_kwargs": policy_kwargs(channels_last=fair),
        "device": "cpu",
        "verbose": 0,
        "seed": 0,
    }
    if reward_net is not None:
        kwargs["replay_buffer_class"] = BatchedRewardReplayBuffer
        kwargs["replay_buffer_kwargs"] = {
            **kwargs["replay_buffer_kwargs"],
            "reward_net": reward_net,
        }
    kwargs.update(overrides)
    model = DQN(**kwargs)
    model.set_logger(configure(None, [""]))  # train() logs; learn() would set this up too
    return model


class BoxEnv(gym.Env):
    """A do-nothing env with the RL stage's spaces, for building a DQN without the game."""

    observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(OBS_SHAPE, np.uint8), {}

    def step(self, action):
        return np.zeros(OBS_SHAPE, np.uint8), 0.0, False, False, {}


class TorchRLGymEnv(gym.Env):
    """``gymnasium.Env`` over a TorchRL env with a one-hot ``action`` and float ``observation``.

    Steps with ``step_and_maybe_reset``, as TorchRL's collector does, so the TorchRL side's
    work per frame is the same for SB3 as for our stage; SB3's own ``reset()`` after an
    episode's end then returns the already-reset observation instead of resetting twice.

    Args:
        env: e.g. ``make_rl_env(cfg, reward_net)``; uint8 ``observation``, reward ``[1]``,
            ``terminated`` and ``truncated`` flags.
        n_actions: size of the one-hot action.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, env, n_actions: int = 3) -> None:
        self.env = env
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
        self.action_space = gym.spaces.Discrete(n_actions)
        dtype = env.full_action_spec["action"].dtype
        self._keys = torch.eye(n_actions, dtype=dtype)
        self._td: TensorDictBase | None = None
        self._fresh = False  # _td is an episode's first state, not yet acted in
        self.episodes_ended = 0

    @staticmethod
    def _obs(td: TensorDictBase) -> np.ndarray:
        return td.get("observation").numpy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        if self._td is None or not self._fresh or seed is not None:
            self._td = self.env.reset()
        self._fresh = False
        return self._obs(self._td), {}

    def step(self, action):
        self._td.set("action", self._keys[int(action)])
        td, self._td = self.env.step_and_maybe_reset(self._td)
        nxt = td.get("next")
        terminated = bool(nxt.get("terminated"))
        truncated = bool(nxt.get("truncated", torch.zeros(1, dtype=torch.bool)))
        done = bool(nxt.get("done")) or terminated or truncated
        self._fresh = done
        self.episodes_ended += done
        obs = self._obs(nxt)  # s_{t+1}: the terminal state when the episode ended
        return obs, float(nxt.get("reward")), terminated, truncated and not terminated, {}

    def close(self) -> None:
        self.env.close()


class FrameClock(Transform):
    """Pass-through transform recording ``time.perf_counter()`` at every env step.

    Append it through ``EnvConfig.extra_transforms`` (``{"_target_":
    "sb3_baseline.FrameClock", "path": "..."}``) so both benchmarked stacks carry it. Each stamp
    is appended to ``path`` as a float64, so an env stepped in a collector's worker process is
    timed like one stepped here (``perf_counter`` is CLOCK_MONOTONIC, one clock for every
    process on Linux); :meth:`read` returns them. Without ``path`` it records nothing.
    """

    def __init__(self, path: str | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.path = path
        self._fd: int | None = None

    @staticmethod
    def read(path: str) -> list[float]:
        """The stamps appended to ``path`` so far, in order."""
        with open(path, "rb") as f:
            data = f.read()
        return list(struct.unpack(f"{len(data) // 8}d", data[: len(data) // 8 * 8]))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.path is not None:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.write(self._fd, struct.pack("d", time.perf_counter()))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return tensordict_reset
