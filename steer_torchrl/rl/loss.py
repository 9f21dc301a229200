"""Stage 5's loss: TorchRL's double-DQN loss, the target network's values kept per transition.

The paper's target is ``r + gamma Q_theta~(s', argmax_a' Q_theta(s', a'))``. TorchRL's
``DQNLoss(double_dqn=True)`` runs three passes of the CNN per update: online on s (with grad),
online on s' (the argmax) and the target network on s'. Only the last is constant between two
copies of theta into theta~ (``HardUpdate``, every ``target_update_interval`` updates: 1000):
a transition sampled 6 times in its life in the memory (5000 frames, batch 32, one update per 4
frames) needs ``Q_theta~(s')`` computed about twice. :class:`CachedTargetDQNLoss` keeps it per
transition (the sample's ``("index", "stream")``) and runs the target network on the sampled
transitions it has not seen since theta~ last changed, as one smaller batch.

Whether theta~ changed is checked exactly, against a copy of its parameters (a cheap
comparison), whatever changed them: ``HardUpdate``, a ``load_state_dict`` on resume, a
``SoftUpdate`` (which defeats the cache, correctly). The loss, its gradients and the priority
it writes are the same as ``DQNLoss``'s (``tests/test_rl.py``); only where the target values
come from differs. ``forward`` mirrors ``DQNLoss.forward`` of torchrl 0.14 for the double-DQN
case, which 0.15's computes the same way (it only moved the action-value gather and the
priority weights into helpers, ``_select_action_value`` and ``_maybe_get_priority_weight``).
It takes two extensions, a fixed policy's value at s', :data:`PE_POLICY_KEY`, and P's anchor
on the online argmax, :data:`~steer_torchrl.rl.anchor.ANCHOR_KEY`, and falls back to
``DQNLoss.forward`` for a sample without ``index`` and while dropout is active in Q
(``rl.q_dropout > 0``: each target pass is then a new draw).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from torch import nn
from torch.optim import Adam
from torchrl.envs.utils import step_mdp
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.objectives.utils import distance_loss

from steer_torchrl.models import PaperCNN, make_qvalue_module
from steer_torchrl.rl.anchor import ANCHOR_KEY
from steer_torchrl.rl.replay import index_rows
from steer_torchrl.transforms.safety_arbiter import TAKEOVER_KEY

__all__ = [
    "PE_POLICY_KEY",
    "PE_TARGETS",
    "CachedTargetDQNLoss",
    "make_learner",
    "margin_loss",
    "pe_policy",
    "restart_penalty",
    "takeover_cost",
]

#: A sample's fixed policy at s' (``[B, 3]``, probabilities or one-hot): where it is set, the
#: target is ``r + gamma sum_a' pi(a'|s') Q~(s', a')`` (the policy's value) instead of double DQN's.
PE_POLICY_KEY = ("next", "pe_policy")
#: ``rl.pe_target``: how policy evaluation's target picks a' (see :func:`pe_policy`).
PE_TARGETS = ("max", "sarsa", "expected")


@contextlib.contextmanager
def params_on(params: TensorDictBase, module: nn.Module) -> Iterator[None]:
    """``with params.to_module(module, preserve_module_state=False):``, but an interrupt inside
    the block stays that interrupt.

    tensordict 0.15's ``TensorDictBase.__exit__`` undoes ``to_module`` on an ``Exception``; on
    any other ``BaseException`` (Ctrl-C's ``KeyboardInterrupt``, SIGTERM's ``Terminated``) it
    returns a TensorDict, whose truth test by the ``with`` statement raises ``RuntimeError`` in
    the interrupt's place: a stop during a loss became an internal error, without the
    checkpoint line. Here the swap is undone as on success, whatever ends the block.
    """
    swapped = params.to_module(module, preserve_module_state=False)
    swapped.__enter__()
    try:
        yield
    finally:
        swapped.__exit__(None, None, None)


class CachedTargetDQNLoss(DQNLoss):
    """``DQNLoss(double_dqn=True)`` with ``Q_theta~(s')`` cached per sampled transition.

    Takes ``DQNLoss``'s arguments (``double_dqn`` must be True). The sample must carry
    ``index`` (the transition's position, as :class:`~steer_torchrl.rl.replay.FrameReplay`
    writes it) and may carry ``stream`` (which of several replay streams it came from). Counts
    ``target_lookups`` / ``target_hits`` for the record.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.models import PaperCNN, make_qvalue_module
        >>> loss = CachedTargetDQNLoss(make_qvalue_module(PaperCNN(head="q", dropout=0.0)),
        ...                            loss_function="l2", delay_value=True, double_dqn=True)
        >>> obs = torch.rand(4, 6, 144, 192)
        >>> sample = TensorDict({"observation": obs, "action": torch.eye(3)[[0, 1, 2, 0]].long(),
        ...     "index": torch.tensor([7, 8, 7, 9]),
        ...     "next": {"observation": obs.flip(0), "reward": torch.zeros(4, 1),
        ...              "done": torch.zeros(4, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, batch_size=[4])
        >>> _ = loss(sample)
        >>> loss.target_hits, loss.target_lookups  # 7 twice: computed once; 8 and 9 new
        (1, 4)
        >>> _ = loss(sample)  # theta~ unchanged: all four from the cache
        >>> loss.target_hits, loss.target_lookups
        (5, 8)
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if not self.double_dqn:
            raise ValueError("CachedTargetDQNLoss caches the double-DQN target: double_dqn=True")
        self._cache: dict[tuple[int, int], torch.Tensor] = {}
        self._cached_for: list[torch.Tensor] | None = None  # theta~ the cache was filled with
        self.target_lookups = 0
        self.target_hits = 0

    def _target_params(self) -> list[torch.Tensor]:
        params = self.target_value_network_params
        return [t.data for t in params.values(include_nested=True, leaves_only=True)]

    def _check_target(self) -> None:
        """Empty the cache if theta~ is not what it was filled with."""
        now = self._target_params()
        if self._cached_for is None or not all(
            torch.equal(a, b) for a, b in zip(now, self._cached_for, strict=True)
        ):
            self._cache.clear()
            self._cached_for = [t.clone() for t in now]

    def _target_values(self, next_td: TensorDictBase, ids: list[tuple[int, int]]) -> torch.Tensor:
        """``Q_theta~(s')`` of each row of ``next_td``, from the cache or computed at once."""
        self.target_lookups += len(ids)
        first: dict[tuple[int, int], int] = {}
        for row, key in enumerate(ids):
            if key not in self._cache:
                first.setdefault(key, row)
        self.target_hits += len(ids) - len(first)
        if first:
            rows = torch.tensor(list(first.values()))
            sub = next_td.apply(lambda x: index_rows(x, rows), batch_size=[len(rows)])
            with params_on(self.target_value_network_params, self.value_network):
                self.value_network(sub)
            for key, value in zip(first, sub.get(self.tensor_keys.action_value).unbind(0)):
                self._cache[key] = value
        return torch.stack([self._cache[key] for key in ids])

    def _stochastic(self) -> bool:
        """Active dropout makes every target pass a new draw: nothing to cache then."""
        return any(
            isinstance(m, torch.nn.Dropout) and m.p > 0 and m.training
            for m in self.value_network.modules()
        )

    @staticmethod
    def _ids(tensordict: TensorDictBase) -> list[tuple[int, int]] | None:
        index = tensordict.get("index", None)
        if index is None:
            return None
        stream = tensordict.get("stream", None)
        streams = [0] * index.numel() if stream is None else stream.reshape(-1).tolist()
        return list(zip(index.reshape(-1).tolist(), streams, strict=True))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The double-DQN loss of a replay sample (``DQNLoss.forward``, target values cached)."""
        ids = self._ids(tensordict)
        if ids is None or tensordict.batch_dims != 1 or self._stochastic():
            for key in (PE_POLICY_KEY, ANCHOR_KEY):
                if key in tensordict.keys(True):
                    raise ValueError(f"{key} needs a replay sample with 'index' and no dropout")
            try:  # TorchRL's own forward, whose to_module blocks have the bug params_on avoids
                return super().forward(tensordict)
            except RuntimeError as err:
                interrupt = err.__context__
                if isinstance(interrupt, BaseException) and not isinstance(interrupt, Exception):
                    raise interrupt from None  # the swap was undone before the truth test
                raise
        self._check_target()
        td_copy = tensordict.clone(False)
        with params_on(self.value_network_params, self.value_network):
            self.value_network(td_copy)
        action = tensordict.get(self.tensor_keys.action)
        pred_val = td_copy.get(self.tensor_keys.action_value)
        step_td = step_mdp(td_copy, keep_other=False)
        next_pred_val = self._target_values(step_td, ids)  # before the online pass writes to it
        fixed = tensordict.get(PE_POLICY_KEY, None)
        if fixed is not None:  # a fixed policy's value (rl.pe_target): E_{a' ~ pi}[Q~(s', a')]
            next_action = fixed.to(next_pred_val.dtype)
        else:
            with params_on(
                self.value_network_params.data, self.value_network
            ):  # the online network picks a' (double DQN)
                self.value_network(step_td)
                next_action = step_td.get(self.tensor_keys.action)
            offset = tensordict.get(ANCHOR_KEY, None)
            if offset is not None:  # P's anchor (rl.anchor): a' = argmax Q(s', .) + offset
                online = step_td.get(self.tensor_keys.action_value) + offset.to(next_pred_val)
                best = online.argmax(-1)
                if self.action_space != "categorical":
                    best = nn.functional.one_hot(best, online.shape[-1])
                next_action = best.to(step_td.get(self.tensor_keys.action).dtype)
        if self.action_space == "categorical":
            if action.ndim != pred_val.ndim:
                action = action.unsqueeze(-1)
            pred_val_index = torch.gather(pred_val, -1, index=action).squeeze(-1)
            if next_action.ndim != next_pred_val.ndim:
                next_action = next_action.unsqueeze(-1)
            next_value = torch.gather(next_pred_val, -1, index=next_action)
        else:
            pred_val_index = (pred_val * action.to(torch.float)).sum(-1)
            next_value = (next_pred_val * next_action).sum(-1, keepdim=True)
        target_value = self.value_estimator.value_estimate(
            td_copy, target_params=self.target_value_network_params, next_value=next_value
        ).squeeze(-1)
        with torch.no_grad():
            priority = (pred_val_index - target_value).pow(2).unsqueeze(-1)
        if tensordict.device is not None:
            priority = priority.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)
        loss = distance_loss(pred_val_index, target_value, self.loss_function)
        weights = None
        if (
            self.use_prioritized_weights in (True, "auto")
            and self.tensor_keys.priority_weight in tensordict.keys()
        ):
            weights = tensordict.get(self.tensor_keys.priority_weight)
        td_out = TensorDict(loss=self._reduce_loss(loss, tensordict=tensordict, weights=weights))
        self._clear_weakrefs(
            tensordict, td_out, "value_network_params", "target_value_network_params"
        )
        return td_out


def make_learner(cfg, q: PaperCNN) -> tuple[nn.Module, DQNLoss, HardUpdate, Adam]:
    """Q's actor, the paper's loss, the target updater and Adam, wired as the stage uses them.

    Build it before freezing anything: ``HardUpdate`` only tracks the parameters that require
    grad when it is made, and the conv layers must follow theta after policy evaluation too.
    """
    # rl.frozen_layers = k > 0: Q learns on the trunk's stored features, s and s' alike
    q_actor = make_qvalue_module(q, from_blocks=getattr(cfg, "frozen_layers", 0))
    # L(theta) = E[(r + gamma Q_theta~(s', argmax_a' Q_theta(s', a')) - Q_theta(s, a))^2];
    # TorchRL's DQNLoss, Q_theta~(s') kept per transition while theta~ stays (dqn_loss.py).
    loss_fn = CachedTargetDQNLoss(q_actor, loss_function="l2", delay_value=True, double_dqn=True)
    loss_fn.make_value_estimator(gamma=cfg.gamma)
    # theta~ <- theta every target_update_interval updates. TorchRL 0.14's HardUpdate copies on
    # the (interval + 1)-th step, so it is asked for one less; 0.15 fixed that off-by-one and
    # copies on the interval-th (torchrl/objectives/utils.py, HardUpdate._copy_due).
    target = HardUpdate(loss_fn, value_network_update_interval=hard_update_interval(
        cfg.target_update_interval))  # fmt: skip
    return q_actor, loss_fn, target, Adam(loss_fn.parameters(), lr=cfg.lr)


def pe_policy(sample, target: str, p_logits) -> torch.Tensor | None:
    """The policy at s' that policy evaluation's target averages over (``rl.pe_target``).

    * ``max``: none (``None``): double DQN's ``argmax_a' Q(s', a')``, the paper's written loss;
    * ``sarsa``: one-hot ``a'``, the key P pressed at s' as the memory logged it
      (``("next", "logged_action")``), or P's greedy key on s' where none was logged (an
      episode's last screen): ``r + gamma Q~(s', a')``;
    * ``expected``: P's softmax at s': ``r + gamma sum_a' P(a'|s') Q~(s', a')``.

    ``p_logits``: P's logits on a sample's s' (``p_logits(sample)``, ``[B, 3]``), asked for
    only where the target needs them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = TensorDict({"next": {"logged_action": torch.tensor([[0, 1, 0], [0, 0, 0]]),
        ...                          "logged": torch.tensor([[True], [False]])}}, [2])
        >>> logits = lambda sample: torch.tensor([[0.0, 0.0, 9.0], [9.0, 0.0, 0.0]])
        >>> pe_policy(s, "sarsa", logits).tolist()  # logged key, else P's greedy key
        [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
        >>> pe_policy(s, "max", logits) is None
        True
    """
    if target == "max":
        return None
    if target not in PE_TARGETS:
        raise ValueError(f"rl.pe_target must be one of {PE_TARGETS}, got {target!r}")
    with torch.no_grad():
        logits = p_logits(sample).float()
    if target == "expected":
        return torch.softmax(logits, -1)
    greedy = nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).float()
    logged = sample.get(("next", "logged_action")).to(greedy.device).float()
    return torch.where(sample.get(("next", "logged")).to(greedy.device), logged, greedy)


def hard_update_interval(updates: int) -> int:
    """What to ask TorchRL's ``HardUpdate`` for, so that theta~ <- theta every ``updates`` steps.

    TorchRL before 0.15 copied on the ``(interval + 1)``-th step; 0.15 copies on the
    ``interval``-th. Read from the class, not the version string: ``_copy_due`` is the 0.15
    rule's.

    Examples:
        >>> hard_update_interval(150) in (149, 150)
        True
    """
    return updates if hasattr(HardUpdate, "_copy_due") else updates - 1


def restart_penalty(sample, gamma: float):
    """``rl.restart=penalty``: at a restart (``("next", "terminated")``: the env terminates
    episodes at restarts in this mode, and nowhere else) the reward becomes
    ``r + gamma * (-1 / (1 - gamma))``, so the TD target there is the return of standing in the
    worst state (R = -1) for ever after. Changes ``sample`` in place and returns it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = TensorDict({"next": {"reward": torch.tensor([[-0.5], [0.2]]),
        ...                          "terminated": torch.tensor([[True], [False]])}}, [2])
        >>> restart_penalty(s, 0.9)["next", "reward"].squeeze(-1)
        tensor([-9.5000,  0.2000])
    """
    reward = sample.get(("next", "reward"))
    ended = sample.get(("next", "terminated")).to(reward.dtype)
    sample.set(("next", "reward"), reward - ended * (gamma / (1.0 - gamma)))
    return sample


def takeover_cost(frames, cost: float, next_unsafe=None):
    """``rl.takeover_cost``: the key that hands the car to the safety module costs ``cost``.
    Where Q drove ``s_t`` (no takeover there) and the safety module takes over in ``s_{t+1}``,
    the transition's reward becomes ``R(s_t) - cost``, as Saunders et al. (2018, "Trial without
    Error") penalise the action a human blocker stops. Only those transitions pay: the ones
    P drives in are never charged (P's keys in a takeover are the remedy, not the cause).

    ``frames``: one worker's time-ordered steps ``[T]``, with ``("safety", "takeover")`` (the
    driver's decision in each state). Whether the safety module takes over in ``s_{t+1}`` is the
    next step's decision; where the next state is not a step of ``frames`` (the last step, an
    episode's last) ``next_unsafe(observations) -> bool [k]`` judges it (S below its threshold).
    Returns a new tensordict for the replay memory; ``frames`` keeps R, so the metrics read R
    alone. Frames without the key (arms without S) are returned as they are.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> f = TensorDict({"safety": {"takeover": torch.tensor([[False], [False], [True], [True]])},
        ...                 "next": {"reward": torch.full((4, 1), 0.5),
        ...                          "done": torch.zeros(4, 1, dtype=torch.bool),
        ...                          "observation": torch.zeros(4, 6)}}, [4])
        >>> takeover_cost(f, 1.0, lambda obs: torch.ones(len(obs), dtype=torch.bool))[
        ...     "next", "reward"].squeeze(-1)  # Q's key at t = 1 handed the car over
        tensor([ 0.5000, -0.5000,  0.5000,  0.5000])
    """
    taken = frames.get(TAKEOVER_KEY, None)
    if not cost or taken is None:
        return frames
    taken = taken.reshape(-1)
    after = torch.zeros_like(taken)  # the safety module takes over in s_{t+1}
    after[:-1] = taken[1:]
    own = frames.get(("next", "done")).reshape(-1).clone()  # s_{t+1} is no step of frames
    own[-1] = True
    own &= ~taken  # only where Q drove does s_{t+1} matter
    if own.any():
        if next_unsafe is None:
            raise ValueError("takeover_cost needs next_unsafe to judge the states after frames")
        after[own] = next_unsafe(frames.get(("next", "observation"))[own]).reshape(-1).to(after)
    handed = after & ~taken
    reward = frames.get(("next", "reward"))
    shaped = frames.exclude(("next", "reward"))
    shaped.set(("next", "reward"), reward - cost * handed.reshape(reward.shape).to(reward.dtype))
    return shaped


def margin_loss(
    values: torch.Tensor, action: torch.Tensor, margin: float, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """DQfD's supervised large-margin loss (Hester et al. 2018, eq. 2), batch mean.

    ``max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` with ``l = margin`` for ``a != a_E``, 0 for the
    demonstrator's key ``a_E`` (here P's, one-hot ``action``): zero once Q ranks ``a_E`` first
    by at least ``margin``. ``mask`` (bool ``[B]``): only those rows are the demonstrator's
    (the others count 0 in the mean, as DQfD's loss on its agent's own transitions).

    Examples:
        >>> import torch
        >>> q = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
        >>> keys = torch.tensor([[1, 0, 0], [1, 0, 0]])
        >>> margin_loss(q, keys, 0.8)  # first: ranked first by 1 >= 0.8; second: 0.5 + 0.8
        tensor(0.6500)
    """
    index = action.argmax(-1, keepdim=True)
    penalty = torch.full_like(values, margin).scatter(-1, index, 0.0)
    gap = (values + penalty).max(-1).values - values.gather(-1, index).squeeze(-1)
    return gap.mean() if mask is None else (gap * mask.reshape(gap.shape)).mean()
