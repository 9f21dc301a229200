"""The correcting instructor: the agent drives, the instructor says which key it would press.

DAgger (Ross, Gordon & Bagnell 2011) against the covariate shift of behavioural cloning: a
policy trained on the instructor's own drives meets, when it drives itself, states the
instructor never visited (drifting off the line, heading out), and nobody showed it how to
come back. So let the learner drive, and have the instructor label each state it visits
with the key *it* would press there, as a person watching the agent and pressing what they
would press. Aggregated with the demonstrations, those corrections retrain the policy.

Each decision the instructor (a :class:`ScriptedDriver` reading truth, without its lapses
and key noise) picks its key; the learner picks its own; with probability ``beta`` the
instructor's key is executed, otherwise the learner's (Ross et al.'s mixture
``beta * pi_star + (1 - beta) * pi_hat``). ``action`` is the executed key, what the game
gets; ``instructor_action`` is the instructor's, the demonstration to record.

With ``lapses``, the executed key is now and then a lapse instead: one random steering key held
for ``lapse_len`` decisions, while the instructor goes on labelling every state. A good learner rarely leaves its line by itself,
so its corrections rarely show a recovery; injecting the disturbance into the executed keys and
keeping the instructor's labels puts the recoveries into the data (DART, Laskey et al. 2017,
which injects noise into the supervisor's demonstrations for the same reason).

Examples:
    >>> import torch
    >>> from steer_torchrl.envs import make_env
    >>> from steer_torchrl.instructors import Corrector
    >>> env = make_env()
    >>> def always_left(td):
    ...     return td.set("action", torch.nn.functional.one_hot(torch.tensor(1), 3))
    >>> rollout = env.rollout(20, Corrector(env, always_left, seed=0))
    >>> rollout["action"].argmax(-1).unique().tolist()  # the learner's key is executed
    [1]
    >>> rollout["instructor_action"].shape
    torch.Size([20, 3])
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from steer_torchrl.game.dynamics import STEER_LEFT, STEER_NONE, STEER_RIGHT
from steer_torchrl.instructors.scripted import DriverConfig, ScriptedDriver

__all__ = ["Corrector"]


class Corrector:
    """Let ``policy`` drive (mixed with the instructor at ``beta``); label with the instructor.

    Args:
        env: the env being driven (the instructor's geometry and key dynamics).
        policy: the learner, a callable ``td -> td`` writing a one-hot ``action`` from
            ``observation`` (e.g. ``make_policy_module(P)``: greedy, as it is evaluated).
        beta: probability per decision that the instructor's key is executed instead.
        config: the instructor's driving (default :class:`DriverConfig`'s). Give it no lapses
            and no key noise: a correction is the key the instructor means to press
            (:func:`steer_torchrl.session.make_instructor` gives the demonstrator's line).
        seed: seeds the instructor and the mixture.
        lapses: probability per decision that a lapse begins (0: none).
        lapse_len: (min, max) decisions of a lapse.

    Writes ``action`` (executed, one-hot), ``instructor_action`` (one-hot) and
    ``instructor_drove`` (bool: the executed key is the instructor's by the mixture). A lapse's
    decisions are neither the learner's nor the instructor's; ``lapsed`` counts them.
    """

    needs_observation = True  # the learner reads the network input
    name = "Corrector"

    def __init__(
        self,
        env,
        policy,
        beta: float = 0.0,
        config: DriverConfig | None = None,
        seed: int = 0,
        lapses: float = 0.0,
        lapse_len: tuple[int, int] = (3, 8),
    ) -> None:
        for name, value in (("beta", beta), ("lapses", lapses)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a probability, got {value}")
        self.policy, self.beta, self.lapses, self.lapse_len = policy, beta, lapses, lapse_len
        self.instructor = ScriptedDriver(env, config or DriverConfig(), seed=seed)
        self.rng = np.random.default_rng(seed + 3)
        self.decisions = self.disagreements = self.lapsed = 0
        self._lapse, self._lapse_key = 0, STEER_NONE

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The instructor reads the state first (its own reset on is_init included) ...
        key = int(self.instructor(tensordict).get("action").argmax())
        # ... then the learner overwrites ``action`` with its own key.
        tensordict = self.policy(tensordict)
        action = tensordict.get("action")
        drove = self.beta > 0 and self.rng.random() < self.beta
        mine = torch.nn.functional.one_hot(torch.tensor(key), 3).to(action.dtype)
        if drove:
            tensordict.set("action", mine)
        if tensordict.get("is_init", torch.zeros(1, dtype=torch.bool)).any():
            self._lapse = 0
        if not self._lapse and self.lapses and self.rng.random() < self.lapses:
            lo, hi = self.lapse_len
            self._lapse = int(self.rng.integers(lo, hi + 1))
            self._lapse_key = int(self.rng.choice([STEER_LEFT, STEER_RIGHT]))
        if self._lapse:
            self._lapse -= 1
            self.lapsed += 1
            drove = False
            key_held = torch.nn.functional.one_hot(torch.tensor(self._lapse_key), 3)
            action = key_held.to(action.dtype)
            tensordict.set("action", action)
        self.decisions += 1
        self.disagreements += int(int(action.argmax()) != key)
        tensordict.set("instructor_action", mine)
        tensordict.set("instructor_drove", torch.tensor(drove))
        return tensordict
