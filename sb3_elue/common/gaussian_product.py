"""The product of Gaussian factors N(mu_i, sigma_i^2) over a context, kept as two running sums (PEARL's posterior)."""

import torch as th
from torch.nn import functional as F

MIN_VARIANCE = 1e-7  # as PEARL's _product_of_gaussians: keeps each factor's precision finite


def factor_natural_parameters(mean: th.Tensor, raw_variance: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Precision 1/sigma_i^2 and precision-weighted mean mu_i/sigma_i^2 of each factor, the terms of the product's
    sums (sigma_i^2 = softplus of the network's raw output, as PEARL).
    """
    precision = 1.0 / F.softplus(raw_variance).clamp(min=MIN_VARIANCE)
    return precision, precision * mean


def product_posterior(precision_sum: th.Tensor, weighted_sum: th.Tensor, count: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Mean and variance of the product of a context's factors: precision sum_i 1/sigma_i^2, mean
    sum_i (mu_i/sigma_i^2) / sum_i (1/sigma_i^2). As in PEARL's code the prior is not a factor: it is the posterior
    of an empty context (count 0) only, N(0, I).

    :param precision_sum: sum of the factors' precisions [..., latent_dim]
    :param weighted_sum: sum of the factors' precision-weighted means [..., latent_dim]
    :param count: number of transitions in the context [..., 1]
    """
    empty = count <= 0
    safe_precision = th.where(empty, th.ones_like(precision_sum), precision_sum)
    variance = 1.0 / safe_precision
    return th.where(empty, th.zeros_like(weighted_sum), weighted_sum * variance), variance
