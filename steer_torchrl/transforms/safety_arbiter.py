"""SafetyArbiter: in unsafe states the safe policy drives (paper section 5.1, "Safety Network")."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs.transforms import Transform

from steer_torchrl.transforms._common import reset_mask
from steer_torchrl.transforms.learned_reward import run_frozen

__all__ = [
    "SCORE_KEY",
    "TAKEOVER_KEY",
    "SafetyArbiter",
    "SafetyArbiterConfig",
    "greedy_keys",
    "takeover_rule",
]

SCORE_KEY = ("safety", "score")
TAKEOVER_KEY = ("safety", "takeover")


def greedy_keys(policy_net: nn.Module, obs: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The one-hot argmax key of a policy network's logits (P driving greedily)."""
    logits = run_frozen(policy_net, obs)
    return nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).to(dtype)


def takeover_rule(
    score: torch.Tensor, hold_left: torch.Tensor, threshold: float, hold: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The safety module's decision for new states: ``(takeover [..., 1], new hold counters)``.

    P drives where ``S < threshold``, and for ``hold`` more decisions after S recovers.
    ``hold_left`` (long, the batch's shape) counts the decisions still held. Shared by
    :class:`SafetyArbiter` (in the env) and the RL stage's driver (in the policy).
    """
    unsafe = score.squeeze(-1) < threshold
    takeover = unsafe | (hold_left > 0)
    new_left = torch.where(unsafe, torch.full_like(hold_left, hold), (hold_left - 1).clamp_min(0))
    return takeover.unsqueeze(-1), new_left


class SafetyArbiter(Transform):
    """Hand the keys to the safe policy while the safety network says the state is unsafe.

    The paper's driving policy is P_safety "if S < threshold", Q otherwise, and the safe
    policy "takes control of the car until it is out of danger"; P_safety is the imitation
    policy P. Here P presses its greedy key while ``S(s) < threshold`` and, with ``hold=k``,
    for ``k`` more decisions after S recovers (``hold=0`` is the paper's equation as printed).

    How it fits a ``TransformedEnv`` (append it after FramePair and after CruiseControl):

    * ``_reset`` / ``_call`` score each new state (``S(s_{t+1})``) and decide there whether P
      will drive in it (the decision needs only S and the hold counter, not the agent's key):
      they write ``("safety", "score")`` and ``("safety", "takeover")`` as observations, so
      the stored transition at ``t`` holds S and the takeover flag of ``s_t``.
    * ``_inv_call`` runs before the step: where ``takeover`` is set it overwrites the agent's
      ``action`` with P's key. TorchRL's ``Compose.inv`` works on a shallow clone of the
      step's tensordict (and calls each transform's ``_inv_call``, so overriding ``inv`` as
      ``ActionDiscretizer`` does would not help inside a Compose): setting a new tensor would
      reach the game but not the rollout. The key is therefore written *in place* into the
      action tensor, which the clone shares with the rollout / collector tensordict, so the
      transition stores the key actually pressed. Compose runs inverses last-to-first, so
      this runs before CruiseControl's, which then turns the pressed 3-key one-hot into the
      game's (steer, pedal) action on its own clone; ``action`` stays the 3-key one-hot.

    Keys: reads ``observation``; writes ``("safety", "score")`` (float32 ``[..., 1]``) and
    ``("safety", "takeover")`` (bool ``[..., 1]``); inverse: reads ``("safety", "takeover")``
    and ``observation``, overwrites ``action`` (one-hot ``[..., 3]``) in place.

    Args:
        safety_net: S, from observation to ``[..., 1]`` in [-1, 1] (1 = safest).
        safe_policy: P, from observation to ``[..., 3]`` logits; its argmax is pressed.
        threshold: S below it is unsafe (stage 4 stores it in ``safety.pt``'s ``extra``).
        hold: decisions P keeps driving after S recovers.
        in_key, action_key: the observation and action keys.

    Examples:
        >>> import torch
        >>> from steer_torchrl.envs import make_env
        >>> from steer_torchrl.models import PaperCNN
        >>> from steer_torchrl.transforms import SafetyArbiter
        >>> arbiter = SafetyArbiter(PaperCNN(head="safety"), PaperCNN(head="policy"), 2.0)
        >>> env = make_env(network_input=True).append_transform(arbiter)
        >>> td = env.rollout(3)  # S < 2 always: P drives every decision
        >>> bool(td["safety", "takeover"].all())
        True
    """

    def __init__(
        self,
        safety_net: nn.Module,
        safe_policy: nn.Module,
        threshold: float,
        hold: int = 0,
        in_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[SCORE_KEY, TAKEOVER_KEY])
        if hold < 0:
            raise ValueError(f"hold must be >= 0 decisions, got {hold}")
        self.safety_net = safety_net.eval()
        self.safe_policy = safe_policy.eval()
        self.threshold = float(threshold)
        self.hold = int(hold)
        self.action_key = action_key
        # Decisions P still drives after S recovered, per env (shape: the env's batch).
        self.register_buffer("_hold_left", torch.zeros((), dtype=torch.long))

    def train(self, mode: bool = True) -> SafetyArbiter:
        super().train(mode)
        self.safety_net.eval()
        self.safe_policy.eval()
        return self

    def score(self, obs: torch.Tensor) -> torch.Tensor:
        """S(obs), ``[..., 1]``."""
        return run_frozen(self.safety_net, obs)

    def _decide(self, score: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
        """Takeover flags ``[..., 1]`` for new states; advances the hold counter where ``update``."""
        left = self._hold_left
        if left.shape != score.shape[:-1]:
            left = self._hold_left = torch.zeros(
                score.shape[:-1], dtype=torch.long, device=score.device
            )
        takeover, new_left = takeover_rule(score, left, self.threshold, self.hold)
        self._hold_left = torch.where(update, new_left, left)
        return takeover

    def _write(self, next_tensordict: TensorDictBase, update: torch.Tensor) -> TensorDictBase:
        score = self.score(next_tensordict.get(self.in_keys[0]))
        next_tensordict.set(SCORE_KEY, score)
        next_tensordict.set(TAKEOVER_KEY, self._decide(score, update))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        bs = tensordict_reset.batch_size
        mask = reset_mask(self, tensordict, bs)
        if self._hold_left.shape == bs:
            self._hold_left = torch.where(mask, torch.zeros_like(self._hold_left), self._hold_left)
        return self._write(tensordict_reset, mask)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        update = torch.ones(next_tensordict.batch_size, dtype=torch.bool)
        return self._write(next_tensordict, update)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0], None)
        action = tensordict.get(self.action_key, None)
        if obs is None or action is None:
            return tensordict
        takeover = tensordict.get(TAKEOVER_KEY, None)
        if takeover is None:  # a hand-made step without our observation: decide from S alone
            takeover = self.score(obs) < self.threshold
        mask = takeover.squeeze(-1)
        if mask.any():
            # In place, so the rollout's own action tensor records the key pressed (see above).
            action[mask] = greedy_keys(self.safe_policy, obs[mask], action.dtype)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline: score a batch and flag ``S < threshold`` (no hold: that needs time order)."""
        score = self.score(tensordict.get(self.in_keys[0]))
        tensordict.set(SCORE_KEY, score)
        tensordict.set(TAKEOVER_KEY, score < self.threshold)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        shape, device = (*spec.shape[:-3], 1), spec.device
        observation_spec[SCORE_KEY] = Bounded(-1.0, 1.0, shape=shape, device=device)
        observation_spec[TAKEOVER_KEY] = Categorical(
            2, shape=shape, dtype=torch.bool, device=device
        )
        return observation_spec


@dataclass
class SafetyArbiterConfig:
    """TorchRL config of :class:`SafetyArbiter` (``transform/steer_safety_arbiter``): S from
    ``safety`` (a ``safety.pt``), P from ``policy`` (a ``policy.pt``).

    ``threshold: null`` takes the one stage 4 chose and stored in ``safety.pt``. Built by
    :func:`~steer_torchrl.artifacts.safety_arbiter_from_artifacts`. A virtual subclass
    of TorchRL's ``TransformConfig`` once :func:`steer_torchrl.torchrl_configs.register` has
    run, so that importing this module leaves TorchRL's config package and Hydra's ConfigStore
    alone.

    Examples:
        >>> import tempfile
        >>> from hydra.utils import instantiate
        >>> from steer_torchrl.models import PaperCNN
        >>> from steer_torchrl.artifacts import save_network
        >>> d = tempfile.mkdtemp()
        >>> s = save_network(PaperCNN(head="safety"), d + "/s.pt", "safety", {}, {"threshold": 0.2})
        >>> p = save_network(PaperCNN(head="policy"), d + "/p.pt", "imitation")
        >>> instantiate(SafetyArbiterConfig(safety=str(s), policy=str(p), hold=3)).threshold
        0.2
    """

    safety: str = MISSING
    policy: str = MISSING
    threshold: float | None = None
    hold: int = 0
    in_key: str = "observation"
    action_key: str = "action"
    _target_: str = "steer_torchrl.artifacts.safety_arbiter_from_artifacts"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
