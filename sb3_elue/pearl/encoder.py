"""PEARL's product-of-Gaussians context encoder q_phi(z | c_1..N) and the running posterior state built on it."""

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_elue.common.gaussian_product import factor_natural_parameters, product_posterior
from sb3_elue.envs.meta_env import NEW_TASK_KEY, TRANSITION_KEY

# Running sums per env: precisions sum_i 1/sigma_i^2, precision-weighted means sum_i mu_i/sigma_i^2 [n, latent],
# the number of transitions [n, 1] and the z held within the episode [n, latent].
PosteriorState = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class ProductOfGaussiansEncoder(nn.Module):
    """
    PEARL's permutation-invariant encoder (Rakelly et al. 2019, eq. 2 and 3): an MLP maps each transition c_i to a
    Gaussian factor Psi(z | c_i) = N(mu_i, sigma_i^2) and q(z | c_1..N) is proportional to their product, the
    Gaussian with precision sum_i 1/sigma_i^2 and mean sum_i (mu_i/sigma_i^2) / sum_i (1/sigma_i^2). As in PEARL's
    code the prior is not a factor of the product: it is the posterior of an empty context only. Online the
    posterior costs O(1) per step: a transition adds its two natural parameters to running sums.

    :param transition_dim: length of a flattened transition c = (s, a, r, s')
    :param latent_dim: dimension of the task variable z
    :param net_arch: hidden layers of the MLP
    :param activation_fn: activation
    """

    def __init__(self, transition_dim: int, latent_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU):
        super().__init__()
        self.latent_dim = latent_dim
        self.net = nn.Sequential(*create_mlp(transition_dim, 2 * latent_dim, net_arch, activation_fn))
        self.optimizer: th.optim.Optimizer

    def natural_parameters(self, transitions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Precision 1/sigma_i^2 and precision-weighted mean mu_i/sigma_i^2 of each transition's factor, the terms of
        the product's sums (sigma_i^2 = softplus of the MLP's second half, as PEARL).

        :param transitions: transitions on the last axis [..., transition_dim]
        :return: two tensors [..., latent_dim]
        """
        return factor_natural_parameters(*self.net(transitions).chunk(2, dim=-1))

    def posterior(self, precision_sum: th.Tensor, weighted_sum: th.Tensor, count: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Mean and variance of q(z | c) from the sums over the context; the prior N(0, I) when the context is empty.

        :param precision_sum: sum of the factors' precisions [..., latent_dim]
        :param weighted_sum: sum of the factors' precision-weighted means [..., latent_dim]
        :param count: number of transitions in the context [..., 1]
        """
        return product_posterior(precision_sum, weighted_sum, count)

    def context_posterior(self, context: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        q(z | c) of each task's context (PEARL's infer_posterior with the product of Gaussians).

        :param context: transitions [tasks, k, transition_dim], k >= 1
        :return: mean and variance [tasks, latent_dim]
        """
        precision, weighted = self.natural_parameters(context)
        count = th.full((context.shape[0], 1), float(context.shape[1]), device=context.device)
        return self.posterior(precision.sum(dim=1), weighted.sum(dim=1), count)


def sample_z(mean: th.Tensor, variance: th.Tensor) -> th.Tensor:
    """z ~ N(mean, variance), reparameterised (gradients reach the encoder through mean and variance)."""
    return mean + variance.sqrt() * th.randn_like(mean)


def update_posterior_state(
    encoder: ProductOfGaussiansEncoder,
    observation: dict[str, th.Tensor],
    state: PosteriorState | tuple[th.Tensor, ...] | None,
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    Fold ``observation["transition"]`` into the running sums (the one place where the online posterior changes);
    ``new_task`` resets them to the empty context.

    :param encoder: the product-of-Gaussians encoder
    :param observation: batched Dict observation as tensors
    :param state: running (precision sum, weighted sum, count, z) per env, or None for an empty context
    :return: the new (precision sum, weighted sum, count)
    """
    transitions = observation[TRANSITION_KEY]
    n_envs, latent_dim = transitions.shape[0], encoder.latent_dim
    device = transitions.device
    if state is None:
        precision_sum = th.zeros(n_envs, latent_dim, device=device)
        weighted_sum = th.zeros(n_envs, latent_dim, device=device)
        count = th.zeros(n_envs, 1, device=device)
    else:
        precision_sum, weighted_sum, count = (
            th.as_tensor(x, dtype=th.float32, device=device).reshape(n_envs, -1) for x in state[:3]
        )
    keep = (observation[NEW_TASK_KEY].reshape(n_envs, 1) < 0.5).float()  # new task: empty context, nothing to add
    precision, weighted = encoder.natural_parameters(transitions)
    return (precision_sum + precision) * keep, (weighted_sum + weighted) * keep, (count + 1.0) * keep
