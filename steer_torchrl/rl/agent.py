"""The acting agent of stage 5: one :class:`SafeAgent` for training, rounds and the report."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import EGreedyModule

from steer_torchrl.models import (
    FEATURES_KEY,
    POLICY_EVALUATION_LAYERS,
    FusedCNNs,
    PaperCNN,
    action_spec,
    freeze_all_but,
)
from steer_torchrl.rl.anchor import anchor_offset
from steer_torchrl.transforms.learned_reward import run_frozen
from steer_torchrl.transforms.safety_arbiter import (
    SCORE_KEY,
    TAKEOVER_KEY,
    greedy_keys,
    takeover_rule,
)

__all__ = ["SafeAgent", "set_policy_evaluation", "shares_blocks"]


def shares_blocks(q: nn.Module, other: nn.Module | None, blocks: int) -> bool:
    """Whether ``other``'s first ``blocks`` conv blocks hold exactly ``q``'s weights."""
    if not isinstance(other, PaperCNN) or not isinstance(q, PaperCNN):
        return False
    mine, theirs = dict(q.features.named_parameters()), dict(other.features.named_parameters())
    names = [f"conv{i}.{w}" for i in range(1, blocks + 1) for w in ("weight", "bias")]
    return all(n in theirs and torch.equal(mine[n], theirs[n]) for n in names)


class SafeAgent(TensorDictModuleBase):
    """Who presses the keys, one TorchRL policy call per decision: stage 5's agent, wherever
    it acts (training, the next round's labelling, the report's video).

    * epsilon-greedy Q, or greedy P while ``p_drives`` (policy evaluation);
    * with ``safety_net`` (the safety arms), the safety module: where ``S(s) < threshold``
      (and for ``hold`` decisions after S recovers) P's greedy key replaces the agent's.

    Q runs in every case, so every decision records ``action_value`` (the action-value curve).
    The safety decision is :class:`~steer_torchrl.transforms.SafetyArbiter`'s
    (:func:`~steer_torchrl.transforms.safety_arbiter.takeover_rule`), taken here in the policy
    instead of in the env so that S and Q share one pass over the observation
    (:class:`~steer_torchrl.models.FusedCNNs`: conv1 once) and the key pressed is simply the
    policy's ``action``. It writes ``("safety", "score")`` and ``("safety", "takeover")`` as
    the arbiter does; the hold counters restart where ``is_init`` is set.

    With ``compile=True`` the networks' pass (S and Q fused, or Q alone) runs through
    ``torch.compile`` (Inductor fuses the pools, ReLUs and weight concatenations around
    oneDNN's convolutions): faster at batch 1 than eager, the same
    outputs to ~1e-7 (``tools/bench_decision.py``). It compiles at the first decision of each
    process that acts (seconds; Inductor's disk cache shortens later ones) and for the
    observation shape it first sees; other shapes run eagerly.

    With ``trunk_layers`` = k > 0 (stage 5's fast path, ``rl.frozen_layers``), Q's first k
    conv blocks are a frozen trunk, and each decision also writes ``features`` (Q's
    features after block k, ``[..., c, h, w]``), read off the same fused pass
    (:class:`~steer_torchrl.models.FusedCNNs`'s ``tap``), for the replay memory to store in
    place of the screens. Where P's first k blocks are that trunk (the IL arms: Q started as
    P and those blocks never learn), P's key costs only P's remaining layers on the features
    (its FC100 and head at k = 4), not a pass of its own.

    With ``anchor`` = ``(tau, beta)`` (``rl.anchor_tau``, ``rl.anchor_beta``; the IL arms),
    Q's greedy key is ``argmax_a Q(s, a) + anchor_offset(P(s))`` (:mod:`~steer_torchrl.rl.anchor`):
    P runs at every decision, on the trunk's features where it shares them, else fused with Q
    (no safety module) or on its own.
    """

    def __init__(
        self,
        q: PaperCNN,
        epsilon: float,
        p_net: nn.Module | None = None,
        safety_net: PaperCNN | None = None,
        threshold: float = 0.0,
        hold: int = 0,
        compile: bool = False,
        trunk_layers: int = 0,
        anchor: tuple[float, float] = (0.0, 0.0),
        pe_epsilon: float = 0.0,
        jump_period: int = 0,
        jump_start: bool = False,
    ):
        super().__init__()
        self.trunk_layers = int(trunk_layers)
        # Whether P runs for the anchor is fixed at construction; its weights are a buffer,
        # so that rl.anchor_anneal's changes reach collector workers with the weights.
        self._anchored = (float(anchor[0]), float(anchor[1])) != (0.0, 0.0)
        self.register_buffer("_anchor", torch.tensor(anchor, dtype=torch.float64))
        if self.anchoring and p_net is None:
            raise ValueError("an anchor on P (anchor=) needs P (p_net=)")
        self.compile_networks = bool(compile)  # (nn.Module.compile is a method)
        self.in_keys = ["observation", "is_init"]
        self.out_keys = ["action", "action_value"]
        if safety_net is not None:
            if p_net is None:
                raise ValueError("the safety module needs the safe policy P (p_net=)")
            self.out_keys += [SCORE_KEY, TAKEOVER_KEY]
        self.q, self.p_net, self.safety_net = q, p_net, safety_net
        if self.trunk_layers:
            self.out_keys.append(FEATURES_KEY)
        # P's first k blocks are the trunk (the IL arms): P's key from the trunk's features.
        self.p_shares_trunk = self.trunk_layers > 0 and shares_blocks(q, p_net, self.trunk_layers)
        # A buffer, not a bool attribute: collector workers receive buffers with the weights.
        self.register_buffer("_p_drives", torch.zeros((), dtype=torch.bool))
        # One pass over the observation for Q and the network it is paired with: S in the
        # safety arms, else P (FusedCNNs.first: conv1 once; oneDNN's convolution costs the
        # same up to 16 output channels, so pairs, not triples). The partner's remaining
        # layers run only when needed (FusedCNNs.tail); P in a safety arm runs on its own,
        # only on the states it takes over.
        partner = safety_net if safety_net is not None else p_net
        if self.p_shares_trunk and safety_net is None:
            partner = None  # P's keys come from the trunk's features: no pass of its own
        pair = [q] + ([partner] if partner is not None else [])
        fusable = all(isinstance(n, PaperCNN) for n in pair)
        if self.trunk_layers and not fusable:
            raise ValueError("trunk_layers needs PaperCNN networks (the fused pass taps Q's)")
        self.fused = FusedCNNs(pair, tap=self.trunk_layers) if fusable else None
        self.threshold, self.hold = float(threshold), int(hold)
        self.explore = EGreedyModule(action_spec(), eps_init=epsilon, eps_end=epsilon)
        # rl.pe_epsilon: P's keys explored while it drives for policy evaluation (None: greedy)
        self.explore_p = (
            EGreedyModule(action_spec(), eps_init=pe_epsilon, eps_end=pe_epsilon)
            if pe_epsilon > 0 else None
        )  # fmt: skip
        # Per-decision state of this process's envs, plain tensors: a buffer would go out with
        # the weights (push_policy_weights), and the learner's copy would reset the workers'.
        self._hold_left = torch.zeros((), dtype=torch.long)
        # rl.jump_start: P drives each episode's first `jump_horizon` decisions (Uchendu et
        # al. 2023's guide policy); a buffer, so that workers receive it with the weights.
        # jump_period > 0: each run of that many decisions counts as an episode's start (a
        # task whose episodes never end, as a good P's: no restart in a run)
        self.register_buffer("_jump", torch.zeros((), dtype=torch.long))
        self.jump_period = int(jump_period)
        # count episode ages only where a jump start will use them: off the decision's path
        # otherwise (a horizon set later turns the count on)
        self.jump_start = bool(jump_start)
        self._age = torch.zeros((), dtype=torch.long)  # each env's decisions in its episode
        self.counting = False
        self.decisions = self.takeovers = 0
        self.train()

    @classmethod
    def deployed(
        cls,
        q: PaperCNN,
        safety_net: PaperCNN | None = None,
        p_net: nn.Module | None = None,
        threshold: float = 0.0,
        hold: int = 0,
        trunk_layers: int = 0,
        anchor: tuple[float, float] = (0.0, 0.0),
    ) -> SafeAgent:
        """The trained agent as it is deployed: greedy Q (epsilon 0) and, with ``safety_net``,
        the safety module; in eval mode, counting its ``decisions`` and ``takeovers``.
        ``trunk_layers``, ``anchor``: as the constructor's (``trunk_layers``: the same keys,
        P's from the trunk's features).

        S and P act in Q's precision (``q.pt`` records ``rl.conv_dtype``), as they did beside
        it in training; their own artifacts say float32, and the fused pass needs one.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from steer_torchrl.models import PaperCNN
            >>> agent = SafeAgent.deployed(PaperCNN(head="q"), PaperCNN(head="safety"),
            ...                            PaperCNN(head="policy"), threshold=2.0)
            >>> td = agent(TensorDict({"observation": torch.rand(6, 144, 192)}, []))
            >>> td["action"].shape, agent.takeovers  # S < 2 always: P drove
            (torch.Size([3]), 1)
        """
        for net in (safety_net, p_net):
            if isinstance(net, PaperCNN):
                net.set_conv_dtype(q.cfg.conv_dtype)
        agent = cls(q, 0.0, p_net, safety_net, threshold, hold, trunk_layers=trunk_layers,
                    anchor=anchor)  # fmt: skip
        agent.eval()
        agent.counting = True
        return agent

    @property
    def anchoring(self) -> bool:
        """Q's greedy step is anchored on P (the constructor's ``anchor`` is not (0, 0))."""
        return self._anchored

    @property
    def anchor(self) -> tuple[float, float]:
        """``(tau, beta)`` of the anchor now (``rl.anchor_anneal`` sets it between batches)."""
        tau, beta = self._anchor.tolist()
        return (tau, beta)

    @anchor.setter
    def anchor(self, value: tuple[float, float]) -> None:
        if not self._anchored and tuple(value) != (0.0, 0.0):
            raise ValueError("this agent was built without an anchor (anchor=(0, 0))")
        self._anchor.copy_(torch.tensor(value, dtype=torch.float64))

    @property
    def p_drives(self) -> bool:
        """P drives (the policy-evaluation phase of the IL arms)."""
        return bool(self._p_drives)

    @p_drives.setter
    def p_drives(self, on: bool) -> None:
        self._p_drives.fill_(bool(on))

    @property
    def jump_horizon(self) -> int:
        """P drives the first this many decisions of each episode (``rl.jump_start``; 0: none)."""
        return int(self._jump)

    @jump_horizon.setter
    def jump_horizon(self, h: int) -> None:
        self._jump.fill_(int(h))
        self.jump_start |= int(h) > 0

    def _jump_rows(self, td, shape: torch.Size) -> torch.Tensor | None:
        """Where P drives as the jump start's guide (each episode's first ``jump_horizon``
        decisions, or each ``jump_period``'s), or None; counts each episode's decisions in
        ``_age``."""
        age = _per_env(self._age, td, shape, self._jump.device)
        guided = (age % self.jump_period if self.jump_period else age) < self._jump
        self._age = age + 1
        return guided if bool(guided.any()) and not self.p_drives else None

    def train(self, mode: bool = True) -> SafeAgent:
        super().train(mode)
        for judge in (self.p_net, self.safety_net):  # frozen judges: never dropout
            if judge is not None:
                judge.eval()
        return self

    def _p_keys(
        self,
        obs: torch.Tensor,
        logits: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """P's greedy one-hot keys on ``obs`` (from its ``logits`` where the pass gave them,
        or from the trunk's ``features`` where P shares the trunk)."""
        if logits is None and features is not None and self.p_shares_trunk:
            logits = self.p_net.from_features(features, self.trunk_layers)
        if logits is None:
            return greedy_keys(self.p_net, obs, torch.long)
        return nn.functional.one_hot(logits.argmax(-1), logits.shape[-1])

    def __getstate__(self) -> dict[str, Any]:
        # Compiled code does not pickle (collectors send the policy to their workers); each
        # process compiles its own at its first decision.
        state = self.__dict__.copy()
        state.pop("_compiled", None)
        return state

    def _networks(self, fused: bool, obs: torch.Tensor) -> Callable[[torch.Tensor], Any]:
        """The networks' pass: ``self.fused`` or ``self.q``, compiled once if asked (for the
        first observation shape seen; others run eagerly)."""
        net = self.fused if fused else self.q
        if not self.compile_networks or obs.shape != self.__dict__.setdefault("_shape", obs.shape):
            return net
        compiled = self.__dict__.setdefault("_compiled", {})  # not a submodule: no state
        if fused not in compiled:
            compiled[fused] = torch.compile(net, dynamic=False)
        return compiled[fused]

    @torch.no_grad()
    def forward(self, td):
        obs = td["observation"]
        partner = None  # the fused partner's output: S's score, or P's logits (IL arms)
        features = None  # the trunk's, flat [B, c, h, w] (trunk_layers > 0)
        fused = self.fused is not None and (
            self.safety_net is not None or self.p_drives or self.trunk_layers > 0 or self.anchoring
        )
        net = self._networks(fused, obs)
        if fused:
            outs = net(obs)  # Q and its partner in one pass (+ the trunk's features)
            if self.trunk_layers:
                *outs, features = outs
                td.set(FEATURES_KEY, features.reshape(*obs.shape[:-3], *features.shape[1:]))
            values = outs[0]
            partner = outs[1] if len(outs) > 1 else None
        else:
            values = net(obs)
        td.set("action_value", values)
        guided = (
            self._jump_rows(td, values.shape[:-1]) if self.training and self.jump_start else None
        )
        if self.p_drives:
            logits = partner if self.safety_net is None else None
            keys = self._p_keys(obs.reshape(-1, *obs.shape[-3:]), logits, features)
            td.set("action", keys.reshape(values.shape))
            if self.explore_p is not None:
                td = self.explore_p(td)
        else:
            greedy = values
            if self.anchoring:  # argmax of Q + P's offset (rl.anchor_tau / anchor_beta)
                if self.p_shares_trunk:
                    logits = self.p_net.from_features(features, self.trunk_layers)
                elif self.safety_net is None and partner is not None:
                    logits = partner  # P fused with Q
                else:
                    logits = run_frozen(self.p_net, obs.reshape(-1, *obs.shape[-3:]))
                offset = anchor_offset(logits, *self.anchor)
                greedy = values + offset.reshape(values.shape).to(values.device)
            td.set("action", nn.functional.one_hot(greedy.argmax(-1), values.shape[-1]))
            td = self.explore(td)
            if guided is not None:  # the jump start's guide: P's greedy keys there
                self._p_takes(td, guided, obs, features)
        if self.safety_net is None:
            if self.counting:
                self.decisions += values[..., 0].numel()
            return td
        score = partner if partner is not None else run_frozen(self.safety_net, obs)
        left = _per_env(self._hold_left, td, score.shape[:-1], score.device)
        takeover, self._hold_left = takeover_rule(score, left, self.threshold, self.hold)
        td.set(SCORE_KEY, score)
        td.set(TAKEOVER_KEY, takeover)
        if self.counting:
            self.decisions += takeover.numel()
            self.takeovers += int(takeover.sum())
        mask = takeover.squeeze(-1)
        if mask.any() and not self.p_drives:
            self._p_takes(td, mask, obs, features)
        return td

    def _p_takes(self, td, mask: torch.Tensor, obs: torch.Tensor, features) -> None:
        """P's greedy keys in place of ``td``'s action where ``mask`` (the envs' shape)."""
        action = td["action"].clone()
        flat = mask.reshape(-1)
        rows = features[flat] if features is not None else None
        keys = self._p_keys(obs.reshape(-1, *obs.shape[-3:])[flat], features=rows)
        action.view(-1, action.shape[-1])[flat] = keys.to(action.dtype)
        td.set("action", action)


def _per_env(counter: torch.Tensor, td, shape: torch.Size, device) -> torch.Tensor:
    """A per-env decision counter of the envs' ``shape``, 0 where an episode starts
    (``is_init``), and 0 everywhere when the envs' shape or device is new."""
    if counter.shape != shape or counter.device != device:
        counter = torch.zeros(shape, dtype=torch.long, device=device)
    is_init = td.get("is_init", None)
    if is_init is not None:
        counter = torch.where(is_init.reshape(shape), torch.zeros_like(counter), counter)
    return counter


def set_policy_evaluation(q: PaperCNN, driver: SafeAgent, on: bool, frozen_layers: int = 0) -> None:
    """Policy evaluation (IL arms first): P drives and only Q's FC100 + head learn.

    Frozen parameters get no gradient, so Adam leaves them be and backward stops at FC100.
    Off: epsilon-greedy Q drives and all of Q learns but its first ``frozen_layers`` conv
    blocks (``rl.frozen_layers``: the fast path's frozen trunk; 0, the paper: all of Q).
    """
    driver.p_drives = on
    q.requires_grad_(True)
    if on:
        freeze_all_but(q, POLICY_EVALUATION_LAYERS)
    elif frozen_layers:
        for i in range(1, frozen_layers + 1):
            q.features.get_submodule(f"conv{i}").requires_grad_(False)
