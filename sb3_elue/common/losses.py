"""
The SAC-v1 losses and targets of ELUE's paper section 3.2, one function per equation (docs/algorithm.md); PEARL uses
them with beta = 1 and no bottleneck term. And the KL of a diagonal Gaussian to the prior N(0, I), of both encoders.
"""

from collections.abc import Sequence

import torch as th
from torch.nn import functional as F


def bottleneck_penalty(log_prob_w: th.Tensor | None, beta: float) -> th.Tensor | float:
    """beta * E[log p(w | s, b)]: the information-bottleneck term with q(w | s) uniform (0 without a bottleneck)."""
    if log_prob_w is None:
        return 0.0
    return beta * log_prob_w.mean()


def actor_loss(log_prob: th.Tensor, min_q: th.Tensor, beta: float) -> th.Tensor:
    """Eq. (actor_loss): E[beta log pi(w | s, b) - Q(s, b, a)]."""
    return (beta * log_prob - min_q).mean()


def q_target(rewards: th.Tensor, dones: th.Tensor, next_v: th.Tensor, gamma: float) -> th.Tensor:
    """Eq. (Q_hat): r + gamma V_target(s', b'), cut at true terminations."""
    return rewards + gamma * (1.0 - dones) * next_v


def v_target(min_q: th.Tensor, log_prob: th.Tensor, beta: float) -> th.Tensor:
    """Eq. (V_hat): E[Q(s, b, a) - beta log pi(w | s, b)]."""
    return min_q - beta * log_prob


def q_critic_loss(
    q_values: th.Tensor, target: th.Tensor, log_probs_w: th.Tensor | Sequence[None] | None, beta: float
) -> th.Tensor:
    """
    Eq. (Q_critic_loss) for each Q network, plus each one's own bottleneck term, summed over the networks.

    :param q_values: every Q network's values [n_critics, B, 1]
    :param target: Q_hat [B, 1]
    :param log_probs_w: each network's log p(w) [n_critics, B, 1] (None, or Nones, without a bottleneck)
    """
    # sum_j mean_B (Q_j - Q_hat)^2 is n_critics times the mean over all rows: one reduction for all networks
    n_critics = q_values.shape[0]
    loss = n_critics * (q_values - target).square().mean()
    if isinstance(log_probs_w, th.Tensor):
        loss = loss + (n_critics * beta) * log_probs_w.mean()
    return loss


def v_critic_loss(v_value: th.Tensor, target: th.Tensor, log_prob_w: th.Tensor | None, beta: float) -> th.Tensor:
    """Eq. (V_critic_loss), plus V's bottleneck term."""
    return F.mse_loss(v_value, target) + bottleneck_penalty(log_prob_w, beta)


def kl_to_standard_normal(mu: th.Tensor, sigma: th.Tensor) -> th.Tensor:
    """KL(N(mu, sigma^2) || N(0, I)), summed over the last axis."""
    return (0.5 * (mu**2 + sigma**2 - 1.0) - th.log(sigma)).sum(dim=-1)


def gaussian_l2_penalty(gaussian: th.Tensor, coef: float) -> th.Tensor:
    """
    coef * (E[mean^2] + E[log_std^2]) of the action Gaussian before tanh (the L2 terms of the authors' actor loss,
    ``policy_mean_reg_weight`` and ``policy_std_reg_weight``, both 1e-3 there).

    :param gaussian: the mean and log-std side by side [B, 2 * action_dim]
    """
    mean, log_std = gaussian.chunk(2, dim=-1)
    return coef * (mean.square().mean() + log_std.square().mean())
