"""TensorDict wrappers of :class:`PaperCNN`: policy P, reward R, safety S and Q.

Every wrapper reads ``observation`` and nothing else: the agent sees only the screen, never a
``("truth", ...)`` key (DESIGN.md, "the one rule").

The wrappers share the network, not copy it: ``.eval()`` it when acting or labelling, since
TorchRL collectors do not, and dropout would otherwise perturb every decision.

Keys written:

==================  =====================================================  ============
maker               out keys                                               shapes
==================  =====================================================  ============
policy              ``logits``, ``action`` (one-hot over none/left/right)  [..., 3]
reward              ``reward`` (or ``out_key``)                            [..., 1]
safety              ``("safety", "score")``                                [..., 1]
q-value             ``action_value``, ``action``, ``chosen_action_value``  [..., 3/3/1]
==================  =====================================================  ============
"""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import OneHotCategorical, ProbabilisticActor, QValueActor

from steer_torchrl.models.cnn import Head, PaperCNN

__all__ = [
    "ACTION_NAMES",
    "FEATURES_KEY",
    "OBSERVATION_KEY",
    "FromFeatures",
    "action_spec",
    "make_policy_module",
    "make_qvalue_module",
    "make_reward_module",
    "make_safety_module",
]

#: The three keys of the game, in the order of the one-hot action and of the heads' units.
ACTION_NAMES: tuple[str, str, str] = ("none", "left", "right")
#: The only key any network reads.
OBSERVATION_KEY = "observation"
#: Stage 5's fast path (``rl.frozen_layers``): a frozen trunk's output on ``observation``,
#: computed from it alone, read by Q's trainable part and P's head, stored in the replay.
FEATURES_KEY = "features"


def action_spec(
    device: torch.device | str | None = None, dtype: torch.dtype = torch.long
) -> OneHot:
    """One-hot spec over the three keys none/left/right.

    ``torch.long`` matches what TorchRL's Gym wrappers give discrete actions; pass the env's
    ``action_spec`` to the makers instead if it differs.

    Examples:
        >>> action_spec().shape
        torch.Size([3])
    """
    return OneHot(len(ACTION_NAMES), device=device, dtype=dtype)


def _check_head(cnn: PaperCNN, allowed: tuple[Head, ...], units: int) -> None:
    if cnn.head_type not in allowed or cnn.cfg.num_outputs != units:
        raise ValueError(
            f"expected a PaperCNN with head in {[h.value for h in allowed]} and {units} outputs, "
            f"got head={cnn.head_type.value!r} with {cnn.cfg.num_outputs}; "
            f"build it with PaperCNN(head={allowed[0].value!r})"
        )


def make_policy_module(
    cnn: PaperCNN,
    *,
    spec: OneHot | None = None,
    return_log_prob: bool = False,
    default_interaction_type: InteractionType = InteractionType.DETERMINISTIC,
) -> ProbabilisticActor:
    """The policy P as a TorchRL :class:`~torchrl.modules.ProbabilisticActor`.

    Writes ``logits`` and a one-hot ``action`` drawn from ``OneHotCategorical(logits)``. Under
    the default (deterministic) interaction type the action is the argmax of P, the greedy
    driver; under ``set_exploration_type(ExplorationType.RANDOM)`` (TorchRL collectors' default)
    it is sampled from P. The NLL of imitation is ``-actor.get_dist(td).log_prob(td["action"])``.

    Args:
        cnn: a ``PaperCNN`` with the ``policy`` head.
        spec: action spec; defaults to :func:`action_spec`.
        return_log_prob: also write the sample's log-probability.
        default_interaction_type: used when no global interaction type is set.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_policy_module(PaperCNN(head="policy").eval())
        >>> td = actor(TensorDict({"observation": torch.rand(4, 6, 144, 192)}, [4]))
        >>> td["logits"].shape, td["action"].shape, int(td["action"].sum())
        (torch.Size([4, 3]), torch.Size([4, 3]), 4)
    """
    _check_head(cnn, (Head.POLICY,), len(ACTION_NAMES))
    net = TensorDictModule(cnn, in_keys=[OBSERVATION_KEY], out_keys=["logits"])
    return ProbabilisticActor(
        net,
        in_keys=["logits"],
        out_keys=["action"],
        spec=spec if spec is not None else action_spec(),
        distribution_class=OneHotCategorical,
        return_log_prob=return_log_prob,
        default_interaction_type=default_interaction_type,
    )


