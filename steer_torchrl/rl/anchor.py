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
"""

from __future__ import annotations

import torch

__all__ = ["ANCHOR_KEY", "anchor_offset"]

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
