"""LearnedReward: the reward of the RL stage is the reward network's R(s) (paper section 5)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from steer_torchrl.devices import module_device, to_device

__all__ = ["LearnedReward", "LearnedRewardConfig", "run_frozen"]


def run_frozen(net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """``net(obs)`` as inference: no graph, dropout off, float32 out.

    The networks a transform holds are judges, not learners: a TorchRL env never calls
    ``.eval()`` on them and dropout would make every score noisy, so this forces eval mode.
    ``obs`` goes to the network's device (``device=cuda``) and the output comes back to
    ``obs``'s.
    """
    if net.training:
        net.eval()
    with torch.no_grad():
        out = net(to_device(obs, module_device(net, obs.device)))
    return out.to(device=obs.device, dtype=torch.float32)


class LearnedReward(Transform):
    """Write ``R(s_t)`` as the reward of the transition ``(s_t, a_t, s_{t+1})``.

    The game gives no reward; the paper's agent is paid by its reward network: "the reward
    received after taking action a in state s is the instantaneous reward obtained from the
    reward network for state s". So the reward is R of the state *acted in*, ``s_t`` (the
    root ``observation`` of a transition), never of the state reached. Both uses below follow
    that rule, so a replay buffer scoring sampled transitions gives what the env gave.

    * In a ``TransformedEnv`` (append it after FramePair), ``_step`` scores the root
      ``observation`` of the step and writes ``("next", "reward")``; the reward spec becomes
      ``Bounded(-1, 1)``, R's tanh range. One forward pass per decision.
    * As a replay-buffer transform (or called directly), ``forward`` scores a whole batch of
      transitions at once and writes ``("next", "reward")``.

    Inference runs under ``torch.no_grad()`` with the network in eval mode (see
    :func:`run_frozen`). The network is a submodule, so ``.to(device)`` moves it.

    Keys: reads ``observation`` (``[..., 6, 144, 192]``); writes ``("next", "reward")``
    (float32 ``[..., 1]``).

    Args:
        reward_net: R, a module from observation to ``[..., 1]`` in [-1, 1], e.g.
            ``PaperCNN(head="reward")`` or the network of ``load_network("reward.pt")``.
        in_key: the observation key.
        out_key: the reward key (under ``"next"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.models import PaperCNN
        >>> from steer_torchrl.transforms import LearnedReward
        >>> t = LearnedReward(PaperCNN(head="reward"))
        >>> batch = TensorDict(observation=torch.rand(4, 6, 144, 192), batch_size=[4])
        >>> t(batch)["next", "reward"].shape
        torch.Size([4, 1])
        >>> from steer_torchrl.envs import make_env
        >>> env = make_env(network_input=True).append_transform(t)
        >>> env.rollout(2)["next", "reward"].shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        reward_net: nn.Module,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "reward",
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.reward_net = reward_net.eval()

    def train(self, mode: bool = True) -> LearnedReward:
        # An env's .train() must not switch R's dropout on.
        super().train(mode)
        self.reward_net.eval()
        return self

    def reward(self, obs: torch.Tensor) -> torch.Tensor:
        """R(obs), ``[..., 1]``, for any leading batch dims."""
        return run_frozen(self.reward_net, obs)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # R scores the state acted in (root), which only _step sees: nothing to do on s_{t+1}.
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_keys[0], self.reward(tensordict.get(self.in_keys[0])))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score a batch of transitions: ``("next", reward) = R(observation)``."""
        tensordict.set(("next", self.out_keys[0]), self.reward(tensordict.get(self.in_keys[0])))
        return tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        key = self.out_keys[0]
        shape = reward_spec[key].shape if key in reward_spec.keys(True) else (1,)
        device = reward_spec.device
        reward_spec[key] = Bounded(-1.0, 1.0, shape=shape, dtype=torch.float32, device=device)
        return reward_spec


@dataclass
class LearnedRewardConfig:
    """TorchRL config of :class:`LearnedReward` (``transform/steer_learned_reward``), R from
    ``path``, a ``reward.pt`` that stage 3 wrote.

    Built by :func:`~steer_torchrl.artifacts.learned_reward_from_artifact`. A virtual
    subclass of TorchRL's ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register`
    has run, so that importing this module leaves TorchRL's config package and Hydra's
    ConfigStore alone.

    Examples:
        >>> import tempfile
        >>> from hydra.utils import instantiate
        >>> from steer_torchrl.models import PaperCNN
        >>> from steer_torchrl.artifacts import save_network
        >>> path = save_network(PaperCNN(head="reward"), tempfile.mkdtemp() + "/r.pt", "reward")
        >>> type(instantiate(LearnedRewardConfig(path=str(path)))).__name__
        'LearnedReward'
    """

    path: str = MISSING
    in_key: str = "observation"
    out_key: str = "reward"
    _target_: str = "steer_torchrl.artifacts.learned_reward_from_artifact"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
