"""BeliefPolicy: belief-conditional actor, twin Q and V, each with an information bottleneck (paper section 3.2)."""

from typing import Any, NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_elue.common.networks import LOG_STD_MIN, BottleneckReduction, CriticLayout, network_archs
from sb3_elue.common.policies import MetaPolicy
from sb3_elue.elue.belief import BeliefState, EncoderAggregation, SetEncoder, update_belief_state
from sb3_elue.elue.embedding import EmbeddingModel
from sb3_elue.envs.meta_env import OBSERVATION_KEY


class NetworkBeliefs(NamedTuple):
    """The belief each network sees in an update [n, belief_dim]."""

    pi: th.Tensor
    qf: th.Tensor
    vf: th.Tensor
    next_vf: th.Tensor  # at s': the target V's (critic_layout "v1"), or pi's and the target Q's ("v2")


class BeliefPolicy(MetaPolicy):
    """
    Policy of ELUE: the set encoder and decoders (embedding, parameters phi), the belief-conditional actor, twin Q
    and V (parameters theta) and the target V. ``predict`` keeps the belief from the observations alone: ``state``
    is the running sum of f(c) and the count, reset by ``new_task`` (not by episode starts, a trial spans several
    episodes), fixed after ``online_belief_limit`` transitions; ``episode_start`` is ignored.

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden layers of pi, Q and V: a list, or a dict with keys ``pi``, ``qf``, ``vf``
    :param activation_fn: activation of every network
    :param latent_dim: dimension of the task variable z
    :param representation_dim: output size of the encoder's f
    :param encoder_arch: hidden layers of the encoder, dict with keys ``f`` and ``g``
    :param decoder_arch: hidden layers of each decoder
    :param encoder_aggregation: how the encoder pools a context: ``"deepset"``, g(sum f(c)) (the paper), or
        ``"product"``, a product of one Gaussian factor per transition (PEARL's form; its mean settles as the context
        grows; ``representation_dim`` and ``encoder_arch["g"]`` are then unused)
    :param bottleneck_layer: the bottleneck follows this many hidden layers of pi, Q and V
    :param bottleneck_dim: size of w (None: the width of the layer it follows)
    :param bottleneck_reduction: log p(w) in the losses summed (``"sum"``) or averaged (``"mean"``) over w's dimensions
    :param use_bottleneck: False for the SAC-entropy ablation (plain MLPs)
    :param use_embedding: False for the NoEmb ablation (no encoder: networks see the state alone)
    :param online_belief_limit: transitions after which the online belief is fixed (None: never), or with
        ``online_belief_window`` the length of its window
    :param online_belief_window: the online belief over a sliding window of the last ``online_belief_limit``
        transitions of the trial (the authors' code) instead of fixed after the first ones (the paper)
    :param action_log_std_min: the lower clamp of pi2's log-std (before tanh), -20 as SB3's SAC; higher keeps a
        floor under the action noise, which without an action entropy (``action_ent_coef``) collapses within about
        a thousand updates (docs/benchmarks.md, "A floor under pi2's action noise")
    :param critic_layout: ``"v1"``, twin Q, V and a target V (SAC v1, the paper), or ``"v2"``, twin Q and their
        target copies (SAC v2); set by ELUE's ``critic_layout``
    :param n_critics: number of Q networks (min over them)
    :param fused_critics: evaluate the Q networks as one batched ensemble (False: separate networks, same values)
    :param optimizer_class: optimizer of each parameter group
    :param optimizer_kwargs: its keyword arguments
    """

    constructor_attributes = (
        *MetaPolicy.constructor_attributes,
        "representation_dim",
        "encoder_arch",
        "decoder_arch",
        "encoder_aggregation",
        "bottleneck_layer",
        "bottleneck_dim",
        "bottleneck_reduction",
        "use_bottleneck",
        "use_embedding",
        "online_belief_limit",
        "online_belief_window",
        "action_log_std_min",
        "critic_layout",
        "fused_critics",
    )

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        latent_dim: int = 5,
        representation_dim: int = 32,
        encoder_arch: dict[str, list[int]] | None = None,
        decoder_arch: list[int] | None = None,
        encoder_aggregation: EncoderAggregation = "deepset",
        bottleneck_layer: int = 2,
        bottleneck_dim: int | None = 64,
        bottleneck_reduction: BottleneckReduction = "sum",
        use_bottleneck: bool = True,
        use_embedding: bool = True,
        online_belief_limit: int | None = 64,
        online_belief_window: bool = False,
        action_log_std_min: float = LOG_STD_MIN,
        critic_layout: CriticLayout = "v1",
        n_critics: int = 2,
        fused_critics: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        net_arch = [256, 256, 256] if net_arch is None else net_arch
        super().__init__(
            observation_space, action_space, net_arch, activation_fn, latent_dim, n_critics, optimizer_class, optimizer_kwargs
        )
        arch = network_archs(net_arch)
        self.representation_dim = representation_dim
        self.encoder_arch = encoder_arch or {"f": [300], "g": [300]}
        self.decoder_arch = decoder_arch or [300, 300]
        self.encoder_aggregation = encoder_aggregation
        self.bottleneck_layer = bottleneck_layer
        self.bottleneck_dim = bottleneck_dim
        self.bottleneck_reduction = bottleneck_reduction
        self.use_bottleneck = use_bottleneck
        self.use_embedding = use_embedding
        self.online_belief_limit = online_belief_limit
        self.online_belief_window = online_belief_window
        self.action_log_std_min = action_log_std_min
        self.critic_layout = critic_layout
        self.fused_critics = fused_critics

        self.embedding: EmbeddingModel | None = None
        self.belief_dim = 0
        if use_embedding:
            encoder = SetEncoder(
                self.transition_dim,
                latent_dim,
                representation_dim,
                f_arch=self.encoder_arch.get("f"),
                g_arch=self.encoder_arch.get("g"),
                activation_fn=activation_fn,
                aggregation=encoder_aggregation,
            )
            self.embedding = EmbeddingModel(self.obs_dim, self.action_dim, encoder, self.decoder_arch, activation_fn)
            self.belief_dim = encoder.belief_dim
        self.build_actor_critic(
            self.belief_dim,
            arch,
            fused_critics,
            action_log_std_min=action_log_std_min,
            critic_layout=critic_layout,
            bottleneck_layer=bottleneck_layer,
            bottleneck_dim=bottleneck_dim,
            bottleneck_reduction=bottleneck_reduction,
            activation_fn=activation_fn,
            use_bottleneck=use_bottleneck,
        )
        self.make_optimizers([self.actor, self.critic] + ([] if self.embedding is None else [self.embedding]), lr_schedule)

    # ---------------------------------------------------------------- belief
    @property
    def encoder(self) -> SetEncoder | None:
        return None if self.embedding is None else self.embedding.encoder

    def empty_belief(self, n: int) -> th.Tensor:
        """The prior belief N(0, I) as (mu, sigma), or an empty tensor without embedding."""
        if self.embedding is None:
            return th.zeros(n, 0, device=self.device)
        return th.cat([th.zeros(n, self.latent_dim), th.ones(n, self.latent_dim)], dim=-1).to(self.device)

    def belief_from_observation(
        self, obs: PyTorchObs, state: BeliefState | None
    ) -> tuple[th.Tensor, tuple[th.Tensor, ...] | None]:
        """The belief after folding in this observation's transition, and the new running state."""
        assert isinstance(obs, dict)
        n = obs[OBSERVATION_KEY].shape[0]
        if self.embedding is None:
            return self.empty_belief(n), None
        new_state = update_belief_state(
            self.embedding.encoder, obs, state, self.online_belief_limit, window=self.online_belief_window
        )
        return self.embedding.encoder.belief(new_state[0], new_state[1]), new_state

    def task_input(
        self, obs: PyTorchObs, state: Any, episode_start: Any, deterministic: bool
    ) -> tuple[th.Tensor, tuple[th.Tensor, ...] | None]:
        """The belief (``episode_start`` is ignored: a trial spans several episodes; ``new_task`` resets the belief)."""
        return self.belief_from_observation(obs, state)
