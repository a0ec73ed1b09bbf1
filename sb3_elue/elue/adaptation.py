"""
Meta-test adaptation of a meta-trained ELUE model to one held-out task (paper section 3.3, Algorithm 2).

The embedding phi is frozen. During the initial sampling (``learning_starts`` steps) the agent acts with
pi(a | s, b) and the belief b is updated every step (up to the policy's ``online_belief_limit`` transitions, the
largest context seen in meta-training); then b is fixed (appendix "Implementation Details") and, depending on the
mode, pi, Q and V are fine-tuned on the task's own data with the losses of section 3.2, each network with its own
trainable copy of b in ``"belgrad"`` (semi-amortized VAE style). The loop is ``sb3_elue.common.adaptation.adapt``'s;
ELUE's steps in it are ``ELUE._end_initial_sampling`` (:func:`fix_belief`) and ``ELUE._adaptation_gradient_step``.

The adapted model holds an :class:`AdaptedBeliefPolicy`: the fine-tuned networks and the fixed (or trained) beliefs,
which ``predict`` uses instead of the online belief. It saves and loads like any ELUE model.
"""

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from torch import nn

from sb3_elue.common.adaptation import AdaptationMode, adaptation_modes, get_adaptation_mode
from sb3_elue.common.evaluation import Observation
from sb3_elue.common.networks import NETWORK_KEYS
from sb3_elue.elue.policies import BeliefPolicy
from sb3_elue.envs.meta_env import OBSERVATION_KEY

if TYPE_CHECKING:
    from sb3_elue.elue.elue import ELUE

ELUE_ADAPTATION_MODES = adaptation_modes(
    AdaptationMode("inference", "belief updates only, no gradient step (the paper's Inference)", False, False),
    AdaptationMode("nobelgrad", "fine-tune pi, Q and V with the fixed belief (NoBelGrad)", True, False),
    AdaptationMode("belgrad", "also train a copy of the fixed belief per network (BelGrad, ELUE's default)", True, True),
)


