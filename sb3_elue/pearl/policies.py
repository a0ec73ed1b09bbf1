"""PEARLPolicy: the product-of-Gaussians encoder and SAC's actor, twin Q and V on (s, z) (Rakelly et al. 2019)."""

import copy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_elue.common.policies import MetaPolicy
from sb3_elue.elue.policies import BeliefActor, BeliefCritic, BottleneckNet, check_meta_observation_space
from sb3_elue.envs.meta_env import CONTRACT_KEYS, NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY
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
        state_space = check_meta_observation_space(observation_space)
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        if net_arch is None:
            net_arch = [300, 300, 300]  # PEARL's net_size 300, three hidden layers
        arch = net_arch if isinstance(net_arch, dict) else {"pi": net_arch, "qf": net_arch, "vf": net_arch}
        if set(arch) != {"pi", "qf", "vf"}:
            raise ValueError(f"net_arch as a dict needs exactly the keys 'pi', 'qf', 'vf', got {sorted(arch)}.")
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.latent_dim = latent_dim
        self.encoder_arch = encoder_arch or [200, 200, 200]  # PEARL's context encoder
        self.n_critics = n_critics
        self.obs_dim = int(state_space.shape[0])
        self.action_dim = int(np.prod(action_space.shape))
        transition_dim = int(np.prod(observation_space[TRANSITION_KEY].shape))  # type: ignore[arg-type]

        def net_kwargs(key: str) -> dict[str, Any]:
            # use_bottleneck=False: plain MLPs over (inputs, z); the bottleneck arguments are then unused.
            return dict(
                net_arch=arch[key], bottleneck_layer=1, bottleneck_dim=None, activation_fn=activation_fn, use_bottleneck=False
            )

        self.encoder = ProductOfGaussiansEncoder(transition_dim, latent_dim, self.encoder_arch, activation_fn)
        self.actor = BeliefActor(self.obs_dim, latent_dim, self.action_dim, **net_kwargs("pi"))
        self.critic = BeliefCritic(self.obs_dim, latent_dim, self.action_dim, n_critics=n_critics, **net_kwargs("qf"))
        if arch["vf"] != arch["qf"]:
            self.critic.v_net = BottleneckNet(self.obs_dim, latent_dim, 1, **net_kwargs("vf"))
        self.vf_target = copy.deepcopy(self.critic.v_net)
        self.vf_target.requires_grad_(False)

        # Three optimizers as PEARL's (policy, Q and V, context); Q and V share one: their losses share no parameters.
        self.make_optimizers((self.actor, self.critic, self.encoder), lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            latent_dim=self.latent_dim,
            encoder_arch=self.encoder_arch,
            n_critics=self.n_critics,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,
        )
        return data

    def polyak_pairs(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """(sources, targets) of the Polyak average: V's parameters into the target V's."""
        return list(self.critic.v_net.parameters()), list(self.vf_target.parameters())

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

    # ---------------------------------------------------------------- acting
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Action from this observation alone (z from its transition only); ``predict`` carries the state."""
        assert isinstance(observation, dict)
        z, _ = self.posterior_from_observation(observation, None, None, deterministic)
        return self.actor(observation[OBSERVATION_KEY], z, deterministic=deterministic).actions

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Action and next posterior state. Pass the returned ``state`` back in on the next step (as for a recurrent
        policy) and ``episode_start`` where an episode begins: the context accumulates over the trial, z is drawn at
        episode starts. ``observation["new_task"]`` empties the context.
        """
        self.set_training_mode(False)
        if not isinstance(observation, dict) or any(k not in observation for k in CONTRACT_KEYS):
            raise ValueError(
                f"PEARLPolicy.predict needs the Dict observation of a MetaTaskEnv with keys {CONTRACT_KEYS}; "
                f"got {type(observation).__name__}"
                + (f" with keys {sorted(observation)}" if isinstance(observation, dict) else "")
            )
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, dict)
        with th.no_grad():
            z, new_state = self.posterior_from_observation(obs_tensor, state, episode_start, deterministic)  # type: ignore[arg-type]
            actions_t = self.actor(obs_tensor[OBSERVATION_KEY], z, deterministic=deterministic).actions
        actions = self.unscale_action(actions_t.cpu().numpy().reshape((-1, *self.action_space.shape)))  # type: ignore[misc]
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, tuple(x.cpu().numpy() for x in new_state)