def make_reward_module(cnn: PaperCNN, out_key: NestedKey = "reward") -> TensorDictModule:
    """The learned reward R(s) in [-1, 1], written to ``out_key`` with shape ``[..., 1]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> r = make_reward_module(PaperCNN(head="reward"))
        >>> r(TensorDict({"observation": torch.rand(6, 144, 192)}, []))["reward"].shape
        torch.Size([1])
    """
    _check_head(cnn, (Head.REWARD, Head.SAFETY), 1)
    return TensorDictModule(cnn, in_keys=[OBSERVATION_KEY], out_keys=[out_key])


def make_safety_module(cnn: PaperCNN, out_key: NestedKey = ("safety", "score")) -> TensorDictModule:
    """The safety score S(s) in [-1, 1] (1 = safest), written to ``("safety", "score")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = make_safety_module(PaperCNN(head="safety"))
        >>> s(TensorDict({"observation": torch.rand(2, 6, 144, 192)}, [2]))["safety", "score"].shape
        torch.Size([2, 1])
    """
    _check_head(cnn, (Head.SAFETY, Head.REWARD), 1)
    return TensorDictModule(cnn, in_keys=[OBSERVATION_KEY], out_keys=[out_key])


class FromFeatures(nn.Module):
    """What of a :class:`PaperCNN` follows its first ``blocks`` conv blocks, as a module:
    ``net.from_features(z, blocks)`` (the trainable part of Q on a frozen trunk's features).

    Holds ``net`` by reference; its parameters (the trunk's too, unused here) are ``net``'s.

    Examples:
        >>> import torch
        >>> q = PaperCNN(head="q").eval()
        >>> x = torch.rand(2, 6, 144, 192)
        >>> torch.allclose(FromFeatures(q, 4)(q.features_at(x, 4)), q(x), atol=1e-6)
        True
    """

    def __init__(self, net: PaperCNN, blocks: int) -> None:
        super().__init__()
        self.net, self.blocks = net, int(blocks)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net.from_features(z, self.blocks)


def make_qvalue_module(
    cnn: PaperCNN, *, spec: OneHot | None = None, from_blocks: int = 0
) -> QValueActor:
    """The Q-network as TorchRL's :class:`~torchrl.modules.QValueActor` (greedy action).

    Writes ``action_value`` ``[..., 3]``, ``action`` (one-hot argmax) and
    ``chosen_action_value`` ``[..., 1]``. Wrap it in ``EGreedyModule`` for the paper's
    epsilon-greedy 0.05.

    Args:
        cnn: a ``PaperCNN`` with the ``q`` head.
        spec: action spec; defaults to :func:`action_spec`.
        from_blocks: if > 0, read ``features`` (the output of ``cnn``'s first
            ``from_blocks`` conv blocks, :meth:`PaperCNN.features_at`) instead of
            ``observation``, and run only the rest (:class:`FromFeatures`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = make_qvalue_module(PaperCNN(head="q"))
        >>> td = q(TensorDict({"observation": torch.rand(3, 2, 6, 144, 192)}, [3, 2]))
        >>> td["action_value"].shape, td["chosen_action_value"].shape
        (torch.Size([3, 2, 3]), torch.Size([3, 2, 1]))
    """
    _check_head(cnn, (Head.Q,), len(ACTION_NAMES))
    if from_blocks:
        net = TensorDictModule(
            FromFeatures(cnn, from_blocks), in_keys=[FEATURES_KEY], out_keys=["action_value"]
        )
        return QValueActor(net, spec=spec if spec is not None else action_spec())
    net = TensorDictModule(cnn, in_keys=[OBSERVATION_KEY], out_keys=["action_value"])
    return QValueActor(net, spec=spec if spec is not None else action_spec())
