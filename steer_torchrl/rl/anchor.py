"""P as an anchor for Q's greedy step (``rl.anchor_tau``, ``rl.anchor_beta``; not in the paper).

After the hand-off the paper's Q picks ``argmax_a Q(s, a)`` over all three keys, where Q's
values for the keys P rarely pressed come from few transitions. Two standard constraints keep
the step near P, in acting and in the TD target's ``argmax`` alike:

* discrete BCQ (Fujimoto, Conti, Ghavamzadeh & Pineau 2019, "Benchmarking batch deep RL
  algorithms"): only keys with ``P(a|s) >= tau * max_a' P(a'|s)`` are candidates (tau = 1:
  P's key; tau = 0: all keys, the paper);
* a KL-style bonus: ``Q(s, a) + beta * log P(a|s)`` (beta = 0: the paper).

Both are one additive offset on Q's values (``-inf`` on excluded keys, ``beta * log P``
elsewhere): :func:`anchor_offset`. The agent adds it before its greedy key
(:class:`~steer_torchrl.rl.SafeAgent`); the loss adds the offset at s' (the sample's
:data:`ANCHOR_KEY`) before double DQN's online argmax
(:class:`~steer_torchrl.rl.loss.CachedTargetDQNLoss`); the target network's value of that key
is unchanged. Exploration (epsilon) still picks among all keys.

``rl.anchor_anneal`` (< 1) loosens the anchor while Q holds P's level, as the hand-off
literature does with its guide (Jump-Start RL's curriculum, Uchendu et al. 2023): at each
greedy evaluation after the hand-off, both weights are multiplied by the factor where Q's
evaluation R (the learned reward: the agent never sees truth) is at least P's on the same
starts, and go back one step, never past the recipe's, where it is below
(:func:`anneal_anchor`). The anchor in force is recorded in ``eval.csv`` and in ``q.pt``'s
and ``q_best.pt``'s metrics, from which the deployed agent takes it (:func:`anchor_of`).
"""

from __future__ import annotations

import torch

__all__ = ["ANCHOR_KEY", "anchor_of", "anchor_offset", "anneal_anchor"]

#: A sample's anchor offset at s' (``[B, 3]``): added to the online Q(s', .) before the argmax.
ANCHOR_KEY = ("next", "anchor_offset")


def anchor_offset(p_logits: torch.Tensor, tau: float, beta: float) -> torch.Tensor:
    """The offset to add to Q's values before the greedy key: ``-inf`` where
    ``P(a|s) < tau * max P``, plus ``beta * log P(a|s)``.

    Examples:
        >>> import torch
        >>> logits = torch.tensor([[2.0, 0.0, -3.0]])  # P: 0.87, 0.12, 0.01
        >>> anchor_offset(logits, 0.1, 0.0)  # keys under a tenth of P's best are out
        tensor([[0., 0., -inf]])
        >>> q = torch.tensor([[0.0, 0.5, 0.9]])
        >>> (q + anchor_offset(logits, 0.1, 0.0)).argmax(-1)  # the best key P would consider
        tensor([1])
        >>> (q + anchor_offset(logits, 0.0, 1.0)).argmax(-1)  # Q + log P
        tensor([0])
    """
    log_p = torch.log_softmax(p_logits.float(), -1)
    offset = beta * log_p if beta else torch.zeros_like(log_p)
    if tau > 0:
        out = log_p < log_p.max(-1, keepdim=True).values + torch.log(torch.tensor(tau))
        offset = offset.masked_fill(out, -torch.inf)
    return offset


def anneal_anchor(scale: float, q_reward: float, p_reward: float, factor: float) -> float:
    """The anchor's next scale (its weights are the recipe's times this) after a greedy
    evaluation: ``scale * factor`` where Q's evaluation R holds P's (``q_reward >=
    p_reward``), else one step back, at most 1 (the recipe's weights).

    Examples:
        >>> anneal_anchor(1.0, 0.4, 0.3, 0.5)  # Q holds P's level: looser
        0.5
        >>> anneal_anchor(0.25, 0.2, 0.3, 0.5)  # below P's: one step back
        0.5
        >>> anneal_anchor(1.0, 0.2, 0.3, 0.5)  # never past the recipe's weights
        1.0
    """
    return scale * factor if q_reward >= p_reward else min(1.0, scale / factor)


def anchor_of(metrics: dict, default: tuple[float, float]) -> tuple[float, float]:
    """``(tau, beta)`` of the anchor a saved Q acted with last: its artifact's metrics
    (``q.pt``'s, ``q_best.pt``'s; ``rl.anchor_anneal`` changes it during a run), else
    ``default`` (the recipe's, where the artifact predates the record).

    Examples:
        >>> anchor_of({"anchor_tau": 0.0, "anchor_beta": 0.75}, (0.0, 3.0))
        (0.0, 0.75)
        >>> anchor_of({}, (0.0, 3.0))
        (0.0, 3.0)
    """
    if "anchor_tau" not in metrics or "anchor_beta" not in metrics:
        return default
    return (float(metrics["anchor_tau"]), float(metrics["anchor_beta"]))
