"""FrozenTrunk: a frozen network's first conv blocks as an env transform, writing ``features``.

Like TorchRL's ``R3MTransform`` and ``VIPTransform``, which put a frozen encoder in the env,
this computes the frozen trunk of stage 5's fast path (``rl.frozen_layers``) once per
observation where the env steps, so that a learner (and a replay memory,
:class:`~steer_torchrl.rl.replay.FeatureReplay`, which reads ``("next", "features")`` where a
batch carries it) works on features only. Stage 5 itself taps the trunk off the agent's fused
pass instead (:class:`~steer_torchrl.rl.agent.SafeAgent`'s ``trunk_layers``), where S's conv1
shares the call: measured faster per decision (``tools/bench_trunk.py``; BENCHMARKS.md, "The
frozen-trunk fast path"). This transform is for other pipelines. It lives with the models,
not in :mod:`steer_torchrl.transforms`, because it holds one (transforms know no models).
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import ObservationTransform

from steer_torchrl.devices import module_device, to_device
from steer_torchrl.models.cnn import PaperCNN, feature_shape
from steer_torchrl.models.modules import FEATURES_KEY

__all__ = ["FrozenTrunk"]


class FrozenTrunk(ObservationTransform):
    """``features`` = the first ``blocks`` conv blocks of ``net`` on ``observation``.

    Keys: reads ``observation`` (``[..., 6, 144, 192]``, uint8 or float); writes
    ``features`` (float32 ``[..., c, h, w]``: ``16 x 6 x 9`` after all four blocks), at
    reset and at every step. Inference: no graph, ``net`` in eval mode, on ``net``'s device.

    Args:
        net: the network whose trunk it is (e.g. P, or Q initialised from P).
        blocks: conv blocks (1-4) of the trunk.
        in_key, out_key: the observation and feature keys.

    Examples:
        >>> import torch
        >>> from steer_torchrl.envs import make_env
        >>> from steer_torchrl.models import PaperCNN
        >>> p = PaperCNN(head="policy")
        >>> env = make_env(network_input=True).append_transform(FrozenTrunk(p, 4))
        >>> td = env.rollout(2)
        >>> td["features"].shape, td["next", "features"].shape
        (torch.Size([2, 16, 6, 9]), torch.Size([2, 16, 6, 9]))
        >>> torch.allclose(td["features"][0], p.features_at(td["observation"][0], 4))
        True
    """

    def __init__(
        self,
        net: PaperCNN,
        blocks: int = 4,
        in_key: NestedKey = "observation",
        out_key: NestedKey = FEATURES_KEY,
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.shape = feature_shape(net.cfg, blocks)  # checks blocks
        if blocks < 1:
            raise ValueError("FrozenTrunk needs at least one conv block (blocks >= 1)")
        self.net, self.blocks = net.eval().requires_grad_(False), int(blocks)

    def train(self, mode: bool = True) -> FrozenTrunk:
        super().train(mode)
        self.net.eval()  # a frozen judge: never dropout
        return self

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            z = self.net.features_at(
                to_device(obs, module_device(self.net, obs.device)), self.blocks
            )
        return z.to(device=obs.device, dtype=torch.float32)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*obs.shape[:-3], *self.shape), dtype=torch.float32, device=obs.device
        )
        return observation_spec
