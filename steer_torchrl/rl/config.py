"""Stage 5's settings: :class:`RLConfig`, the paper's values unless marked.

Choices the paper leaves open (marked "not in the paper"): batch size, learning rate,
update-to-data ratio, when learning starts, the policy-evaluation length, what an "iteration"
of the target is, and how a restart enters the TD target. Q has no dropout: the supervised
stages used it to regularise, but in TD learning it would make Q(s') and the targets noisy.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from steer_torchrl.devices import check_device
from steer_torchrl.envs import EnvConfig
from steer_torchrl.models.cnn import CONV_DTYPES
from steer_torchrl.models.precision import resolve_conv_dtype
from steer_torchrl.ranges import INFINITIES, check_ranges, ranged
from steer_torchrl.rl.arms import ARMS
from steer_torchrl.rl.collectors import CollectorConfig
from steer_torchrl.rl.hooks import check_hook_specs

__all__ = ["RESTART_MODES", "RLConfig"]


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
            pressed at their initial ~0, so that Q rarely ranks P's key first and the epoch
            after the hand-off has more accidents (BENCHMARKS.md, "The hand-off from P to Q").
        pe_utd: IL arms, policy evaluation only: gradient updates per collected frame while P
            drives (not in the paper; ``None``, the default: ``utd``). P's transitions are a
            fixed policy's, and with the fast path an update costs only Q's head, so policy
            evaluation can run many more updates than the hand-off budget of frames gives.
        pe_target: IL arms, policy evaluation only: the TD target's a' (not in the paper's
            loss, which is double DQN's ``max``; its prose calls the phase an evaluation of
            P, "learning a critic ... while fixing the acting policy"): ``max`` (default,
            the paper's written loss), ``sarsa`` (the key P pressed at s', P's greedy key
            where none was logged) or ``expected`` (P's softmax at s'); see
            :func:`~steer_torchrl.rl.loss.pe_policy`.
        pe_epsilon: IL arms, policy evaluation only: P's keys epsilon-greedy while it drives
            (not in the paper: 0, P greedy), so that the keys P never presses get TD targets
            of their own instead of keeping their initial values; the margin (``pe_margin``)
            then applies only to the transitions whose key is P's.
        init_value: IL arms: every key's initial value, Q's head bias (not in the paper:
            ``None``, the default, is its U[-init_bound, init_bound]). P's value under R is
            about ``R_P / (1 - gamma)`` (``p_eval.json``'s ``avg_reward``): a value below it
            is pessimistic for the keys P never presses, so that they do not win the argmax
            before they are tried.
        jump_start, jump_start_frames, jump_start_period: IL arms, after policy evaluation: a
            gradual hand-off (Jump-Start RL, Uchendu et al. 2023; not in the paper: 0, the
            hand-off at once). P, greedy, drives the first ``jump_start`` decisions of each
            episode, and that horizon shrinks linearly to 0 over ``jump_start_frames`` frames
            (0: it stays). With ``jump_start_period`` = n > 0 it is the first ``jump_start``
            of every n decisions of an episode: a good P's episodes do not end (no restart
            in a run), so the episode's start alone would hand over nothing. The transitions
            go to the memory as any other; the safety module still acts.
        demo_share: IL arms, after policy evaluation: DQfD's demonstrations kept (Hester et
            al. 2018; not in the paper: 0). P's policy-evaluation transitions stay in a memory
            of their own, and this share of every minibatch is drawn from it, with the
            margin (``pe_margin``) on them, averaged over the whole minibatch.
        anchor_tau, anchor_beta: IL arms, after policy evaluation: P as an anchor for Q's
            greedy step, in acting and in the TD target's argmax (not in the paper; 0 and 0,
            the default, are the paper): only keys with ``P(a|s) >= anchor_tau * max P``
            (discrete BCQ), scored ``Q(s, a) + anchor_beta * log P(a|s)``
            (:mod:`~steer_torchrl.rl.anchor`). Epsilon still explores all keys.
        anchor_anneal: the anchor's factor (1, the default: fixed weights): at each greedy
            evaluation after the hand-off, both weights are multiplied by it where Q's
            evaluation R is at least P's on the same starts, and go back one step where it
            is below (:func:`~steer_torchrl.rl.anchor.anneal_anchor`). Needs ``eval_every``.
        n_step: n-step returns (DQfD's, Rainbow's; not in the paper: 1, its one-step
            target): ``sum_{m<n} gamma^m R(s_{t+m}) + gamma^n Q~(s_{t+n}, a')``, shorter where
            the episode ends first (:class:`~steer_torchrl.rl.replay.FeaturePairs`). The
            fast path's memory only (``frozen_layers`` > 0), and not with
            ``restart=penalty``, which rewrites a one-step reward.
        frames_per_batch: collector batch; every other frame count must be a multiple.
        checkpoint_frames: frames between checkpoints (and at every epoch's end).
        safety_threshold: overrides ``safety.pt``'s threshold. safety_hold: decisions P keeps
            driving after S recovers (0: the paper's equation).
        takeover_cost: the safety arms: the key that hands the car to the safety module (Q
            drove s_t, S takes over in s_{t+1}) costs this much, ``R(s_t) - takeover_cost``
            (Saunders et al. 2018's penalty on a blocked action; not in the paper: 0, the
            default). Only what Q learns from changes: the metrics' ``avg_reward`` stays R's.
        q_dropout: Q's dropout (see the module docstring). init_bound: IL head U[-b, b] (1e-3).
        restart: how a restart (RestartDetector: stuck, wrong way) enters the TD target (the
            paper does not say): ``truncate`` (default) ends the episode without terminating
            it, the target bootstraps from s'; ``terminal`` terminates it, the target is r
            alone; ``penalty`` terminates it with the target r + gamma * (-1 / (1 - gamma)), as
            if the car then stood in the worst state (R = -1) for ever. Under a learned reward
            that is mostly negative, ``terminal`` pays the agent to end episodes (ending one
            is worth ~+4 at gamma 0.9 against driving on at R ~ -0.4).
        env: the game and transforms (paper: Black Cat County, our ``county``).
        collector: who steps the env (:mod:`steer_torchrl.rl.collectors`: in-process, worker
            processes or Ray actors); the learner here is the only writer of checkpoints.
        seed: seeds Q's init, exploration, sampling and the game. threads: torch threads
            (1: the loop is many small ops, which extra threads slow down; 0 = torch's default).
        channels_last: Q's convolutions in NHWC (same values to ~1e-6; oneDNN's kernels for
            so few channels prefer it: faster updates, ``tools/bench_train.py``). Off
            for the networks sent to Ray actors, whose weight transfer needs contiguous
            tensors.
        compile: ``torch.compile`` the decision's network pass (:class:`SafeAgent`): S + Q at
            batch 1 faster than eager, the same keys, after some seconds of compiling in
            each process that acts (off by default: the quickstart's arms are too short to
            repay it; ``tools/bench_decision.py``).
        conv_dtype: ``"auto"`` (default), ``"float32"`` or ``"bfloat16"`` (mixed precision,
            like AMP): the convolutions of Q, R, S and P run in bfloat16
            (``CNNConfig.conv_dtype``; weights, FC layers, Q's values and the loss stay
            float32; the networks turn their uint8 input into bf16). It pays only on a CPU with bf16 units (AMX or
            AVX512-BF16) and is several times slower elsewhere, so ``auto`` picks it only where
            the CPU has them and a probe measures it faster
            (:func:`~steer_torchrl.models.precision.resolve_conv_dtype`); the field holds the
            resolved choice. Values move by ~1e-3, so keys pressed at near-ties may differ
            from float32's.
        frozen_layers: stage 5's fast path (not in the paper): Q's first this many conv
            blocks (conv + ReLU + pool, 0-4) stay fixed after the hand-off (in the IL arms
            they are P's; in the random arms Q's own random initialisation). The fixed part
            runs once per observation, on the acting side, fused with S's convolutions
            (:class:`SafeAgent`'s ``trunk_layers``); the replay memory stores its output, the
            ``features``, instead of the screens (:class:`~steer_torchrl.rl.replay.FeatureReplay`),
            and the learner runs only the rest of Q, on s and s'. 0 (default, the paper):
            all of Q learns after policy evaluation. Policy evaluation freezes what it always did.
        feature_dtype: how the memory stores the features (``frozen_layers`` > 0):
            ``float16`` (default; Q's values within ~1e-3 of float32's), ``bfloat16``,
            ``float32``.
        eval_every: frames between greedy evaluations (:mod:`~steer_torchrl.rl.evaluate`:
            epsilon 0, no learning, the arm's safety module, fixed starts; ``eval.csv``, the
            logger, ``q_best.pt`` by evaluation R); 0: none. A multiple of frames_per_batch.
        eval_runs, eval_seconds: runs and game seconds of each evaluation (2 x 100 s: 2000
            decisions).
        eval_p_decisions: P's own evaluation, once per run (``p_eval.json``), greedy and
            with ``epsilon``: at least this many decisions, for a useful interval on its
            accident rate.
        hooks: more code in the loop (:mod:`~steer_torchrl.rl.hooks`), each a
            Hydra-instantiable mapping ``{"_target_": "my_pkg.MyHook", ...kwargs}``.
        device: where Q learns, R scores the collected batches and the policy acts
            (:mod:`steer_torchrl.devices`: ``auto`` is the GPU where there is one). The envs
            and the replay memory stay on the CPU; each sampled batch moves to the device.
    """

    arm: str = "il_safety"
    frames: int = ranged(3_500_000, gt=0, what="frames to collect")
    epoch_frames: int = ranged(15_000, ge=1, what="frames per metrics row")
    gamma: float = ranged(0.9, ge=0.0, lt=1.0, what="the discount")
    epsilon: float = ranged(0.05, ge=0.0, le=1.0, what="the exploration probability")
    memory_frames: int = ranged(5000, ge=1, what="the replay memory's frames")
    target_update_interval: int = ranged(1000, ge=1, what="updates between target syncs")
    batch_size: int = ranged(32, ge=1, what="the minibatch")
    lr: float = ranged(1e-4, ge=0.0, what="Adam's step (0: Q stays as it starts)")
    utd: float = ranged(0.25, ge=0.0, what="updates per frame")
    learning_starts: int = ranged(500, ge=0, what="frames before the first update")
    policy_eval_frames: int = ranged(5000, ge=0, what="policy evaluation's frames")
    pe_margin: float = ranged(0.8, ge=0.0, what="the margin")
    pe_target: str = "max"
    pe_utd: float | None = ranged(
        None, ge=0.0, also=(None,), what="updates per frame in policy evaluation (None: utd)"
    )
    pe_epsilon: float = ranged(0.0, ge=0.0, le=1.0, what="P's exploration in policy evaluation")
    init_value: float | None = ranged(
        None, ge=-1e3, le=1e3, also=(None,), what="every key's initial value"
    )
    jump_start: int = ranged(0, ge=0, what="decisions P drives at each episode's start")
    jump_start_frames: int = ranged(0, ge=0, what="frames over which the jump start shrinks")
    jump_start_period: int = ranged(0, ge=0, what="decisions per jump start (0: episodes)")
    demo_share: float = ranged(0.0, ge=0.0, lt=1.0, what="the minibatch's share of P's transitions")
    anchor_tau: float = ranged(0.0, ge=0.0, le=1.0, what="the anchor's share of P's best key")
    anchor_beta: float = ranged(0.0, ge=0.0, what="the weight of log P")
    anchor_anneal: float = ranged(
        1.0, gt=0.0, le=1.0, what="the anchor's factor per held evaluation"
    )
    n_step: int = ranged(1, ge=1, what="the return's steps")
    frames_per_batch: int = ranged(50, ge=1, what="the collector's batch")
    checkpoint_frames: int = ranged(5000, ge=1, what="frames between checkpoints")
    # S is a tanh, in [-1, 1]; -inf turns takeovers off, inf makes P drive throughout.
    safety_threshold: float | None = ranged(
        None, ge=-1.0, le=1.0, also=(None, *INFINITIES), what="the safety threshold"
    )
    safety_hold: int = ranged(0, ge=0, what="decisions P holds")
    takeover_cost: float = ranged(0.0, ge=0.0, what="the cost of a takeover state")
    q_dropout: float = ranged(0.0, ge=0.0, lt=1.0, what="Q's dropout")
    init_bound: float = ranged(1e-3, ge=0.0, what="the IL head's init bound")
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    seed: int = 0
    threads: int = ranged(1, ge=0, what="torch threads (0: torch's default)")
    channels_last: bool = True
    compile: bool = False
    conv_dtype: str = "auto"
    restart: str = "truncate"
    device: str = "auto"
    frozen_layers: int = ranged(0, ge=0, le=4, what="conv blocks kept fixed")
    feature_dtype: str = "float16"
    eval_every: int = ranged(0, ge=0, what="frames between evaluations (0: none)")
    eval_runs: int = ranged(2, ge=1, what="runs per evaluation")
    eval_seconds: float = ranged(100.0, gt=0.0, what="game seconds per evaluation run")
    eval_p_decisions: int = ranged(10_000, ge=1, what="P's evaluation decisions")
    hooks: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        # First, so that a value out of range is named as such, not as a divisibility error.
        check_ranges(self, "rl.")
        if self.arm not in ARMS:
            raise ValueError(f"arm must be one of {list(ARMS)}, got {self.arm!r}")
        check_device(self.device)
        check_hook_specs(self.hooks)  # at load: a wrong class path is not found at stage 5
        if self.pe_target not in ("max", "sarsa", "expected"):
            raise ValueError(f"rl.pe_target must be max, sarsa or expected, got {self.pe_target!r}")
        if self.feature_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(
                f"rl.feature_dtype must be float16, bfloat16 or float32, got {self.feature_dtype!r}"
            )
        if self.restart not in RESTART_MODES:
            raise ValueError(f"rl.restart must be one of {RESTART_MODES}, got {self.restart!r}")
        if self.anchor_anneal < 1 and not self.eval_every:
            raise ValueError(
                f"rl.anchor_anneal={self.anchor_anneal} follows the greedy evaluations: set "
                "rl.eval_every (frames between them), or rl.anchor_anneal=1"
            )
        if self.n_step > 1 and not self.frozen_layers:
            raise ValueError(
                f"rl.n_step={self.n_step} needs the fast path's memory: set rl.frozen_layers "
                "(4: all of Q's conv blocks), or rl.n_step=1"
            )
        if self.n_step > 1 and self.restart == "penalty":
            raise ValueError(
                "rl.restart=penalty rewrites a one-step reward: use rl.restart=truncate or "
                f"terminal with rl.n_step={self.n_step}, or rl.n_step=1"
            )
        # "auto": bf16 only where this CPU has bf16 units and a probe measures it faster
        # (cached per machine); the resolved choice is what the stage runs and records.
        if self.conv_dtype not in ("auto", *CONV_DTYPES):
            raise ValueError(
                f"conv_dtype must be one of {['auto', *sorted(CONV_DTYPES)]}, got {self.conv_dtype!r}"
            )
        self.conv_dtype = resolve_conv_dtype(self.conv_dtype)
        if self.pe_utd is None:
            self.pe_utd = self.utd
        for name in ("frames", "epoch_frames", "checkpoint_frames", "policy_eval_frames",
                     "eval_every"):  # fmt: skip
            if getattr(self, name) % self.frames_per_batch:
                raise ValueError(
                    f"{name}={getattr(self, name)} is not a multiple of frames_per_batch="
                    f"{self.frames_per_batch}; pick values the collector's batches divide"
                )

    @property
    def il_init(self) -> bool:
        """Q starts from P (and P drives first, for policy evaluation)."""
        return ARMS[self.arm].init == "policy"

    @property
    def anchor(self) -> tuple[float, float]:
        """``(tau, beta)`` of P's anchor on Q's greedy step: the IL arms' only (a random
        arm's Q learns without P's policy, by definition)."""
        return (self.anchor_tau, self.anchor_beta) if self.il_init else (0.0, 0.0)

    @property
    def anchoring(self) -> bool:
        """P anchors Q's greedy step in this arm."""
        return self.anchor != (0.0, 0.0)

    def jump_horizon_at(self, frames: int) -> int:
        """The jump start's horizon after ``frames`` frames (``rl.jump_start``): the IL arms'
        only, after policy evaluation, shrinking linearly to 0 over ``jump_start_frames``.

        Examples:
            >>> cfg = RLConfig(arm="il", policy_eval_frames=1000, jump_start=40,
            ...                jump_start_frames=2000)
            >>> [cfg.jump_horizon_at(f) for f in (500, 1000, 2000, 3000, 5000)]
            [0, 40, 20, 0, 0]
        """
        if not self.il_init or frames < self.policy_eval_frames or not self.jump_start:
            return 0
        if not self.jump_start_frames:
            return self.jump_start
        left = 1.0 - (frames - self.policy_eval_frames) / self.jump_start_frames
        return max(0, round(self.jump_start * left))

    @property
    def uses_safety(self) -> bool:
        """The safety module drives beside Q."""
        return ARMS[self.arm].safety
