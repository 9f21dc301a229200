"""Stage 5's env: the game's live env, the network input, and the restart mode."""

from __future__ import annotations

import dataclasses

from torch import nn
from torchrl.envs import ExcludeTransform, InitTracker, TransformedEnv

from steer_torchrl.envs import make_env
from steer_torchrl.transforms import LearnedReward, RestartDetector, SafetyArbiter

__all__ = ["make_rl_env"]


def make_rl_env(
    cfg,
    reward_net: nn.Module | None = None,
    safety_net: nn.Module | None = None,
    safe_policy: nn.Module | None = None,
    threshold: float = 0.0,
    keep_pixels: bool = False,
) -> TransformedEnv:
    """``make_env`` + the network input (+ LearnedReward, + SafetyArbiter), screen dropped
    (``keep_pixels``: kept, e.g. for a video).

    The RL stage itself calls it with no networks: its driver takes the safety decision
    (:class:`SafeAgent`) and R(s) is computed batched on the learner side, where it costs a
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
