"""
What the policies of ELUE and PEARL share on top of SB3's BasePolicy: the actor, twin Q, V and target V on
(s, task variable), ``predict`` with a state kept from the observations alone, their optimizers and the cheap
training-mode switch.
"""

import copy
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_elue.common.networks import (
    CRITIC_LAYOUTS,
    LOG_STD_MIN,
    BeliefActor,
    BeliefCritic,
    BottleneckNet,
    CriticLayout,
    check_meta_observation_space,
)
from sb3_elue.envs.meta_env import CONTRACT_KEYS, OBSERVATION_KEY, TRANSITION_KEY

PolicyState = tuple[th.Tensor, ...] | None


class MetaPolicy(BasePolicy):
    """
    A policy whose actor, twin Q and V see the state and a task variable (ELUE's belief, PEARL's z) that the policy
    infers from ``predict``'s inputs alone (:meth:`task_input`); each part carries its own optimizer.

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param net_arch: hidden layers of pi, Q and V: a list, or a dict with keys ``pi``, ``qf``, ``vf``
    :param activation_fn: activation of every network
    :param latent_dim: dimension of the task variable z
    :param n_critics: number of Q networks (min over them)
    :param optimizer_class: optimizer of each parameter group
    :param optimizer_kwargs: its keyword arguments
    """

    actor: BeliefActor
    critic: BeliefCritic
    vf_target: BottleneckNet | None  # SAC v1's layout
    critic_target: BeliefCritic | None  # SAC v2's
    _all_modules: list[nn.Module] | None = None
    _polyak_pairs: tuple[list[th.Tensor], list[th.Tensor]] | None = None

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        net_arch: list[int] | dict[str, list[int]],
        activation_fn: type[nn.Module],
        latent_dim: int,
        n_critics: int,
        optimizer_class: type[th.optim.Optimizer],
        optimizer_kwargs: dict[str, Any] | None,
    ):
        state_space = check_meta_observation_space(observation_space)
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.obs_dim = int(state_space.shape[0])
        self.action_dim = int(np.prod(action_space.shape))
        self.transition_dim = int(np.prod(observation_space[TRANSITION_KEY].shape))  # type: ignore[arg-type]
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.latent_dim = latent_dim
        self.n_critics = n_critics

    # The constructor's arguments that the policy keeps as attributes of the same name (saved with the policy)
    constructor_attributes: tuple[str, ...] = (
        "net_arch",
        "activation_fn",
        "latent_dim",
        "n_critics",
        "optimizer_class",
        "optimizer_kwargs",
    )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update({name: getattr(self, name) for name in self.constructor_attributes}, lr_schedule=self._dummy_schedule)
        return data

    # -------------------------------------------------------------- networks
    def build_actor_critic(
        self,
        task_dim: int,
        arch: dict[str, list[int]],
        fused_critics: bool = True,
        action_log_std_min: float = LOG_STD_MIN,
        critic_layout: CriticLayout = "v1",
        **net_kwargs: Any,
    ) -> None:
        """
        The actor, the critic and its Polyak target: twin Q, V and a target V (``"v1"``), or twin Q and a target copy
        of them (``"v2"``).

        :param task_dim: size of the task variable the networks see
        :param arch: hidden layers of each network (``network_archs``)
        :param fused_critics: the Q networks as one batched ensemble
        :param action_log_std_min: the lower clamp of pi2's log-std
        :param critic_layout: ``"v1"`` or ``"v2"`` (``CRITIC_LAYOUTS``)
        :param net_kwargs: ``BottleneckNet``'s other arguments
        """
        if critic_layout not in CRITIC_LAYOUTS:
            raise ValueError(
                f"critic_layout must be one of {CRITIC_LAYOUTS} (SAC v1's V network and target V, or SAC v2's target "
                f"Q networks), got {critic_layout!r}."
            )
        self.actor = BeliefActor(
            self.obs_dim, task_dim, self.action_dim, log_std_min=action_log_std_min, net_arch=arch["pi"], **net_kwargs
        )
        value_network = critic_layout == "v1"
        self.critic = BeliefCritic(
            self.obs_dim,
            task_dim,
            self.action_dim,
            self.n_critics,
            fused_critics,
            value_network=value_network,
            net_arch=arch["qf"],
            **net_kwargs,
        )
        self.vf_target = self.critic_target = None
        if not value_network:
            self.critic_target = copy.deepcopy(self.critic)
            self.critic_target.requires_grad_(False)
            return
        if arch["vf"] != arch["qf"]:
            self.critic.v_net = BottleneckNet(self.obs_dim, task_dim, 1, net_arch=arch["vf"], **net_kwargs)
        self.vf_target = copy.deepcopy(self.critic.v_net)
        assert self.vf_target is not None
        self.vf_target.requires_grad_(False)

    def polyak_pairs(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """(sources, targets) of the Polyak average: V's parameters into the target V's, or Q's into the target Q's."""
        if self._polyak_pairs is None:
            source, target = (
                (self.critic.v_net, self.vf_target) if self.critic_target is None else (self.critic, self.critic_target)
            )
            assert source is not None and target is not None
            self._polyak_pairs = (list(source.parameters()), list(target.parameters()))
        return self._polyak_pairs

    def make_optimizers(self, modules: Iterable[nn.Module], lr_schedule: Schedule) -> None:
        """
        ``module.optimizer`` for each module. Adam is the fused kernel unless the caller chose ``foreach``: the same
        step as the per-parameter loop, about twice as fast on the CPU (benchmarks/update_profile.py).
        """
        if self.optimizer_class is th.optim.Adam and "foreach" not in self.optimizer_kwargs:
            self.optimizer_kwargs.setdefault("fused", True)
        for module in modules:
            module.optimizer = self.optimizer_class(  # type: ignore[call-arg, assignment]
                module.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
            )

    def set_training_mode(self, mode: bool) -> None:
        # predict() and train() alternate every step; nn.Module.train's recursive walk and nn.Module.__setattr__
        # cost more than a small forward pass, so set the plain ``training`` attribute of a precomputed module list.
        if self._all_modules is None:
            self._all_modules = list(self.modules())
        for module in self._all_modules:
            object.__setattr__(module, "training", mode)

    # ---------------------------------------------------------------- acting
    def task_input(
        self, obs: PyTorchObs, state: Any, episode_start: np.ndarray | None, deterministic: bool
    ) -> tuple[th.Tensor, PolicyState]:
        """
        The task variable the actor sees after folding in this observation's transition, and the new running state.

        :param obs: batched Dict observation as tensors
        :param state: the running state returned by the previous call (None: nothing seen yet)
        :param episode_start: per env, whether an episode starts with this observation (None: no episode start)
        :param deterministic: whether the actions are deterministic
        """
        raise NotImplementedError

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Action from this observation alone (its transition only); ``predict`` carries the state."""
        assert isinstance(observation, dict)
        task, _ = self.task_input(observation, None, None, deterministic)
        return self.actor(observation[OBSERVATION_KEY], task, deterministic=deterministic).actions

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Action and next state. Pass the returned ``state`` back in on the next step (as for a recurrent policy) for
        the task variable to accumulate, and ``episode_start`` where an episode begins; what the state holds and
        what ``episode_start`` does is the policy's (its class docstring). ``observation["new_task"]`` resets it.
        """
        self.set_training_mode(False)
        if not isinstance(observation, dict) or any(k not in observation for k in CONTRACT_KEYS):
            raise ValueError(
                f"{type(self).__name__}.predict needs the Dict observation of a MetaTaskEnv with keys {CONTRACT_KEYS}; "
                f"got {type(observation).__name__}"
                + (f" with keys {sorted(observation)}" if isinstance(observation, dict) else "")
            )
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, dict)
        with th.no_grad():
            task, new_state = self.task_input(obs_tensor, state, episode_start, deterministic)
            actions_t = self.actor(obs_tensor[OBSERVATION_KEY], task, deterministic=deterministic).actions
        actions = self.unscale_action(actions_t.cpu().numpy().reshape((-1, *self.action_space.shape)))  # type: ignore[misc]
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        numpy_state = None if new_state is None else tuple(part.cpu().numpy() for part in new_state)
        return actions, numpy_state
