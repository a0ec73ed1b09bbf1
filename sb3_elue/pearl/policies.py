"""PEARLPolicy: the product-of-Gaussians encoder and SAC's actor, twin Q and V on (s, z) (Rakelly et al. 2019)."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_elue.common.networks import network_archs
from sb3_elue.common.policies import MetaPolicy
from sb3_elue.envs.meta_env import NEW_TASK_KEY
from sb3_elue.pearl.encoder import PosteriorState, ProductOfGaussiansEncoder, sample_z, update_posterior_state


class PEARLPolicy(MetaPolicy):
    """
    Policy of PEARL: the context encoder (phi), the z-conditional tanh-Gaussian actor pi(a | s, z), twin Q(s, a, z),
    V(s, z) and the target V. These are ELUE's networks without their bottleneck (plain MLPs over (inputs, z)), with
    z in place of the belief.

    ``predict`` keeps the posterior from the observations alone: ``state`` holds the running sums of the factors'
    natural parameters, the count and the z of the current episode. ``new_task`` empties the context; z is drawn
    again at every episode start (``episode_start``, a new task, or no z yet) from the posterior of the trial's
    context so far, so the first episode of a trial acts with z from the prior, and it is held within the episode.
    ``deterministic=True`` takes the posterior mean instead of a sample (and the actor's mean action).

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden layers of pi, Q and V: a list, or a dict with keys ``pi``, ``qf``, ``vf``
    :param activation_fn: activation of every network
    :param latent_dim: dimension of z
    :param encoder_arch: hidden layers of the encoder's MLP
    :param n_critics: number of Q networks (min over them)
    :param optimizer_class: optimizer of each parameter group
    :param optimizer_kwargs: its keyword arguments
    """

    constructor_attributes = (*MetaPolicy.constructor_attributes, "encoder_arch")

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        latent_dim: int = 5,
        encoder_arch: list[int] | None = None,
        n_critics: int = 2,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        net_arch = [300, 300, 300] if net_arch is None else net_arch  # PEARL's net_size 300, three hidden layers
        super().__init__(
            observation_space, action_space, net_arch, activation_fn, latent_dim, n_critics, optimizer_class, optimizer_kwargs
        )
        arch = network_archs(net_arch)
        self.encoder_arch = encoder_arch or [200, 200, 200]  # PEARL's context encoder
        self.encoder = ProductOfGaussiansEncoder(self.transition_dim, latent_dim, self.encoder_arch, activation_fn)
        # use_bottleneck=False: plain MLPs over (inputs, z); the bottleneck arguments are then unused.
        self.build_actor_critic(
            latent_dim, arch, bottleneck_layer=1, bottleneck_dim=None, activation_fn=activation_fn, use_bottleneck=False
        )
        # Three optimizers as PEARL's (policy, Q and V, context); Q and V share one: their losses share no parameters.
        self.make_optimizers((self.actor, self.critic, self.encoder), lr_schedule)

    # ------------------------------------------------------------- posterior
    def posterior_from_observation(
        self, obs: PyTorchObs, state: PosteriorState | None, episode_start: np.ndarray | None, deterministic: bool
    ) -> tuple[th.Tensor, tuple[th.Tensor, ...]]:
        """
        The z to act with after folding in this observation's transition, and the new running state.

        :param obs: batched Dict observation as tensors
        :param state: the running state returned by the previous call (None: empty context, no z yet)
        :param episode_start: per env, whether an episode starts with this observation (None: no episode start)
        :param deterministic: the posterior mean instead of a sample when z is drawn
        """
        assert isinstance(obs, dict)
        precision_sum, weighted_sum, count = update_posterior_state(self.encoder, obs, state)
        mean, variance = self.encoder.posterior(precision_sum, weighted_sum, count)
        fresh = mean if deterministic else sample_z(mean, variance)
        n_envs = count.shape[0]
        resample = obs[NEW_TASK_KEY].reshape(n_envs, 1) > 0.5
        if episode_start is not None:
            resample = resample | th.as_tensor(np.asarray(episode_start), device=self.device).reshape(n_envs, 1).bool()
        if state is None:
            z = fresh
        else:
            z = th.where(resample, fresh, th.as_tensor(state[3], dtype=th.float32, device=self.device).reshape(n_envs, -1))
        return z, (precision_sum, weighted_sum, count, z)

    def task_input(
        self, obs: PyTorchObs, state: Any, episode_start: np.ndarray | None, deterministic: bool
    ) -> tuple[th.Tensor, tuple[th.Tensor, ...]]:
        """z (see :meth:`posterior_from_observation`)."""
        return self.posterior_from_observation(obs, state, episode_start, deterministic)
