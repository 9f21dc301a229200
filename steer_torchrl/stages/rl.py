"""Stage 5, RL with double DQN (paper section 5): Q learns from the learned reward R(s) alone.

Read top to bottom, CleanRL-style: the config with the paper's values, who drives, the env,
then one loop. TorchRL does the heavy lifting: ``Collector`` steps the env, ``EGreedyModule``
explores, ``DQNLoss(double_dqn=True)`` is the paper's loss (as ``CachedTargetDQNLoss``, which
keeps the target network's values between target updates), ``HardUpdate`` the target.

Arms (the paper's curves): ``random`` (Q random), ``il`` (IL initialisation), ``il_safety``
(IL initialisation + safety module), ``random_safety`` (Q random + safety module).

Choices the paper leaves open (marked "not in the paper" below): batch size, learning rate,
update-to-data ratio, when learning starts, the policy-evaluation length and what an
"iteration" of the target is. Q has no dropout: the supervised stages used it to regularise,
but in TD learning it would make Q(s') and the targets noisy. Resume: ``checkpoint.pt`` holds
Q, target, Adam, the replay memory, counters, the epoch's running sums and RNG states; a
rerun continues from it. The game's own state cannot be saved, so a resumed run restarts the
episode (with a new seed), as the paper's game would be restarted.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.optim import Adam
from torchrl.envs import ExcludeTransform, InitTracker, TransformedEnv
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from steer_torchrl.checkpoint import ArtifactError, load_artifact, save_atomic
from steer_torchrl.collectors import (
    BACKENDS,
    CollectorConfig,
    make_collector,
    push_policy_weights,
    worker_batches,
)
from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.loggers import LoggerConfig, close_logger, log_row, make_logger
from steer_torchrl.models import (
    POLICY_EVALUATION_LAYERS,
    FusedCNNs,
    PaperCNN,
    action_spec,
    freeze_all_but,
    init_q_from_policy,
    make_qvalue_module,
)
from steer_torchrl.models.cnn import CONV_DTYPES
from steer_torchrl.models.precision import resolve_conv_dtype
from steer_torchrl.stages.artifacts import load_network, save_network
from steer_torchrl.stages.dqn_loss import CachedTargetDQNLoss
from steer_torchrl.stages.replay import StreamReplay
from steer_torchrl.stages.training import _write_csv, seed_everything
from steer_torchrl.threads import torch_threads
from steer_torchrl.transforms import LearnedReward, RestartDetector, SafetyArbiter
from steer_torchrl.transforms.learned_reward import run_frozen
from steer_torchrl.transforms.restart_detector import RESTART_STUCK, RESTART_WRONG_WAY
from steer_torchrl.transforms.safety_arbiter import (
    SCORE_KEY,
    TAKEOVER_KEY,
    greedy_keys,
    takeover_rule,
)

__all__ = [
    "ARMS",
    "Driver",
    "RLConfig",
    "batch_sums",
    "margin_loss",
    "epoch_row",
    "main",
    "make_learner",
    "make_rl_env",
    "rl",
    "restart_penalty",
    "RESTART_MODES",
    "set_policy_evaluation",
]

ARMS = ("random", "il", "il_safety", "random_safety")

#: How a restart (stuck, wrong way) enters the TD target (:func:`restart_penalty`).
RESTART_MODES = ("truncate", "terminal", "penalty")


@dataclasses.dataclass
class RLConfig:
    """Stage 5's settings; defaults are the paper's unless marked otherwise.

    Attributes:
        arm: ``random``, ``il``, ``il_safety`` or ``random_safety``.
        frames: total frames (paper: 3.5 M). epoch_frames: frames per metrics row (15 000).
        gamma: discount (0.9). epsilon: constant epsilon-greedy (0.05).
        memory_frames: replay memory, the most recent frames, sampled uniformly (5000).
        target_update_interval: updates per "iteration": the target holds the parameters of
            the previous iteration, theta~ <- theta every this many updates (not in the paper;
            Mnih et al. 2015's C, scaled to the small memory).
        batch_size, lr: minibatch and Adam's step (not in the paper: Mnih's 32, Adam 1e-4).
        utd: gradient updates per collected frame (not in the paper: Mnih's one per 4).
        learning_starts: frames collected before the first update (not in the paper).
        policy_eval_frames: IL arms only: frames in which P drives and only Q's last two FC
            layers learn, before all of Q does (length not in the paper).
        pe_margin: IL arms, policy evaluation only: DQfD's large-margin loss (Hester et al.
            2018), ``max_a [Q(s,a) + m [a != a_P]] - Q(s, a_P)`` on P's transitions, added so
            that Q ranks P's key first by ``m`` when it takes over (not in the paper: 0.8 is
            DQfD's; 0 = the paper's loss alone). Without it the TD updates lower the values
            of P's keys (the learned reward is mostly negative) and leave the keys P never
            pressed at their initial ~0: Q ranks P's key first on ~2% of P's states and has
            2.6x the accidents in the epoch after the hand-off (3 seeds; BENCHMARKS.md "The
            hand-off from P to Q").
        frames_per_batch: collector batch; every other frame count must be a multiple.
        checkpoint_frames: frames between checkpoints (and at every epoch's end).
        safety_threshold: overrides ``safety.pt``'s threshold. safety_hold: decisions P keeps
            driving after S recovers (0: the paper's equation).
        q_dropout: Q's dropout (see the module docstring). init_bound: IL head U[-b, b] (1e-3).
        restart: how a restart (RestartDetector: stuck, wrong way) enters the TD target (the
            paper does not say): ``truncate`` (default) ends the episode without terminating
            it, the target bootstraps from s'; ``terminal`` terminates it, the target is r
            alone; ``penalty`` terminates it with the target r + gamma * (-1 / (1 - gamma)), as
            if the car then stood in the worst state (R = -1) for ever. Under a learned reward
            that is mostly negative, ``terminal`` pays the agent to end episodes (ending one
            is worth ~+4 at gamma 0.9 against driving on at R ~ -0.4).
        env: the game and transforms (paper: Black Cat County, our ``county``).
        collector: who steps the env (:mod:`steer_torchrl.collectors`: in-process, worker
            processes or Ray actors); the learner here is the only writer of checkpoints.
        seed: seeds Q's init, exploration, sampling and the game. threads: torch threads
            (1: the loop is many small ops, which extra threads slow down; 0 = torch's default).
        channels_last: Q's convolutions in NHWC (same values to ~1e-6; oneDNN's kernels for
            so few channels prefer it: ~1.5x faster updates, ``tools/bench_train.py``). Off
            for the networks sent to Ray actors, whose weight transfer needs contiguous
            tensors.
        compile: ``torch.compile`` the decision's network pass (:class:`Driver`): S + Q at
            batch 1 in ~1.8 ms instead of 2.1-2.6, the same keys; ~25 s of compiling in each
            process that acts (off by default: the quickstart's arms are shorter than that).
        conv_dtype: ``"auto"`` (default), ``"float32"`` or ``"bfloat16"`` (mixed precision,
            like AMP): the convolutions of Q, R, S and P run in bfloat16
            (``CNNConfig.conv_dtype``; weights, FC layers, Q's values and the loss stay
            float32; the replay samples bf16). It pays only on a CPU with bf16 units (AMX or
            AVX512-BF16) and is several times slower elsewhere, so ``auto`` picks it only where
            the CPU has them and a probe measures it faster
            (:func:`~steer_torchrl.models.precision.resolve_conv_dtype`); the field holds the
            resolved choice. Values move by ~1e-3, so keys pressed at near-ties may differ
            from float32's.
    """

    arm: str = "il_safety"
    frames: int = 3_500_000
    epoch_frames: int = 15_000
    gamma: float = 0.9
    epsilon: float = 0.05
    memory_frames: int = 5000
    target_update_interval: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    utd: float = 0.25
    learning_starts: int = 500
    policy_eval_frames: int = 5000
    pe_margin: float = 0.8
    frames_per_batch: int = 50
    checkpoint_frames: int = 5000
    safety_threshold: float | None = None
    safety_hold: int = 0
    q_dropout: float = 0.0
    init_bound: float = 1e-3
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    seed: int = 0
    threads: int = 1
    channels_last: bool = True
    compile: bool = False
    conv_dtype: str = "auto"
    restart: str = "truncate"

    def __post_init__(self) -> None:
        if self.arm not in ARMS:
            raise ValueError(f"arm must be one of {ARMS}, got {self.arm!r}")
        if self.restart not in RESTART_MODES:
            raise ValueError(f"rl.restart must be one of {RESTART_MODES}, got {self.restart!r}")
        # "auto": bf16 only where this CPU has bf16 units and a probe measures it faster
        # (cached per machine); the resolved choice is what the stage runs and records.
        if self.conv_dtype not in ("auto", *CONV_DTYPES):
            raise ValueError(
                f"conv_dtype must be one of {['auto', *sorted(CONV_DTYPES)]}, got {self.conv_dtype!r}"
            )
        self.conv_dtype = resolve_conv_dtype(self.conv_dtype)
        for name in ("frames", "epoch_frames", "checkpoint_frames", "policy_eval_frames"):
            if getattr(self, name) % self.frames_per_batch:
                raise ValueError(
                    f"{name}={getattr(self, name)} is not a multiple of frames_per_batch="
                    f"{self.frames_per_batch}; pick values the collector's batches divide"
                )

    @property
    def il_init(self) -> bool:
        return self.arm.startswith("il")

    @property
    def uses_safety(self) -> bool:
        return self.arm.endswith("safety")


class Driver(TensorDictModuleBase):
    """Who presses the keys, one TorchRL policy call per decision.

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
    oneDNN's convolutions): S + Q at batch 1 in 1.76 ms against 2.1-2.6 eager, the same
    outputs to ~1e-7 (``tools/bench_decision.py``). It compiles at the first decision of each
    process that acts (~25 s; Inductor's disk cache shortens later ones) and for the
    observation shape it first sees; other shapes run eagerly.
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
    ):
        super().__init__()
        self.compile_networks = bool(compile)  # (nn.Module.compile is a method)
        self.in_keys = ["observation", "is_init"]
        self.out_keys = ["action", "action_value"]
        if safety_net is not None:
            if p_net is None:
                raise ValueError("the safety module needs the safe policy P (p_net=)")
            self.out_keys += [SCORE_KEY, TAKEOVER_KEY]
        self.q, self.p_net, self.safety_net = q, p_net, safety_net
        # A buffer, not a bool attribute: collector workers receive buffers with the weights.
        self.register_buffer("_p_drives", torch.zeros((), dtype=torch.bool))
        # One pass over the observation for Q and the network it is paired with: S in the
        # safety arms, else P (FusedCNNs.first: conv1 once; oneDNN's convolution costs the
        # same up to 16 output channels, so pairs, not triples). The partner's remaining
        # layers run only when needed (FusedCNNs.tail); P in a safety arm runs on its own,
        # only on the states it takes over.
        partner = safety_net if safety_net is not None else p_net
        pair = [q] + ([partner] if partner is not None else [])
        self.fused = FusedCNNs(pair) if all(isinstance(n, PaperCNN) for n in pair) else None
        self.threshold, self.hold = float(threshold), int(hold)
        self.explore = EGreedyModule(action_spec(), eps_init=epsilon, eps_end=epsilon)
        self.register_buffer("_hold_left", torch.zeros((), dtype=torch.long))
        self.train()

    @property
    def p_drives(self) -> bool:
        """P drives (the policy-evaluation phase of the IL arms)."""
        return bool(self._p_drives)

    @p_drives.setter
    def p_drives(self, on: bool) -> None:
        self._p_drives.fill_(bool(on))

    def train(self, mode: bool = True) -> Driver:
        super().train(mode)
        for judge in (self.p_net, self.safety_net):  # frozen judges: never dropout
            if judge is not None:
                judge.eval()
        return self

    def _p_keys(self, obs: torch.Tensor, logits: torch.Tensor | None = None) -> torch.Tensor:
        """P's greedy one-hot keys on ``obs`` (from its ``logits`` where the pass gave them)."""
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
        fused = self.fused is not None and (self.safety_net is not None or self.p_drives)
        net = self._networks(fused, obs)
        if fused:
            values, partner = net(obs)  # Q and its partner in one pass
        else:
            values = net(obs)
        td.set("action_value", values)
        if self.p_drives:
            logits = partner if self.safety_net is None else None
            td.set("action", self._p_keys(obs, logits).reshape(values.shape))
        else:
            td.set("action", nn.functional.one_hot(values.argmax(-1), values.shape[-1]))
            td = self.explore(td)
        if self.safety_net is None:
            return td
        score = partner if partner is not None else run_frozen(self.safety_net, obs)
        left = self._hold_left
        if left.shape != score.shape[:-1]:
            left = torch.zeros(score.shape[:-1], dtype=torch.long)
        is_init = td.get("is_init", None)
        if is_init is not None:
            left = torch.where(is_init.reshape(left.shape), torch.zeros_like(left), left)
        takeover, self._hold_left = takeover_rule(score, left, self.threshold, self.hold)
        td.set(SCORE_KEY, score)
        td.set(TAKEOVER_KEY, takeover)
        mask = takeover.squeeze(-1)
        if mask.any() and not self.p_drives:
            action = td["action"].clone()
            flat = mask.reshape(-1)
            keys = self._p_keys(obs.reshape(-1, *obs.shape[-3:])[flat])
            action.view(-1, action.shape[-1])[flat] = keys.to(action.dtype)
            td.set("action", action)
        return td


def make_learner(cfg: RLConfig, q: PaperCNN) -> tuple[nn.Module, DQNLoss, HardUpdate, Adam]:
    """Q's actor, the paper's loss, the target updater and Adam, wired as the stage uses them.

    Build it before freezing anything: ``HardUpdate`` only tracks the parameters that require
    grad when it is made, and the conv layers must follow theta after policy evaluation too.
    """
    q_actor = make_qvalue_module(q)
    # L(theta) = E[(r + gamma Q_theta~(s', argmax_a' Q_theta(s', a')) - Q_theta(s, a))^2];
    # TorchRL's DQNLoss, Q_theta~(s') kept per transition while theta~ stays (dqn_loss.py).
    loss_fn = CachedTargetDQNLoss(q_actor, loss_function="l2", delay_value=True, double_dqn=True)
    loss_fn.make_value_estimator(gamma=cfg.gamma)
    # theta~ <- theta every target_update_interval updates; TorchRL's HardUpdate copies on
    # the (interval + 1)-th step, so ask it for one less.
    target = HardUpdate(loss_fn, value_network_update_interval=cfg.target_update_interval - 1)
    return q_actor, loss_fn, target, Adam(loss_fn.parameters(), lr=cfg.lr)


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


def set_policy_evaluation(q: PaperCNN, driver: Driver, on: bool) -> None:
    """Policy evaluation (IL arms first): P drives and only Q's FC100 + head learn.

    Frozen parameters get no gradient, so Adam leaves them be and backward stops at FC100.
    Off: all of Q learns and epsilon-greedy Q drives.
    """
    driver.p_drives = on
    q.requires_grad_(True)
    if on:
        freeze_all_but(q, POLICY_EVALUATION_LAYERS)


def margin_loss(values: torch.Tensor, action: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's supervised large-margin loss (Hester et al. 2018, eq. 2), batch mean.

    ``max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` with ``l = margin`` for ``a != a_E``, 0 for the
    demonstrator's key ``a_E`` (here P's, one-hot ``action``): zero once Q ranks ``a_E`` first
    by at least ``margin``.

    Examples:
        >>> import torch
        >>> q = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
        >>> keys = torch.tensor([[1, 0, 0], [1, 0, 0]])
        >>> margin_loss(q, keys, 0.8)  # first: ranked first by 1 >= 0.8; second: 0.5 + 0.8
        tensor(0.6500)
    """
    index = action.argmax(-1, keepdim=True)
    penalty = torch.full_like(values, margin).scatter(-1, index, 0.0)
    return ((values + penalty).max(-1).values - values.gather(-1, index).squeeze(-1)).mean()


def batch_sums(b, evaluating: bool, p_net: nn.Module | None = None) -> dict[str, float]:
    """A batch's share of the epoch's figures. Truth is read here, for the curves only.

    With ``p_net``, P's greedy key on the batch's states (batched, on the learner side, ~1/4
    of a batch-1 pass per state) is compared with Q's greedy key at decision time
    (``q_p_agreement``): how far Q's policy has moved from P's (at the hand-off after policy
    evaluation, how much of P an IL arm keeps).
    """
    r, lane = b["next", "reward"].reshape(-1), b["truth", "in_designated_lane"].reshape(-1)
    truth = b["next", "truth"]
    extra = {}
    if p_net is not None:  # while P drives (policy evaluation) its greedy key is the action
        keys = b["action"] if evaluating else greedy_keys(p_net, b["observation"], torch.long)
        extra["q_p_agree"] = int((b["action_value"].argmax(-1) == keys.argmax(-1)).sum())
    return extra | {
        "frames": b.numel(),
        "evaluating": b.numel() * evaluating,
        "reward": float(r.sum()),  # R(s_t) of the states visited
        "judge_reward": float(b.get(("next", "judge_reward"), b["next", "reward"]).sum()),
        "action_value": float(b["action_value"].max(-1).values.sum()),
        "off_road": int(truth["off_road_event"].sum()),
        "crashes": int(truth["crash_event"].sum()),
        "takeovers": int(b.get(("safety", "takeover"), torch.zeros(1)).sum()),
        "restarts": int((b["next", "restart_reason"] > 0).sum()),
        "restarts_stuck": int((b["next", "restart_reason"] == RESTART_STUCK).sum()),
        "restarts_wrong_way": int((b["next", "restart_reason"] == RESTART_WRONG_WAY).sum()),
        "in_lane": int(lane.sum()),
        "agree": int(((r > 0) == lane).sum()),  # R's sign vs the truth's lane label
        "agree_in_lane": int(((r > 0) & lane).sum()),  # R says good where the truth does
        "agree_out_of_lane": int(((r <= 0) & ~lane).sum()),  # R says bad where the truth does
    }


def epoch_row(sums: dict[str, float], epoch: int, frames: int, updates: int) -> dict[str, Any]:
    """The metrics.csv row of an epoch from its sums."""
    n = max(1, sums.get("frames", 0))

    def per(key: str, d: float = n) -> float:
        return round(sums.get(key, 0) / d, 6) if d else float("nan")

    # R's sign recall on each truth class (nan where the epoch has none of it) and their mean:
    # unlike the agreement, an R that says "bad" everywhere scores 0.5, whatever the lane share.
    in_lane = sums.get("in_lane", 0)
    in_recall = per("agree_in_lane", in_lane)
    out_recall = per("agree_out_of_lane", sums.get("frames", 0) - in_lane)
    balanced = round((in_recall + out_recall) / 2, 6)
    return {
        "epoch": epoch,
        "frames": frames,
        "avg_reward": per("reward"),
        "avg_judge_reward": per("judge_reward"),
        "avg_action_value": per("action_value"),
        "accidents": int(sums.get("off_road", 0) + sums.get("crashes", 0)),
        "off_road_events": int(sums.get("off_road", 0)),
        "crash_events": int(sums.get("crashes", 0)),
        "takeover_fraction": per("takeovers"),
        "restarts": int(sums.get("restarts", 0)),
        "restarts_stuck": int(sums.get("restarts_stuck", 0)),
        "restarts_wrong_way": int(sums.get("restarts_wrong_way", 0)),
        "lane_fraction": per("in_lane"),
        "reward_lane_agreement": per("agree"),
        "reward_recall_in_lane": in_recall,
        "reward_recall_out_of_lane": out_recall,
        "reward_lane_balanced": balanced,
        "q_p_agreement": per("q_p_agree") if "q_p_agree" in sums else float("nan"),
        "td_loss": per("loss", sums.get("updates", 0)),
        "updates": updates,
        "policy_evaluation_fraction": per("evaluating"),
        "seconds_per_frame": per("seconds"),
    }


LIVE = ("epoch", "avg_reward", "avg_action_value", "accidents", "takeover_fraction")
CURVES = ("avg_reward", "avg_action_value", "accidents", "takeover_fraction", "restarts",
          "lane_fraction", "reward_lane_balanced", "q_p_agreement", "td_loss")  # fmt: skip


def plot_rl_curves(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """One panel per curve of the paper's RL figures (and the truth-based ones), per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(12, 8))
    epochs = [int(r["epoch"]) for r in rows]
    for ax, key in zip(axes.flat, CURVES):
        ax.plot(epochs, [float(r[key]) for r in rows], "o-", ms=3)
        ax.set_title(key.replace("_", " "), fontsize=9)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    tmp.replace(path)


def make_rl_env(
    cfg: RLConfig,
    reward_net: nn.Module | None = None,
    safety_net: nn.Module | None = None,
    safe_policy: nn.Module | None = None,
    threshold: float = 0.0,
    keep_pixels: bool = False,
) -> TransformedEnv:
    """``make_env`` + the network input (+ LearnedReward, + SafetyArbiter), screen dropped
    (``keep_pixels``: kept, e.g. for a video).

    The RL stage itself calls it with no networks: its driver takes the safety decision
    (:class:`Driver`) and R(s) is computed batched on the learner side, where it costs a
    quarter of what one forward pass per step does. With the networks given, the env is the
    self-contained one of the paper (reward and safety module inside), for other pipelines.
    """
    env = make_env(dataclasses.replace(cfg.env, network_input=True))
    for t in env.transform:  # rl.restart: a restart truncates, or terminates, the episode
        if isinstance(t, RestartDetector):
            t.terminal = cfg.restart != "truncate"
    if reward_net is not None:
        env.append_transform(LearnedReward(reward_net))
    if safety_net is not None:  # after CruiseControl: its inverse must run first
        env.append_transform(SafetyArbiter(safety_net, safe_policy, threshold, cfg.safety_hold))
    env.append_transform(InitTracker())  # TorchRL's is_init, which the collector expects
    if keep_pixels:
        return env
    # The raw screen has been read by now; keeping it would triple the collector's batches.
    return env.append_transform(ExcludeTransform("pixels"))


def _network(x, head: str, what: str) -> PaperCNN | None:
    if x is None or isinstance(x, nn.Module):
        return x
    return load_network(x, head=head, what=what)[0]


def rl(
    cfg: RLConfig,
    out_dir: str | Path,
    policy: str | Path | PaperCNN | None = None,
    reward: str | Path | PaperCNN | None = None,
    safety: str | Path | PaperCNN | None = None,
    progress: bool = True,
    progress_position: int | None = None,
    judge: str | Path | PaperCNN | None = None,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train Q by double DQN on R(s); writes ``q.pt``, ``metrics.csv``, ``rl_curves.png``.

    Args:
        cfg: the stage's settings (``cfg.arm`` picks the initialisation and safety module).
        out_dir: the run's directory; a ``checkpoint.pt`` there is resumed.
        policy: P (``policy.pt`` or a network): IL initialisation and the safe policy.
        reward: R (``reward.pt`` or a network): the only reward the agent gets.
        safety: S (``safety.pt``, whose ``extra["threshold"]`` is used, or a network).
        progress: show a progress bar with the epoch's live figures.
        progress_position: the bar's line (tqdm's ``position``), for arms run side by side.
        judge: another reward network that scores the visited states for the metrics only
            (``avg_judge_reward``), never for learning: the paper's reward-quality ablation
            trains on R from 20% of the labels and is judged, as the full arm, by R_lane.
            Default: R itself (``avg_judge_reward`` = ``avg_reward``).
        logger: also log each epoch's row there, step = frames (picklable settings: each
            arm's process makes its own logger; experiment: ``out_dir``'s path in the run).

    Returns:
        The last epoch's metrics, ``rows`` (one per epoch), ``artifact`` and ``resumed_from``.

    Examples:
        >>> from steer_torchrl.stages.rl import RLConfig, rl
        >>> cfg = RLConfig(arm="il_safety", frames=30_000)  # two epochs of 15 000 frames
        >>> out = rl(cfg, "runs/rl", "policy.pt", "reward.pt", "safety.pt")  # doctest: +SKIP
        >>> out["avg_reward"], out["takeover_fraction"]  # doctest: +SKIP
    """
    with torch_threads(cfg.threads):  # restored after: the caller's other work keeps its own
        return _train_q(
            cfg, Path(out_dir), policy, reward, safety, progress, progress_position, judge, logger
        )


def _train_q(
    cfg: RLConfig, out_dir: Path, policy, reward, safety, progress: bool, position=None, judge=None,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(".checkpoint.pt.tmp*"):  # a checkpoint write a kill cut short
        stale.unlink()
    seed_everything(cfg.seed)
    r = _network(reward, "reward", "reward network")
    p = _network(policy, "policy", "policy network")
    s = _network(safety, "safety", "safety network")
    judge_net = _network(judge, "reward", "judge reward network")
    if (
        r is None
        or ((cfg.il_init or cfg.uses_safety) and p is None)
        or (cfg.uses_safety and s is None)
    ):
        raise ValueError(
            f"arm {cfg.arm!r} needs reward=, policy= (IL or safety arms), safety= (safety arms)"
        )
    threshold = cfg.safety_threshold
    if cfg.uses_safety and threshold is None:
        if isinstance(safety, nn.Module):
            raise ValueError("give cfg.safety_threshold with a safety network (or pass safety.pt)")
        threshold = float(load_network(safety, head="safety")[1]["extra"]["threshold"])

    # Q: P's architecture without the softmax; IL initialisation copies P but the last layer.
    # NHWC convolutions (cfg.channels_last): R scores whole batches, S, P and Q act at batch
    # 1 and Q learns at batch 32, all faster so. Not for the networks a Ray collector
    # receives: its weight transfer (gloo) takes contiguous tensors only. Worker processes
    # (multiprocess, async) share the weights' memory, any layout.
    nhwc = cfg.channels_last
    ray = cfg.collector.backend == "ray"
    for net, sent in ((r, False), (p, True), (s, True), (judge_net, False)):
        if isinstance(net, PaperCNN) and nhwc and not (sent and ray):
            net.to_channels_last()
        if isinstance(net, PaperCNN):
            net.set_conv_dtype(cfg.conv_dtype)
    q = PaperCNN(
        dataclasses.replace(
            (p or r).cfg,
            head="q",
            dropout=cfg.q_dropout,
            channels_last=nhwc and not ray,
            conv_dtype=cfg.conv_dtype,
        )
    )
    if cfg.il_init:
        init_q_from_policy(q, p, bound=cfg.init_bound)
    q_actor, loss_fn, target, optim = make_learner(cfg, q)
    # Each sample is consumed by one update before the next is drawn: reuse its float buffer.
    # Samples come in Q's memory layout, so that the loss's three passes convert nothing.
    # And in the dtype its convolutions take (bf16 with conv_dtype=bfloat16: no cast per pass).
    memory = StreamReplay(cfg.memory_frames, cfg.env.frame_gap, cfg.collector.num_collectors,
                          reuse_sample_buffer=True, channels_last=q.cfg.channels_last,
                          dtype=CONV_DTYPES[cfg.conv_dtype])  # fmt: skip
    driver = Driver(q, cfg.epsilon, p, s if cfg.uses_safety else None, threshold or 0.0,
                    cfg.safety_hold, compile=cfg.compile)  # fmt: skip
    # R(s_t) of each collected batch at once, on the learner side (LearnedReward.forward):
    # batched it costs ~1/4 of a forward pass per decision, and it is off the decision path.
    learned_reward = LearnedReward(r)
    judge_reward = LearnedReward(judge_net, out_key="judge_reward") if judge_net else None

    frames, updates, credit, rows, epoch = 0, 0, 0.0, [], {}
    ckpt_path = out_dir / "checkpoint.pt"
    if ckpt_path.exists():
        ck = load_artifact(ckpt_path, "stage 5's resume checkpoint")
        if ck["arm"] != cfg.arm:
            raise ArtifactError(
                f"{out_dir} holds a {ck['arm']!r} run; use another --out for {cfg.arm!r}"
            )
        loss_fn.load_state_dict(ck["loss"])  # Q (theta) and its target (theta~)
        optim.load_state_dict(ck["optim"])
        target.load_state_dict(ck["target"])
        memory.load_state_dict(ck["memory"])
        frames, updates, credit, rows = ck["frames"], ck["updates"], ck["credit"], ck["rows"]
        epoch = ck["epoch"]
        torch.set_rng_state(ck["rng"]["torch"])  # exploration and replay sampling
        random.setstate(ck["rng"]["python"])
    resumed_from = frames
    if rows:  # a kill between the checkpoint and the CSV must not lose or repeat a row
        _write_csv(rows, out_dir / "metrics.csv")

    def checkpoint() -> None:
        save_atomic(
            {
                "arm": cfg.arm,
                "loss": loss_fn.state_dict(),
                "optim": optim.state_dict(),
                "target": target.state_dict(),
                "memory": memory.state_dict(),
                "frames": frames,
                "updates": updates,
                "credit": credit,
                "rows": rows,
                "epoch": epoch,
                "rng": {"torch": torch.get_rng_state(), "python": random.getstate()},
            },
            ckpt_path,
        )
        if rows:
            _write_csv(rows, out_dir / "metrics.csv")
            plot_rl_curves(rows, out_dir / "rl_curves.png", f"RL ({cfg.arm})")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.frames, initial=frames, desc=f"rl {cfg.arm}", unit="frame", position=position
        )
    if frames < cfg.frames:
        # Only the safety arms get the module (in the driver): others ignore a safety.pt.
        evaluating = cfg.il_init and frames < cfg.policy_eval_frames
        set_policy_evaluation(q, driver, evaluating)
        # TorchRL's Collector in this process, in worker processes or on Ray actors
        # (cfg.collector); a resumed run drives on from fresh episodes (seed + frames).
        collector = make_collector(
            cfg.collector, functools.partial(make_rl_env, cfg), driver,
            cfg.frames_per_batch, cfg.frames - frames, seed=cfg.seed + frames,
        )  # fmt: skip
        log = make_logger(logger, out_dir, fresh=not rows)
        t0 = time.perf_counter()
        for batch in collector:  # frames_per_batch decisions of the driver (and arbiter)
            for worker, part in worker_batches(batch):  # each worker's frames in time order
                learned_reward(part)  # ("next", "reward") = R(s_t), the only reward there is
                memory.extend(part, worker)
            if judge_reward is not None:  # for the metrics only: nothing learns from it
                judge_reward(batch)
            for key, value in batch_sums(batch, evaluating, p).items():
                epoch[key] = epoch.get(key, 0) + value
            frames += batch.numel()
            credit += cfg.utd * batch.numel()
            # the updates at the learner's thread count; acting (in-process) keeps its own
            with torch_threads(cfg.collector.learner_threads or 0):
                while (
                    credit >= 1 and frames >= cfg.learning_starts and len(memory) >= cfg.batch_size
                ):
                    credit -= 1
                    sample = memory.sample(cfg.batch_size)  # (s, a, r = R(s), s') ~ B, uniformly
                    if cfg.restart == "penalty":
                        restart_penalty(sample, cfg.gamma)
                    loss = td_loss = loss_fn(sample)["loss"]
                    if evaluating and cfg.pe_margin > 0:  # every stored key is P's (P drove)
                        loss = loss + margin_loss(q(sample["observation"]), sample["action"],
                                                  cfg.pe_margin)  # fmt: skip
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    optim.step()
                    target.step()  # theta~ <- theta once per iteration
                    updates += 1
                    epoch["loss"] = epoch.get("loss", 0.0) + td_loss.item()
                    epoch["updates"] = epoch.get("updates", 0) + 1
            push_policy_weights(collector)  # workers act with the new Q (no-op in-process)
            epoch["seconds"] = epoch.get("seconds", 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()  # the seconds include collecting the batch
            if frames % cfg.epoch_frames == 0 or frames == cfg.frames:
                rows.append(epoch_row(epoch, len(rows), frames, updates))
                epoch = {}
                log_row(log, rows[-1], by="frames")
            if (
                frames % cfg.checkpoint_frames == 0
                or frames % cfg.epoch_frames == 0
                or frames == cfg.frames
            ):
                checkpoint()
            evaluating = cfg.il_init and frames < cfg.policy_eval_frames
            set_policy_evaluation(q, driver, evaluating)
            if bar is not None:
                bar.update(batch.numel())
                live = epoch_row(epoch, len(rows), frames, updates) if epoch else rows[-1]
                bar.set_postfix({k: live[k] for k in LIVE}, refresh=False)
        collector.shutdown()
        close_logger(log)
    if bar is not None:
        bar.close()
    q.requires_grad_(True)
    metrics = {**(rows[-1] if rows else {}), "arm": cfg.arm, "conv_dtype": cfg.conv_dtype}
    path = save_network(
        q, out_dir / "q.pt", "rl", metrics, extra={"arm": cfg.arm, "frames": frames}
    )
    hits = loss_fn.target_hits / max(1, loss_fn.target_lookups)  # this process's updates
    return {**metrics, "rows": rows, "artifact": str(path), "resumed_from": resumed_from,
            "target_cache_hit_rate": round(hits, 4)}  # fmt: skip


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """``python -m steer_torchrl.stages.rl --out DIR --reward R.pt ...`` (``--help`` lists all)."""
    parser = argparse.ArgumentParser(
        prog="python -m steer_torchrl.stages.rl",
        description="Stage 5: double DQN on the learned reward (rerun the command to resume).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", required=True, help="run directory (rerun to resume)")
    for name in ("policy", "reward", "safety"):
        parser.add_argument(f"--{name}", help=f"{name}.pt from its stage")
    parser.add_argument("--track", default=EnvConfig().game.track, help="game track")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--collector", default="sync", choices=BACKENDS, help="who steps the env (collectors)"
    )
    parser.add_argument("--num-collectors", type=int, default=1, help="collector workers")
    for f in dataclasses.fields(RLConfig):
        if f.name not in ("env", "collector"):
            kind = type(f.default) if f.default is not None else float
            if kind is bool:  # argparse's bool("false") is True
                kind = _parse_bool
            parser.add_argument(
                f"--{f.name.replace('_', '-')}",
                type=kind,
                default=f.default,
                choices={
                    "arm": ARMS,
                    "conv_dtype": ["auto", *sorted(CONV_DTYPES)],
                    "restart": RESTART_MODES,
                }.get(f.name),
                help="RLConfig." + f.name,
            )
    args = vars(parser.parse_args(argv))
    env = EnvConfig()
    env.game.track = args.pop("track")
    collector = CollectorConfig(args.pop("collector"), args.pop("num_collectors"))
    fields = {f.name for f in dataclasses.fields(RLConfig)}
    try:
        cfg = RLConfig(
            env=env, collector=collector, **{k: v for k, v in args.items() if k in fields}
        )
    except ValueError as err:  # one line, exit 2, as argparse's own errors
        parser.error(str(err))
    result = rl(
        cfg, args["out"], args["policy"], args["reward"], args["safety"], not args["no_progress"]
    )
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
    return result


if __name__ == "__main__":
    main()
