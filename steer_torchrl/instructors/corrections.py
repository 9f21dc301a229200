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

    Writes ``action`` (executed, one-hot), ``instructor_action`` (one-hot) and
    ``instructor_drove`` (bool: the executed key is the instructor's by the mixture).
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
    ) -> None:
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta is a probability, got {beta}")
        self.policy, self.beta = policy, beta
        self.instructor = ScriptedDriver(env, config or DriverConfig(), seed=seed)
        self.rng = np.random.default_rng(seed + 3)
        self.decisions = self.disagreements = 0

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
        self.decisions += 1
        self.disagreements += int(int(action.argmax()) != key)
        tensordict.set("instructor_action", mine)
        tensordict.set("instructor_drove", torch.tensor(drove))
        return tensordict
