"""Stage 5 on TorchRL's ``DQNTrainer``: the paper's Q, and hooks for what our loop adds.

TorchRL's trainer (``torchrl.trainers.algorithms.DQNTrainer``, built from a YAML by
``hydra.utils.instantiate(cfg.trainer)``, see ``examples/torchrl_trainer``) acts with Q and
epsilon-greedy and syncs only those weights. Everything else of stage 5 comes in as config:

* the env carries the safety module, as :class:`~steer_torchrl.transforms.SafetyArbiter`
  (``transform/steer_safety_arbiter``), and the replay is
  :class:`~steer_torchrl.rl.replay.FramePairReplayBuffer` (``replay_buffer/steer_frame_pair``);
* Q is :func:`paper_q_actor` (``model/steer_paper_q``): the paper's CNN, IL-initialised from P;
* three trainer hooks (``hook/steer_*``), at the stages of TorchRL's hook API that need no
  deprecated one: :class:`ScoreReward` (R(s_t) of each collected batch at once,
  ``batch_process``), :class:`PolicyEvaluation` (P drives and only Q's last two FC layers learn,
  ``post_steps``) and :class:`Stage5Metrics` (our stage 5's ``metrics.csv`` columns from the
  truth, ``q.pt`` at the end).

What it cannot do, and our loop (:mod:`steer_torchrl.rl`) does: DQfD's margin in
policy evaluation (the loss is TorchRL's ``DQNLoss``; ``DQNTrainerConfig`` has no field for an
``OptimizationStepper`` that would add it), the cached target values
(:class:`~steer_torchrl.rl.loss.CachedTargetDQNLoss`), one replay stream per collector
worker (``ReplayBufferTrainer`` flattens the workers' batches into one), and
``learning_starts`` (``init_random_frames`` also makes the collector act at random, and the
frames collected before it never reach the replay: the trainer extends the buffer only in
the optimisation phase).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.modules import QValueActor
from torchrl.trainers import TrainerHookBase

from steer_torchrl.artifacts import learned_reward_from_artifact, load_network, save_network
from steer_torchrl.models import (
    POLICY_EVALUATION_LAYERS,
    PaperCNN,
    freeze_all_but,
    init_q_from_policy,
    make_qvalue_module,
)
from steer_torchrl.rl import batch_sums, epoch_row, plot_rl_curves
from steer_torchrl.stages.fit import _write_csv
from steer_torchrl.transforms import LearnedReward, SafetyArbiter

__all__ = [
    "PaperQValueConfig",
    "PolicyEvaluation",
    "PolicyEvaluationConfig",
    "ScoreReward",
    "ScoreRewardConfig",
    "Stage5Metrics",
    "Stage5MetricsConfig",
    "paper_q_actor",
    "q_network",
    "safety_arbiters",
]


def paper_q_actor(
    policy: str | None = None, init_bound: float = 1e-3, dropout: float = 0.0
) -> QValueActor:
    """Q as TorchRL's ``QValueActor``: the paper's CNN with the Q head, IL-initialised from P.

    Args:
        policy: ``policy.pt`` (stage 2): Q copies P's trunk and draws its head from
            U[-init_bound, init_bound], the paper's IL initialisation; ``None``: a random Q.
        init_bound: the head's bound (paper: 1e-3).
        dropout: Q's dropout (0: it would make the TD targets noisy; see ``RLConfig``).

    Examples:
        >>> q = paper_q_actor()
        >>> q.in_keys, q_network(q).head.out_features
        (['observation'], 3)
    """
    if policy is None:
        return make_qvalue_module(PaperCNN(head="q", dropout=dropout))
    p, _ = load_network(policy, head="policy", what="policy network")
    q = PaperCNN(dataclasses.replace(p.cfg, head="q", dropout=dropout))
    init_q_from_policy(q, p, bound=init_bound)
    return make_qvalue_module(q)


def q_network(module: nn.Module) -> PaperCNN:
    """The :class:`~steer_torchrl.models.PaperCNN` inside a Q actor (or a DQN loss holding one:
    its ``value_network``, whose parameters are the ones the loss trains)."""
    module = getattr(module, "value_network", module)
    for m in module.modules():
        if isinstance(m, PaperCNN):
            return m
    raise ValueError(f"no PaperCNN in {type(module).__name__}: build Q with paper_q_actor")


def safety_arbiters(env: Any) -> Iterator[SafetyArbiter]:
    """The :class:`~steer_torchrl.transforms.SafetyArbiter` transforms of a (nested)
    ``TransformedEnv``, outermost first."""
    while isinstance(env, TransformedEnv):
        for t in env.transform:
            if isinstance(t, SafetyArbiter):
                yield t
        env = env.base_env


class ScoreReward(TrainerHookBase):
    """``("next", "reward") = R(s_t)`` on each collected batch, before it reaches the replay.

    As our stage 5 does: R scores the whole batch at once, on the learner side (a quarter of
    the cost of one pass per decision), off the decision path. Registered at TorchRL's
    ``batch_process`` stage, so the reward the trainer logs (``r_training``) and the replay
    stores is R's. The alternative is the same :class:`~steer_torchrl.transforms.LearnedReward`
    in the env's transforms; use one or the other.

    It also writes the episode's return so far, ``("next", episode_reward_key)``, what
    TorchRL's ``RewardSum`` would have written in the env and ``DQNTrainer`` logs
    (``r_total``), carried over from batch to batch (time is the batch's last dimension).

    Args:
        reward: the ``LearnedReward`` (``transform/steer_learned_reward``'s node) or a
            ``reward.pt`` path.
        episode_reward_key: where the return so far goes (``None``: not written).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.models import PaperCNN
        >>> hook = ScoreReward(LearnedReward(PaperCNN(head="reward")))
        >>> done = torch.tensor([[False], [True], [False], [False]])  # an episode ends at 1
        >>> batch = TensorDict(observation=torch.rand(4, 6, 144, 192), next={"done": done},
        ...                    batch_size=[4])
        >>> out = hook(batch)
        >>> r, ret = out["next", "reward"].squeeze(-1), out["next", "reward_sum"].squeeze(-1)
        >>> torch.allclose(ret, torch.stack([r[0], r[0] + r[1], r[2], r[2] + r[3]]))
        True
    """

    def __init__(
        self, reward: LearnedReward | str, episode_reward_key: str | None = "reward_sum"
    ) -> None:
        if isinstance(reward, (str, Path)):
            reward = learned_reward_from_artifact(reward)
        self.reward = reward
        self.episode_reward_key = episode_reward_key
        self._returns: torch.Tensor | None = None  # each env's return so far

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        batch = self.reward(batch)
        if self.episode_reward_key is None:
            return batch
        r = batch.get(("next", self.reward.out_keys[0]))  # [..., T, 1]
        done = batch.get(("next", "done"))
        if self._returns is None or self._returns.shape != r.shape[:-2] + r.shape[-1:]:
            self._returns = torch.zeros(r.shape[:-2] + r.shape[-1:])
        out = torch.empty_like(r)
        for t in range(r.shape[-2]):
            self._returns = self._returns + r[..., t, :]
            out[..., t, :] = self._returns
            self._returns = torch.where(done[..., t, :], 0.0, self._returns)
        batch.set(("next", self.episode_reward_key), out)
        return batch

    def register(self, trainer, name: str = "score_reward") -> None:
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return None


class PolicyEvaluation(TrainerHookBase):
    """The paper's policy-evaluation phase: for the first ``frames`` frames P drives and only
    Q's last two FC layers learn; then all of Q learns and epsilon-greedy Q drives.

    ``DQNTrainer``'s collector acts with Q, so P drives through the env's
    :class:`~steer_torchrl.transforms.SafetyArbiter`: its threshold is raised to +inf for the
    phase (every state "unsafe": P's greedy key is pressed and stored, no epsilon) and put back
    after. The IL arm without the safety module keeps an arbiter with ``threshold: -.inf`` for
    this. During the phase the stored ``("safety", "takeover")`` is therefore True everywhere
    (our own loop's driver records S's decision instead). The frozen parameters get no
    gradient, so Adam leaves them be; ``HardUpdate`` was built before they were frozen and
    keeps following all of Q.

    Checked after each batch's updates (``post_steps``), as our loop does: the updates of the
    batch that crosses ``frames`` still belong to the phase. The decision after the switch is
    still P's: the arbiter stored it with the state, before the switch.

    Args:
        frames: the phase's length in frames (0: no phase, e.g. the random-Q arms).
        layers: the layers that learn during it (paper: FC100 and the head).

    Examples:
        >>> PolicyEvaluation(frames=5000).layers
        ('fc', 'head')
    """

    def __init__(self, frames: int, layers: tuple[str, ...] | list[str] = POLICY_EVALUATION_LAYERS):
        self.frames = int(frames)
        self.layers = tuple(layers)
        self.active = False
        self._q: PaperCNN | None = None
        self._arbiters: list[tuple[SafetyArbiter, float]] = []

    def register(self, trainer, name: str = "policy_evaluation") -> None:
        self._trainer = trainer
        trainer.register_op("post_steps", self.step)
        trainer.register_module(name, self)
        if self.frames > 0 and trainer.collected_frames < self.frames:
            collector = trainer.collector
            if getattr(collector, "env", None) is None:
                raise ValueError(
                    f"policy evaluation needs the collector's env in this process, to let P "
                    f"drive through its SafetyArbiter; {type(collector).__name__} has none: "
                    "use collector: sync"
                )
            self.start(q_network(trainer.loss_module), collector.env, collector)

    def start(self, q: PaperCNN, env: Any, collector: Any = None) -> None:
        """Begin the phase: freeze Q but ``layers``, let P drive through the arbiters.

        The arbiter stores its decision with each new state, and a collector has already reset
        its env (decided under the old threshold): ``collector`` is reset again, so that P
        drives from the first decision on.
        """
        arbiters = list(safety_arbiters(env))
        if not arbiters:
            raise ValueError(
                "policy evaluation needs the env's SafetyArbiter (transform/steer_safety_arbiter):"
                " P drives through it. Add one (threshold: -.inf for an arm without the safety "
                "module), or set the phase's frames to 0"
            )
        self._q, self._arbiters = q, [(a, a.threshold) for a in arbiters]
        freeze_all_but(q, self.layers)
        for arbiter, _ in self._arbiters:
            arbiter.threshold = math.inf
        self.active = True
        if collector is not None:
            collector.reset()

    def stop(self) -> None:
        """End the phase: all of Q learns, the arbiters get their thresholds back."""
        if self._q is not None:
            self._q.requires_grad_(True)
        for arbiter, threshold in self._arbiters:
            arbiter.threshold = threshold
        self.active = False

    def step(self) -> None:
        if self.active and self._trainer.collected_frames >= self.frames:
            self.stop()

    def state_dict(self) -> dict[str, Any]:
        return {"active": self.active}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if self.active and not state_dict["active"]:  # resumed past the phase
            self.stop()


class Stage5Metrics(TrainerHookBase):
    """Our stage 5's ``metrics.csv`` (the same columns, one row per ``epoch_frames``), its
    ``rl_curves.png`` and, at the end, ``q.pt``; the live figures also go to TorchRL's logger.

    The truth (lane, accidents) is read here, for the curves only, as our loop reads it
    (:func:`~steer_torchrl.rl.batch_sums`). Hook stages: ``batch_process`` (the batch's
    sums; register it after :class:`ScoreReward`, so ``avg_reward`` is R's), ``post_optim``
    (updates), ``post_optim_complete_log`` (the batch's mean TD loss), ``post_steps`` (a row
    per epoch), ``post_steps_log`` (the live figures) and ``shutdown`` (the files).

    Args:
        out_dir: where the files go (Hydra's run directory by default: the working directory).
        epoch_frames: frames per row (paper: 15 000).
        policy_eval_frames: the policy-evaluation phase's frames (``policy_evaluation_fraction``).
        policy: ``policy.pt``, for ``q_p_agreement`` (Q's greedy key against P's); ``None``: nan.
        arm: the arm's name, kept in ``q.pt``.

    Examples:
        >>> Stage5Metrics(out_dir="runs/trainer", epoch_frames=15_000).epoch_frames
        15000
    """

    def __init__(
        self,
        out_dir: str = ".",
        epoch_frames: int = 15_000,
        policy_eval_frames: int = 0,
        policy: str | None = None,
        arm: str = "il_safety",
    ) -> None:
        self.out_dir = Path(out_dir)
        self.epoch_frames = int(epoch_frames)
        self.policy_eval_frames = int(policy_eval_frames)
        self.p_net = None if policy is None else load_network(policy, head="policy")[0]
        self.arm = arm
        self.frames, self.updates, self.rows = 0, 0, []
        self.epoch: dict[str, float] = {}
        self._batch_updates = 0
        self._t0: float | None = None

    def register(self, trainer, name: str = "stage5_metrics") -> None:
        self._trainer = trainer
        trainer.register_op("batch_process", self.add_batch)
        trainer.register_op("post_optim", self.count_update)
        trainer.register_op("post_optim_complete_log", self.add_losses)
        trainer.register_op("post_steps", self.end_batch)
        trainer.register_op("post_steps_log", self.live)
        trainer.register_op("shutdown", self.close)
        trainer.register_module(name, self)

    def _add(self, sums: dict[str, float]) -> None:
        for key, value in sums.items():
            self.epoch[key] = self.epoch.get(key, 0) + value

    def add_batch(self, batch: TensorDictBase) -> TensorDictBase:
        if self._t0 is None:
            self._t0 = time.perf_counter()
        evaluating = self.frames < self.policy_eval_frames  # as PolicyEvaluation decides
        self._add(batch_sums(batch, evaluating, self.p_net))
        self.frames += batch.numel()
        return batch

    def count_update(self) -> None:
        self._batch_updates += 1

    def add_losses(self, optim_steps: int, average_losses: TensorDictBase | None) -> None:
        if average_losses is not None and self._batch_updates:
            mean = float(average_losses.get("loss"))
            self._add({"loss": mean * self._batch_updates, "updates": self._batch_updates})
        self.updates += self._batch_updates
        self._batch_updates = 0

    def end_batch(self) -> None:
        now = time.perf_counter()
        self._add({"seconds": now - (self._t0 or now)})  # collecting the batch and its updates
        self._t0 = now
        if self.frames % self.epoch_frames == 0:
            self._end_epoch()

    def _end_epoch(self) -> None:
        self.rows.append(epoch_row(self.epoch, len(self.rows), self.frames, self.updates))
        self.epoch = {}
        self.out_dir.mkdir(parents=True, exist_ok=True)
        _write_csv(self.rows, self.out_dir / "metrics.csv")

    def live(self, batch: TensorDictBase) -> dict[str, float]:
        """The running epoch's figures (the last row's at an epoch's end), for TorchRL's logger
        (which writes them every ``log_interval`` frames)."""
        if self.epoch:
            row = epoch_row(self.epoch, len(self.rows), self.frames, self.updates)
        else:
            row = self.rows[-1] if self.rows else {}
        keys = ("avg_reward", "avg_action_value", "accidents", "takeover_fraction")
        return {k: float(row[k]) for k in keys if k in row}

    def close(self) -> None:
        if self.epoch.get("frames"):
            self._end_epoch()  # the last, partial epoch
        if self.rows:
            plot_rl_curves(
                self.rows, self.out_dir / "rl_curves.png", f"RL ({self.arm}, DQNTrainer)"
            )
        metrics = {**(self.rows[-1] if self.rows else {}), "arm": self.arm}
        q = q_network(self._trainer.loss_module)
        q.requires_grad_(True)
        extra = {"arm": self.arm, "frames": self.frames, "trainer": "torchrl.DQNTrainer"}
        save_network(q, self.out_dir / "q.pt", "rl", metrics, extra=extra)

    def state_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "updates": self.updates, "rows": self.rows,
                "epoch": self.epoch}  # fmt: skip

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.frames, self.updates = state_dict["frames"], state_dict["updates"]
        self.rows, self.epoch = list(state_dict["rows"]), dict(state_dict["epoch"])


@dataclass
class PaperQValueConfig:
    """TorchRL config of :func:`paper_q_actor` (``model/steer_paper_q``).

    Its fields. A virtual subclass of TorchRL's ``ModelConfig`` once
    :func:`steer_torchrl.torchrl_configs.register` has run, so that importing this module
    leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> type(instantiate(PaperQValueConfig())).__name__
        'QValueActor'
    """

    policy: str | None = None
    init_bound: float = 1e-3
    dropout: float = 0.0
    _partial_: bool = False
    _target_: str = "steer_torchrl.rl.trainer.paper_q_actor"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""


@dataclass
class ScoreRewardConfig:
    """TorchRL config of :class:`ScoreReward` (``hook/steer_score_reward``).

    ``reward``: a ``transform/steer_learned_reward`` node or a ``reward.pt`` path. A virtual
    subclass of TorchRL's ``HookConfig`` once :func:`steer_torchrl.torchrl_configs.register`
    has run.

    Examples:
        >>> ScoreRewardConfig(reward="reward.pt")._target_
        'steer_torchrl.rl.trainer.ScoreReward'
    """

    reward: Any = MISSING
    episode_reward_key: str | None = "reward_sum"
    _target_: str = "steer_torchrl.rl.trainer.ScoreReward"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""


@dataclass
class PolicyEvaluationConfig:
    """TorchRL config of :class:`PolicyEvaluation` (``hook/steer_policy_evaluation``).

    A virtual subclass of TorchRL's ``HookConfig`` once
    :func:`steer_torchrl.torchrl_configs.register` has run.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(PolicyEvaluationConfig(frames=100)).frames
        100
    """

    frames: int = 5000
    layers: list[str] = field(default_factory=lambda: list(POLICY_EVALUATION_LAYERS))
    _target_: str = "steer_torchrl.rl.trainer.PolicyEvaluation"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""


@dataclass
class Stage5MetricsConfig:
    """TorchRL config of :class:`Stage5Metrics` (``hook/steer_stage5_metrics``).

    A virtual subclass of TorchRL's ``HookConfig`` once
    :func:`steer_torchrl.torchrl_configs.register` has run.

    Examples:
        >>> from hydra.utils import instantiate
        >>> instantiate(Stage5MetricsConfig(epoch_frames=400)).epoch_frames
        400
    """

    out_dir: str = "."
    epoch_frames: int = 15_000
    policy_eval_frames: int = 0
    policy: str | None = None
    arm: str = "il_safety"
    _target_: str = "steer_torchrl.rl.trainer.Stage5Metrics"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