class AdaptedBeliefPolicy(BeliefPolicy):
    """
    A BeliefPolicy adapted to one meta-test task: each of pi, Q and V has its own copy of the belief fixed after the
    initial sampling (``adapted_belief["pi" | "qf" | "vf"]``, trainable parameters in ``"belgrad"``), and the target
    network a Polyak average of V's copy (of Q's in ``critic_layout="v2"``, without V). ``predict`` uses pi's copy
    instead of updating a belief from the observations; the returned state is None. phi (encoder and decoders) is
    frozen; its meta-training optimizer is kept, never stepped, so that the saved zip has the layout of any ELUE model.

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate of the adaptation optimizers
    :param adaptation_mode: a name of ``ELUE_ADAPTATION_MODES``
    :param policy_kwargs: the keyword arguments of :class:`BeliefPolicy`
    """

    constructor_attributes = (*BeliefPolicy.constructor_attributes, "adaptation_mode")
    adapted_belief_target: th.Tensor
    initial_belief: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        adaptation_mode: str = "inference",
        **policy_kwargs: Any,
    ):
        super().__init__(observation_space, action_space, lr_schedule, **policy_kwargs)
        mode = get_adaptation_mode(adaptation_mode, ELUE_ADAPTATION_MODES)
        self.adaptation_mode = mode.name
        prior = self.empty_belief(1)[0]
        self.adapted_belief = nn.ParameterDict(
            {key: nn.Parameter(prior.clone(), requires_grad=mode.train_belief) for key in NETWORK_KEYS}
        )
        self.register_buffer("adapted_belief_target", prior.clone())
        self.register_buffer("initial_belief", prior.clone())  # the belief fixed after the initial sampling
        if self.embedding is not None:
            self.embedding.requires_grad_(False)
        if mode.train_belief:
            # Rebuilt here (not after construction) so that ELUE.load finds the same parameter groups.
            lr = lr_schedule(1)
            actor_params = [*self.actor.parameters(), self.adapted_belief["pi"]]
            critic_params = [*self.critic.parameters(), *(self.adapted_belief[key] for key in self._critic_belief_keys())]
            self.actor.optimizer = self.optimizer_class(actor_params, lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
            self.critic.optimizer = self.optimizer_class(critic_params, lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]

    def belief_from_observation(self, obs: PyTorchObs, state: Any) -> tuple[th.Tensor, None]:
        """pi's adapted belief for every row of ``obs``; nothing is folded in."""
        assert isinstance(obs, dict)
        return self.adapted_belief["pi"].detach().expand(obs[OBSERVATION_KEY].shape[0], -1), None

    def fix_belief(self, belief: th.Tensor) -> None:
        """Copy ``belief`` [belief_dim] into every network's belief, the target's and ``initial_belief``."""
        with th.no_grad():
            for key in NETWORK_KEYS:
                self.adapted_belief[key].copy_(belief)
            self.adapted_belief_target.copy_(belief)
            self.initial_belief.copy_(belief)

    def _critic_belief_keys(self) -> tuple[str, ...]:
        """The belief copies the critic's loss trains: Q's and V's, or Q's alone without a V network."""
        return ("qf",) if self.critic.v_net is None else ("qf", "vf")

    def polyak_pairs(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """The target network's parameters and belief follow V's (or, without a V network, Q's)."""
        sources, targets = super().polyak_pairs()
        followed = "qf" if self.critic.v_net is None else "vf"
        return [*sources, self.adapted_belief[followed]], [*targets, self.adapted_belief_target]

    def belief_change(self) -> float:
        """Largest distance of a network's belief from the one fixed after the initial sampling (0 unless belgrad)."""
        with th.no_grad():
            return max((self.adapted_belief[key] - self.initial_belief).norm().item() for key in NETWORK_KEYS)


def _adapted_policy(model: "ELUE", mode: AdaptationMode, learning_rate: float) -> AdaptedBeliefPolicy:
    """A copy of the model's policy as an AdaptedBeliefPolicy (the meta-trained weights; fresh optimizers)."""
    policy = AdaptedBeliefPolicy(
        model.observation_space,  # type: ignore[arg-type]
        model.action_space,  # type: ignore[arg-type]
        ConstantSchedule(learning_rate),
        adaptation_mode=mode.name,
        **model.policy_kwargs,
    ).to(model.device)
    missing, unexpected = policy.load_state_dict(model.policy.state_dict(), strict=False)
    own = {"adapted_belief_target", "initial_belief", *(f"adapted_belief.{key}" for key in NETWORK_KEYS)}
    assert not unexpected and set(missing) == own, (missing, unexpected)
    return policy


def fixed_belief_policy(model: "ELUE", belief: th.Tensor) -> AdaptedBeliefPolicy:
    """
    A copy of the model's policy that acts with ``belief`` [belief_dim] fixed, as after the Inference mode's initial
    sampling: to score the policy with a belief from elsewhere than the trial (``benchmarks/belief_diagnostics.py
    --returns``). The model is not changed.
    """
    policy = _adapted_policy(model, get_adaptation_mode("inference", ELUE_ADAPTATION_MODES), learning_rate=0.0)
    policy.fix_belief(belief)
    policy.set_training_mode(False)
    return policy


def fix_belief(
    model: "ELUE", mode: AdaptationMode, learning_rate: float, obs: Observation, state: tuple[np.ndarray, ...] | None
) -> None:
    """
    End of the initial sampling: swap in an AdaptedBeliefPolicy holding the online belief, with the transition in
    the current observation folded in.
    """
    policy = _adapted_policy(model, mode, learning_rate)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        belief, _ = model.policy.belief_from_observation(obs_tensor, state)  # type: ignore[arg-type]
    policy.fix_belief(belief[0])
    model.policy = policy
    model.policy_class = AdaptedBeliefPolicy
    model.policy_kwargs = {**model.policy_kwargs, "adaptation_mode": mode.name}
    model._create_aliases()
