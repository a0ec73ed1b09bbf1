"""The set encoder q_phi(z | c_1..k) = N(g(sum_i f(c_i))) and the running belief state built on it."""

from typing import Literal

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn
from torch.nn import functional as F

from sb3_elue.common.gaussian_product import factor_natural_parameters, product_posterior
from sb3_elue.common.networks import mlp_forward
from sb3_elue.envs.meta_env import NEW_TASK_KEY, TRANSITION_KEY

MIN_SIGMA = 1e-4  # keeps log(sigma) and the KL finite

BeliefState = tuple[np.ndarray, ...]  # (running sum of f(c) [n, repr], count [n, 1]) and, for a window, (ring, seen)

# How the encoder pools a context: "deepset", N(g(sum_i f(c_i))) (the paper, eq. deepset); "product", the product
# of one Gaussian factor N(mu_i, sigma_i^2) = f(c_i) per transition (PEARL's form, g fixed to the product's closed
# form). Both are a sum of per-transition features, so the running belief is the same O(1) sum either way.
EncoderAggregation = Literal["deepset", "product"]
ENCODER_AGGREGATIONS = ("deepset", "product")


class SetEncoder(nn.Module):
    """
    Permutation-invariant encoder of a set of transitions (paper eq. deepset). Online it costs O(1) per step:
    a new transition only adds f(c) to a running sum.

    With ``aggregation="product"`` f outputs one Gaussian factor per transition and the summed features are its
    natural parameters (precision, precision-weighted mean): the posterior's mean is a precision-weighted average of
    the factors' means, so it settles as the context grows instead of moving with the sum's size, and g is not
    built (``representation_dim`` is 2 x ``latent_dim``).

    :param transition_dim: length of a flattened transition c = (s, a, r, s')
    :param latent_dim: dimension of the task variable z
    :param representation_dim: output size of f (the summed representation; deepset only)
    :param f_arch: hidden layers of f
    :param g_arch: hidden layers of g (deepset only)
    :param activation_fn: activation of both networks
    :param aggregation: ``"deepset"`` (the paper) or ``"product"`` (of Gaussian factors, PEARL's form)
    """

    def __init__(
        self,
        transition_dim: int,
        latent_dim: int = 5,
        representation_dim: int = 32,
        f_arch: list[int] | None = None,
        g_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        aggregation: EncoderAggregation = "deepset",
    ):
        super().__init__()
        if aggregation not in ENCODER_AGGREGATIONS:
            raise ValueError(f"encoder_aggregation must be one of {ENCODER_AGGREGATIONS}, got {aggregation!r}.")
        self.latent_dim = latent_dim
        self.representation_dim = 2 * latent_dim if aggregation == "product" else representation_dim
        self.f = nn.Sequential(*create_mlp(transition_dim, self.representation_dim, f_arch or [300], activation_fn))
        self.g: nn.Sequential | None = None
        if aggregation == "deepset":
            self.g = nn.Sequential(*create_mlp(representation_dim, 2 * latent_dim, g_arch or [300], activation_fn))

    @property
    def belief_dim(self) -> int:
        """A belief b = (mu, sigma) of q(z | c)."""
        return 2 * self.latent_dim

    def features(self, transitions: th.Tensor) -> th.Tensor:
        """f(c) for each transition on the last axis (fp32); for a product, its factor's (precision, weighted mean)."""
        features = mlp_forward(self.f, transitions).float()
        if self.g is None:
            return th.cat(factor_natural_parameters(*features.chunk(2, dim=-1)), dim=-1)
        return features

    def posterior(self, feature_sum: th.Tensor, count: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        (mu, sigma) of q(z | c) = N(g(sum f(c))). With no transition (count 0) the posterior is the prior N(0, I).

        :param feature_sum: sum of f(c) over the context [..., representation_dim]
        :param count: number of transitions in the context [..., 1]
        """
        if self.g is None:
            precision_sum, weighted_sum = feature_sum.chunk(2, dim=-1)
            mu, variance = product_posterior(precision_sum, weighted_sum, count)
            return mu, variance.sqrt().clamp(min=MIN_SIGMA)
        mu, raw_sigma = mlp_forward(self.g, feature_sum).float().chunk(2, dim=-1)
        sigma = F.softplus(raw_sigma) + MIN_SIGMA
        empty = count <= 0
        return mu.masked_fill(empty, 0.0), sigma.masked_fill(empty, 1.0)

    def belief(self, feature_sum: th.Tensor, count: th.Tensor) -> th.Tensor:
        """The belief fed to pi, Q and V: concat(mu, sigma)."""
        return th.cat(self.posterior(feature_sum, count), dim=-1)

    def context_sum(self, context: th.Tensor, mask: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Sum of f over the masked rows of a batch of contexts. Only the rows in a context go through f (with k
        uniform in [1, k_max] that halves the work against masking f's output).

        :param context: transitions [tasks, k_max, transition_dim]
        :param mask: 1 for rows in the context [tasks, k_max, 1]
        :return: sum of f(c) [tasks, representation_dim] and count [tasks, 1]
        """
        rows = mask.squeeze(-1) > 0
        return self.feature_sums(context[rows], rows.nonzero()[:, 0], context.shape[0]), mask.sum(dim=1)

    def feature_sums(
        self, transitions: th.Tensor, task_of_row: th.Tensor, n_tasks: int, n_rows: int | None = None
    ) -> th.Tensor:
        """
        Sum of f(c) per task over flat context rows.

        :param transitions: the contexts' transitions, one per row [rows, transition_dim]
        :param task_of_row: the task (in [0, n_tasks)) of each row [rows]
        :param n_tasks: number of tasks
        :param n_rows: only the first ``n_rows`` rows count (None: all); the others are padding
        :return: [n_tasks, representation_dim]
        """
        # Summed in fp32 whatever f ran in: under bf16 autocast f's output is bf16, whose 8-bit mantissa would
        # round a sum of up to max_context features (and index_add_ needs one dtype on both sides).
        features = self.features(transitions)
        if n_rows is not None:
            features, task_of_row = features[:n_rows], task_of_row[:n_rows]
        return features.new_zeros(n_tasks, self.representation_dim).index_add_(0, task_of_row, features)


def history_beliefs(
    encoder: SetEncoder, trials: th.Tensor, trial_of: th.Tensor, steps: th.Tensor, limit: int
) -> tuple[th.Tensor, th.Tensor]:
    """
    The online beliefs (fixed after ``limit`` transitions) under which stored transitions were collected, and the
    ones after them: b from the first min(t, limit) transitions of the transition's trial, b' from min(t + 1, limit).

    :param trials: the first ``limit`` transitions of each trial [trials, limit, transition_dim]
    :param trial_of: the trial of each transition [n]
    :param steps: each transition's step t in its trial [n]
    :return: b and b' [n, belief_dim]
    """
    features = encoder.features(trials)
    prefix_sums = th.cat([features.new_zeros(features.shape[0], 1, features.shape[-1]), features.cumsum(dim=1)], dim=1)
    count = steps.clamp(max=limit)
    next_count = (steps + 1).clamp(max=limit)
    belief = encoder.belief(prefix_sums[trial_of, count], count.unsqueeze(-1).float())
    next_belief = encoder.belief(prefix_sums[trial_of, next_count], next_count.unsqueeze(-1).float())
    return belief, next_belief


def update_belief_state(
    encoder: SetEncoder,
    observation: dict[str, th.Tensor],
    state: BeliefState | tuple[th.Tensor, ...] | None,
    max_transitions: int | None,
    window: bool = False,
) -> tuple[th.Tensor, ...]:
    """
    Fold ``observation["transition"]`` into the running belief state (the ONE place where the online belief is
    updated). ``new_task`` resets it.

    Frozen (``window=False``, the paper): the state is (sum of f(c), count); once ``max_transitions`` transitions are
    in, the belief is fixed. Sliding window (``window=True``, the authors' code): the belief is over the last
    ``max_transitions`` transitions; the state adds a ring of their f(c) and the number of transitions seen, and a
    step costs O(1): the new f(c) is added to the sum and the one it replaces in the ring subtracted (the sum is
    recomputed from the ring each time the ring wraps, so rounding errors do not pile up over a long trial).

    :param encoder: the set encoder
    :param observation: batched Dict observation as tensors
    :param state: the running state per env, or None for an empty belief
    :param max_transitions: transitions after which the belief is fixed, or the window's length (None: never fixed,
        every transition counts; required with ``window``)
    :param window: a sliding window instead of a belief fixed after ``max_transitions``
    :return: the new state as tensors, (sum, count) or (sum, count, ring, seen)
    """
    transitions = observation[TRANSITION_KEY]
    n_envs, device = transitions.shape[0], transitions.device
    if window and max_transitions is None:
        raise ValueError("A sliding-window belief needs its length: set online_belief_limit (the window) to an integer.")
    if state is None:
        feature_sum = th.zeros(n_envs, encoder.representation_dim, device=device)
        count = th.zeros(n_envs, 1, device=device)
    else:
        feature_sum = th.as_tensor(state[0], dtype=th.float32, device=device).reshape(n_envs, -1)
        count = th.as_tensor(state[1], dtype=th.float32, device=device).reshape(n_envs, 1)
    new_task = observation[NEW_TASK_KEY].reshape(n_envs, 1) > 0.5
    keep = (~new_task).float()
    feature_sum, count = feature_sum * keep, count * keep
    features = encoder.features(transitions)
    if window:
        assert max_transitions is not None
        return _slide_window(feature_sum, count, features, state, keep, max_transitions)
    add = ~new_task
    if max_transitions is not None:
        add = add & (count < max_transitions)
    add_f = add.float()
    return feature_sum + features * add_f, count + add_f


def _slide_window(
    feature_sum: th.Tensor,
    count: th.Tensor,
    features: th.Tensor,
    state: BeliefState | tuple[th.Tensor, ...] | None,
    keep: th.Tensor,
    length: int,
) -> tuple[th.Tensor, ...]:
    """The sliding-window step of :func:`update_belief_state` (``keep`` is 0 where a new task starts)."""
    n_envs, device = features.shape[0], features.device
    if state is None or len(state) < 4:
        ring = th.zeros(n_envs, length, features.shape[-1], device=device)
        seen = th.zeros(n_envs, 1, device=device)
    else:
        ring = th.as_tensor(state[2], dtype=th.float32, device=device).reshape(n_envs, length, -1).clone()
        seen = th.as_tensor(state[3], dtype=th.float32, device=device).reshape(n_envs, 1)
    ring = ring * keep.unsqueeze(-1)
    seen = seen * keep
    rows = th.arange(n_envs, device=device)
    slot = (seen.squeeze(-1) % length).long()
    replaced = ring[rows, slot]
    new = features * keep
    ring[rows, slot] = new + replaced * (1.0 - keep)
    feature_sum = feature_sum + (new - replaced) * keep
    seen = seen + keep
    wrapped = (seen % length == 0) & (seen > 0)
    feature_sum = th.where(wrapped, ring.sum(dim=1), feature_sum)
    return feature_sum, th.clamp(count + keep, max=float(length)), ring, seen
