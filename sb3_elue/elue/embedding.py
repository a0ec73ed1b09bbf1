"""Embedding (paper section 3.1): reward and next-state decoders and the embedding loss (eq. embed_loss)."""

import math
from typing import Any, Literal, NamedTuple, cast

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_elue.common.losses import kl_to_standard_normal
from sb3_elue.common.networks import mlp_forward
from sb3_elue.elue.belief import SetEncoder
from sb3_elue.envs.meta_env import split_transition

LOG_STD_MIN, LOG_STD_MAX = -6.0, 2.0  # deterministic dynamics would otherwise drive log p to +inf


def gaussian_log_prob(x: th.Tensor, mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """log N(x; mean, exp(log_std)^2), summed over the last axis."""
    return (-0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=-1)


class GaussianDecoder(nn.Module):
    """
    A Gaussian p(y | x) with mean and log-std from one MLP.

    :param input_dim: size of x
    :param output_dim: size of y
    :param net_arch: hidden layers
    :param activation_fn: activation
    """

    def __init__(self, input_dim: int, output_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        self.net = nn.Sequential(*create_mlp(input_dim, 2 * output_dim, net_arch, activation_fn))

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = mlp_forward(self.net, x).float().chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class EmbeddingModel(nn.Module):
    """
    The embedding parameters phi: the set encoder and the two decoders p(r | s, a, s', z) and p(s' | s, a, z).
    The next-state decoder predicts s' as s plus a learned offset (the mean), a parameterisation choice.

    :param obs_dim: state size
    :param action_dim: action size
    :param encoder: the set encoder
    :param decoder_arch: hidden layers of each decoder
    :param activation_fn: activation
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        encoder: SetEncoder,
        decoder_arch: list[int],
        activation_fn: type[nn.Module],
    ):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.encoder = encoder
        latent = encoder.latent_dim
        self.reward_decoder = GaussianDecoder(2 * obs_dim + action_dim + latent, 1, decoder_arch, activation_fn)
        self.state_decoder = GaussianDecoder(obs_dim + action_dim + latent, obs_dim, decoder_arch, activation_fn)

    def log_likelihood(self, transitions: th.Tensor, z: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """log p(r | s, a, s', z) and log p(s' | s, a, z) of each transition [..., transition_dim] given z [..., latent]."""
        # split_transition slices tensors as it slices arrays (it is typed for arrays)
        s, action, r, s_next = cast(Any, split_transition)(transitions, self.obs_dim, self.action_dim)
        r_mean, r_log_std = self.reward_decoder(th.cat([s, action, s_next, z], dim=-1))
        s_offset, s_log_std = self.state_decoder(th.cat([s, action, z], dim=-1))
        return gaussian_log_prob(r.unsqueeze(-1), r_mean, r_log_std), gaussian_log_prob(s_next, s + s_offset, s_log_std)


class EmbeddingLoss(NamedTuple):
    loss: th.Tensor
    reward_nll: th.Tensor
    state_nll: th.Tensor
    kl: th.Tensor


EmbeddingReduction = Literal["sum", "mean"]
EMBEDDING_REDUCTIONS = ("sum", "mean")
EmbeddingTarget = Literal["context", "held_out"]
EMBEDDING_TARGETS = ("context", "held_out")


def embedding_loss(
    model: EmbeddingModel,
    context: th.Tensor,
    mask: th.Tensor,
    kl_weight: float,
    reduction: EmbeddingReduction = "sum",
    targets: th.Tensor | None = None,
) -> EmbeddingLoss:
    """
    Eq. (embed_loss): E_i[-E_{q(z|c^i)}[sum_{c in c^i} log p(r, s' | s, a, z)] + kl_weight * KL(q(z|c^i) || N(0, I))],
    with one reparameterised z per task.

    :param model: encoder and decoders
    :param context: transitions of each task [tasks, k_max, transition_dim]
    :param mask: 1 for the k_i transitions of task i's context [tasks, k_max, 1]
    :param kl_weight: weight of the KL term (1 in the paper's equation)
    :param reduction: ``"sum"`` (the paper's equation: log-likelihoods summed over the k transitions and over the state
        dimensions, KL summed over the latent dimensions) or ``"mean"`` (the authors' code: reward NLL per transition,
        state NLL per transition and dimension, KL per latent dimension)
    :param targets: the transitions decoded, [tasks, k_max, transition_dim], the rows of ``mask`` (default: the context
        itself, as in the paper; other transitions of the same tasks make z carry what the task's transitions share
        rather than what this context holds)
    """
    rows = mask.squeeze(-1) > 0  # encode and decode only k_i transitions per task
    context_rows = context[rows]
    target_rows = None if targets is None else targets[rows]
    return embedding_loss_of_rows(
        model, context_rows, rows.nonzero()[:, 0], mask.sum(dim=1), kl_weight, reduction, target_rows
    )


def embedding_loss_of_rows(
    model: EmbeddingModel,
    context: th.Tensor,
    task_of_row: th.Tensor,
    count: th.Tensor,
    kl_weight: float,
    reduction: EmbeddingReduction = "sum",
    targets: th.Tensor | None = None,
    noise: th.Tensor | None = None,
) -> EmbeddingLoss:
    """
    :func:`embedding_loss` on contexts given as flat rows (what meta-training samples: no padding to k_max).

    :param context: the transitions of every context, task after task [rows, transition_dim]
    :param task_of_row: the task of each row [rows]
    :param count: k_i, transitions in task i's context [tasks, 1] (each >= 1)
    :param targets: the transitions decoded, one per context row [rows, transition_dim] (default: ``context``)
    :param noise: the standard normal noise of z [tasks, latent] (default: drawn here); drawn by the caller under
        ``torch.compile``, whose random numbers are not eager torch's
    """
    if reduction not in EMBEDDING_REDUCTIONS:
        raise ValueError(f"reduction must be one of {EMBEDDING_REDUCTIONS}, got {reduction!r}.")
    n_tasks = count.shape[0]
    mu, sigma = model.encoder.posterior(model.encoder.feature_sums(context, task_of_row, n_tasks), count)
    z = mu + sigma * (th.randn_like(mu) if noise is None else noise)
    log_p_r, log_p_s = model.log_likelihood(context if targets is None else targets, z[task_of_row])
    kl_per_task = kl_to_standard_normal(mu, sigma)
    if reduction == "sum":
        # the mean over tasks of per-task sums is the total over rows / tasks
        reward_nll = -log_p_r.sum() / n_tasks
        state_nll = -log_p_s.sum() / n_tasks
        kl = kl_per_task.mean()
    else:
        reward_nll = -log_p_r.mean()
        state_nll = -log_p_s.mean() / model.obs_dim
        kl = kl_per_task.mean() / model.encoder.latent_dim
    return EmbeddingLoss(reward_nll + state_nll + kl_weight * kl, reward_nll, state_nll, kl)
