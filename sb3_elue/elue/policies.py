"""BeliefPolicy: belief-conditional actor, twin Q and V, each with an information bottleneck (paper section 3.2)."""

import copy
import math
from typing import Any, Literal, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_elue.common.policies import MetaPolicy
from sb3_elue.common.belief import BeliefState, SetEncoder, update_belief_state
from sb3_elue.elue.embedding import EmbeddingModel
from sb3_elue.envs.meta_env import CONTRACT_KEYS, OBSERVATION_KEY, TRANSITION_KEY

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as SB3's SAC actor
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
BottleneckReduction = Literal["sum", "mean"]
BOTTLENECK_REDUCTIONS = ("sum", "mean")


def check_meta_observation_space(observation_space: spaces.Space) -> spaces.Box:
    """The state Box of a MetaTaskEnv observation space, or a clear error for anything else."""
    if not isinstance(observation_space, spaces.Dict) or any(k not in observation_space.spaces for k in CONTRACT_KEYS):
        raise ValueError(
            f"ELUE needs a meta env: a Dict observation with keys {CONTRACT_KEYS}, got {observation_space}. "
            "Wrap your task family in sb3_elue.envs.MetaTaskEnv(env, tasks) or use a registered sb3_elue/<name> env "
            "(e.g. make_meta_vec_env('sb3_elue/PointGoal-v0'))."
        )
    state_space = observation_space[OBSERVATION_KEY]
    assert isinstance(state_space, spaces.Box)
    return state_space


def squashed_gaussian_sample(mean: th.Tensor, log_std: th.Tensor, sample: bool) -> tuple[th.Tensor, th.Tensor]:
    """
    tanh(u), u ~ N(mean, exp(log_std)^2) (reparameterised; u = mean when not ``sample``), and the log-density of the
    returned value, tanh's change of variables included.
    """
    noise = th.randn_like(mean) if sample else th.zeros_like(mean)
    squashed = th.tanh(mean + log_std.exp() * noise)
    log_prob = (-0.5 * noise**2 - log_std - HALF_LOG_2PI).sum(dim=-1, keepdim=True)
    return squashed, log_prob - th.log(1.0 - squashed**2 + 1e-6).sum(dim=-1, keepdim=True)


class EnsembleLinear(nn.Module):
    """
    ``n`` independent linear layers in one batched matmul: [n, B, in] -> [n, B, out]; a [B, in] input is shared by
    all members. Initialised like ``nn.Linear`` (uniform in +-1/sqrt(in) for weights and biases).

    :param n: number of members
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        if x.dim() == 2:
            return th.matmul(x, self.weight) + self.bias
        return th.baddbmm(self.bias, x, self.weight)


def ensemble_mlp(
    n: int, input_dim: int, output_dim: int, net_arch: list[int], activation_fn: type[nn.Module]
) -> list[nn.Module]:
    """``create_mlp`` with every ``nn.Linear`` replaced by an ``EnsembleLinear`` of ``n`` members."""
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers += [EnsembleLinear(n, last, width), activation_fn()]
        last = width
    if output_dim > 0:
        layers.append(EnsembleLinear(n, last, output_dim))
    return layers


class BottleneckNet(nn.Module):
    """
    x = (inputs, belief) -> trunk -> w = tanh(u), u ~ N(mu(x), sigma(x)) -> head(w, inputs) -> output. The stochastic
    w is the InfoBot bottleneck between the belief and the output; ``inputs`` (s, or s and a) bypass it, so w only
    needs to carry what the belief adds. w is squashed so that the paper's uniform q(w | s) is a proper density (on
    the cube (-1, 1)^d): unsquashed, beta E[log p(w)] has no minimum (scale w up and the next layer down). Without a
    bottleneck it is a plain MLP of (inputs, belief).

    With ``ensemble_size`` n, it is n independent such networks evaluated together (twin Q in one batched pass,
    fewer and larger kernels); outputs gain a leading axis of size n. Same computation as n separate networks.

    :param input_dim: size of the inputs that bypass the bottleneck
    :param belief_dim: size of the belief (0 without embedding)
    :param output_dim: size of the output
    :param net_arch: hidden layers
    :param bottleneck_layer: the bottleneck follows this many hidden layers (1..len(net_arch))
    :param bottleneck_dim: size of w (default: the width of the layer it follows)
    :param activation_fn: activation
    :param use_bottleneck: False gives a plain MLP
    :param ensemble_size: None for one network, n for n networks batched together
    :param bottleneck_reduction: log p(w) summed over w's dimensions (``"sum"``, the paper's density) or averaged
        (``"mean"``, the authors' code: at the same beta, ``1 / width`` of the penalty per dimension)
    """

    def __init__(
        self,
        input_dim: int,
        belief_dim: int,
        output_dim: int,
        net_arch: list[int],
        bottleneck_layer: int,
        bottleneck_dim: int | None,
        activation_fn: type[nn.Module],
        use_bottleneck: bool = True,
        ensemble_size: int | None = None,
        bottleneck_reduction: BottleneckReduction = "sum",
    ):
        super().__init__()
        if bottleneck_reduction not in BOTTLENECK_REDUCTIONS:
            raise ValueError(f"bottleneck_reduction must be one of {BOTTLENECK_REDUCTIONS}, got {bottleneck_reduction!r}.")
        self.use_bottleneck = use_bottleneck
        self.ensemble_size = ensemble_size
        self.bottleneck_reduction = bottleneck_reduction

        def mlp(in_dim: int, out_dim: int, arch: list[int]) -> nn.Sequential:
            if ensemble_size is None:
                return nn.Sequential(*create_mlp(in_dim, out_dim, arch, activation_fn))
            return nn.Sequential(*ensemble_mlp(ensemble_size, in_dim, out_dim, arch, activation_fn))

        if not use_bottleneck:
            self.trunk = mlp(input_dim + belief_dim, output_dim, net_arch)
            return
        if not 1 <= bottleneck_layer <= len(net_arch):
            raise ValueError(
                f"bottleneck_layer must be in [1, {len(net_arch)}] for net_arch={net_arch}, got {bottleneck_layer}."
            )
        width = bottleneck_dim or net_arch[bottleneck_layer - 1]
        self.width = width
        self.trunk = mlp(input_dim + belief_dim, 2 * width, net_arch[:bottleneck_layer])
        self.head = mlp(width + input_dim, output_dim, net_arch[bottleneck_layer:])

    def forward(self, inputs: th.Tensor, belief: th.Tensor, sample: bool) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :param sample: draw w (reparameterised); False uses the mean of w, as the paper does for target values
        :return: the output and log p(w | inputs, belief) of the w used (None without a bottleneck)
        """
        if not self.use_bottleneck:
            return self.trunk(th.cat([inputs, belief], dim=-1)), None
        return self.readout(*self.w_distribution(inputs, belief), inputs, sample)

    def w_distribution(self, inputs: th.Tensor, belief: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and log-std of the Gaussian under w's tanh."""
        mu, log_std = self.trunk(th.cat([inputs, belief], dim=-1)).chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def readout(
        self, mu: th.Tensor, log_std: th.Tensor, inputs: th.Tensor, sample: bool
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """Draw w (or take its mean) and compute the output from (w, inputs)."""
        w, log_p = squashed_gaussian_sample(mu, log_std, sample)
        if self.bottleneck_reduction == "mean":
            log_p = log_p / self.width
        if self.ensemble_size is not None:
            inputs = inputs.expand(self.ensemble_size, *inputs.shape)
        return self.head(th.cat([w, inputs], dim=-1)), log_p


class ActorOutput(NamedTuple):
    actions: th.Tensor  # squashed to [-1, 1]
    log_prob_w: th.Tensor | None  # log pi1(w | s, b), the bottleneck term
    log_prob_a: th.Tensor  # log pi(a | w, s), tanh-corrected, for the SAC-entropy ablation


class BeliefActor(nn.Module):
    """pi(a | s, b) = int pi1(w | s, b) pi2(a | w, s) dw with a tanh-Gaussian pi2."""

    def __init__(self, obs_dim: int, belief_dim: int, action_dim: int, **net_kwargs: Any):
        super().__init__()
        self.net = BottleneckNet(obs_dim, belief_dim, 2 * action_dim, **net_kwargs)
        self.optimizer: th.optim.Optimizer

    def forward(self, obs: th.Tensor, belief: th.Tensor, sample_w: bool = True, deterministic: bool = False) -> ActorOutput:
        out, log_prob_w = self.net(obs, belief, sample=sample_w and not deterministic)
        return self._act(out, log_prob_w, deterministic)

    def _act(self, out: th.Tensor, log_prob_w: th.Tensor | None, deterministic: bool) -> ActorOutput:
        mean, log_std = out.chunk(2, dim=-1)
        actions, log_prob_a = squashed_gaussian_sample(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX), not deterministic)
        return ActorOutput(actions, log_prob_w, log_prob_a)

    def sampled_and_target(self, obs: th.Tensor, belief: th.Tensor) -> tuple[ActorOutput, ActorOutput]:
        """
        One pass up to the bottleneck for both uses in a training step: w sampled (with gradient, actor loss) and
        w at its mean (no gradient, inside V_hat). Without a bottleneck the target reuses the sampled action.
        """
        if not self.net.use_bottleneck:
            sampled = self(obs, belief)
            detached_w = None if sampled.log_prob_w is None else sampled.log_prob_w.detach()
            return sampled, ActorOutput(sampled.actions.detach(), detached_w, sampled.log_prob_a.detach())
        mu, log_std = self.net.w_distribution(obs, belief)
        sampled = self._act(*self.net.readout(mu, log_std, obs, sample=True), deterministic=False)
        with th.no_grad():
            target = self._act(*self.net.readout(mu.detach(), log_std.detach(), obs, sample=False), deterministic=False)
        return sampled, target


class BeliefCritic(nn.Module):
    """
    Twin Q(s, b, a) and V(s, b), each with its own bottleneck. One optimizer: their losses share no parameters.

    :param fused: the Q networks as one ensemble (``BottleneckNet(ensemble_size=n_critics)``), evaluated in one
        batched pass; False keeps them as separate networks, the plain reference formulation (same values)
    """

    def __init__(
        self, obs_dim: int, belief_dim: int, action_dim: int, n_critics: int = 2, fused: bool = True, **net_kwargs: Any
    ):
        super().__init__()
        self.n_critics = n_critics
        self.q_nets: nn.Module
        if fused:
            self.q_nets = BottleneckNet(obs_dim + action_dim, belief_dim, 1, ensemble_size=n_critics, **net_kwargs)
        else:
            self.q_nets = nn.ModuleList(
                [BottleneckNet(obs_dim + action_dim, belief_dim, 1, **net_kwargs) for _ in range(n_critics)]
            )
        self.v_net = BottleneckNet(obs_dim, belief_dim, 1, **net_kwargs)
        self.optimizer: th.optim.Optimizer

    def q_values(
        self, obs: th.Tensor, belief: th.Tensor, actions: th.Tensor, sample: bool
    ) -> tuple[list[th.Tensor], list[th.Tensor | None]]:
        inputs = th.cat([obs, actions], dim=-1)
        if isinstance(self.q_nets, nn.ModuleList):
            outputs = [q_net(inputs, belief, sample) for q_net in self.q_nets]
            return [q for q, _ in outputs], [log_p for _, log_p in outputs]
        q, log_p = self.q_nets(inputs, belief, sample)
        return list(q.unbind(0)), [None] * self.n_critics if log_p is None else list(log_p.unbind(0))

    def min_q(self, obs: th.Tensor, belief: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """min_j Q_j at the mean of each bottleneck (the form used inside targets and the actor loss)."""
        q_values, _ = self.q_values(obs, belief, actions, sample=False)
        return th.min(th.cat(q_values, dim=-1), dim=-1, keepdim=True).values


class NetworkBeliefs(NamedTuple):
    """The belief each network sees in an update [n, belief_dim]."""

    pi: th.Tensor
    qf: th.Tensor
    vf: th.Tensor
    next_vf: th.Tensor  # the target V's, at s'


class BeliefPolicy(MetaPolicy):
    """
    Policy of ELUE: the set encoder and decoders (embedding, parameters phi), the belief-conditional actor, twin Q
    and V (parameters theta) and the target V. ``predict`` keeps the belief from the observations alone: ``state``
    is the running sum of f(c) and the count, reset by ``new_task`` (not by episode starts, a trial spans several
    episodes), fixed after ``online_belief_limit`` transitions.

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden layers of pi, Q and V: a list, or a dict with keys ``pi``, ``qf``, ``vf``
    :param activation_fn: activation of every network
    :param latent_dim: dimension of the task variable z
    :param representation_dim: output size of the encoder's f
    :param encoder_arch: hidden layers of the encoder, dict with keys ``f`` and ``g``
    :param decoder_arch: hidden layers of each decoder
    :param bottleneck_layer: the bottleneck follows this many hidden layers of pi, Q and V
    :param bottleneck_dim: size of w (None: the width of the layer it follows)
    :param bottleneck_reduction: log p(w) in the losses summed (``"sum"``) or averaged (``"mean"``) over w's dimensions
    :param use_bottleneck: False for the SAC-entropy ablation (plain MLPs)
    :param use_embedding: False for the NoEmb ablation (no encoder: networks see the state alone)
    :param online_belief_limit: transitions after which the online belief is fixed (None: never), or with
        ``online_belief_window`` the length of its window
    :param online_belief_window: the online belief over a sliding window of the last ``online_belief_limit``
        transitions of the trial (the authors' code) instead of fixed after the first ones (the paper)
    :param n_critics: number of Q networks (min over them)
    :param fused_critics: evaluate the Q networks as one batched ensemble (False: separate networks, same values)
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
        representation_dim: int = 32,
        encoder_arch: dict[str, list[int]] | None = None,
        decoder_arch: list[int] | None = None,
        bottleneck_layer: int = 2,
        bottleneck_dim: int | None = 64,
        bottleneck_reduction: BottleneckReduction = "sum",
        use_bottleneck: bool = True,
        use_embedding: bool = True,
        online_belief_limit: int | None = 64,
        online_belief_window: bool = False,
        n_critics: int = 2,
        fused_critics: bool = True,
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
            net_arch = [256, 256, 256]
        arch = net_arch if isinstance(net_arch, dict) else {"pi": net_arch, "qf": net_arch, "vf": net_arch}
        if set(arch) != {"pi", "qf", "vf"}:
            raise ValueError(f"net_arch as a dict needs exactly the keys 'pi', 'qf', 'vf', got {sorted(arch)}.")
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.latent_dim = latent_dim
        self.representation_dim = representation_dim
        self.encoder_arch = encoder_arch or {"f": [300], "g": [300]}
        self.decoder_arch = decoder_arch or [300, 300]
        self.bottleneck_layer = bottleneck_layer
        self.bottleneck_dim = bottleneck_dim
        self.bottleneck_reduction = bottleneck_reduction
        self.use_bottleneck = use_bottleneck
        self.use_embedding = use_embedding
        self.online_belief_limit = online_belief_limit
        self.online_belief_window = online_belief_window
        self.n_critics = n_critics
        self.fused_critics = fused_critics
        self.obs_dim = int(state_space.shape[0])
        self.action_dim = int(np.prod(action_space.shape))
        transition_dim = int(np.prod(observation_space[TRANSITION_KEY].shape))  # type: ignore[arg-type]

        self.embedding: EmbeddingModel | None = None
        belief_dim = 0
        if use_embedding:
            encoder = SetEncoder(
                transition_dim,
                latent_dim,
                representation_dim,
                f_arch=self.encoder_arch.get("f"),
                g_arch=self.encoder_arch.get("g"),
                activation_fn=activation_fn,
            )
            self.embedding = EmbeddingModel(self.obs_dim, self.action_dim, encoder, self.decoder_arch, activation_fn)
            belief_dim = encoder.belief_dim
        self.belief_dim = belief_dim

        def net_kwargs(key: str) -> dict[str, Any]:
            return dict(
                net_arch=arch[key],
                bottleneck_layer=bottleneck_layer,
                bottleneck_dim=bottleneck_dim,
                bottleneck_reduction=bottleneck_reduction,
                activation_fn=activation_fn,
                use_bottleneck=use_bottleneck,
            )

        self.actor = BeliefActor(self.obs_dim, belief_dim, self.action_dim, **net_kwargs("pi"))
        critic_kwargs = net_kwargs("qf")
        self.critic = BeliefCritic(
            self.obs_dim, belief_dim, self.action_dim, n_critics=n_critics, fused=fused_critics, **critic_kwargs
        )
        if arch["vf"] != arch["qf"]:
            self.critic.v_net = BottleneckNet(self.obs_dim, belief_dim, 1, **net_kwargs("vf"))
        self.vf_target = copy.deepcopy(self.critic.v_net)
        self.vf_target.requires_grad_(False)

        self._polyak_pairs: tuple[list[th.Tensor], list[th.Tensor]] | None = None
        self.make_optimizers([self.actor, self.critic] + ([] if self.embedding is None else [self.embedding]), lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            latent_dim=self.latent_dim,
            representation_dim=self.representation_dim,
            encoder_arch=self.encoder_arch,
            decoder_arch=self.decoder_arch,
            bottleneck_layer=self.bottleneck_layer,
            bottleneck_dim=self.bottleneck_dim,
            bottleneck_reduction=self.bottleneck_reduction,
            use_bottleneck=self.use_bottleneck,
            use_embedding=self.use_embedding,
            online_belief_limit=self.online_belief_limit,
            online_belief_window=self.online_belief_window,
            n_critics=self.n_critics,
            fused_critics=self.fused_critics,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,
        )
        return data

    def polyak_pairs(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """(sources, targets) of the Polyak average: V's parameters into the target V's."""
        if self._polyak_pairs is None:
            self._polyak_pairs = (list(self.critic.v_net.parameters()), list(self.vf_target.parameters()))
        return self._polyak_pairs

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

    # ---------------------------------------------------------------- acting
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Action from this observation alone (belief from its transition only); ``predict`` carries the state."""
        assert isinstance(observation, dict)
        belief, _ = self.belief_from_observation(observation, None)
        return self.actor(observation[OBSERVATION_KEY], belief, deterministic=deterministic).actions

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Action and next belief state. Pass the returned ``state`` back in on the next step (as for a recurrent
        policy) for the belief to accumulate; ``episode_start`` is ignored: a trial spans several episodes and
        ``observation["new_task"]`` says when the belief must be reset.
        """
        self.set_training_mode(False)
        if not isinstance(observation, dict) or any(k not in observation for k in CONTRACT_KEYS):
            raise ValueError(
                f"BeliefPolicy.predict needs the Dict observation of a MetaTaskEnv with keys {CONTRACT_KEYS}; "
                f"got {type(observation).__name__}"
                + (f" with keys {sorted(observation)}" if isinstance(observation, dict) else "")
            )
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, dict)
        with th.no_grad():
            belief, new_state = self.belief_from_observation(obs_tensor, state)  # type: ignore[arg-type]
            actions_t = self.actor(obs_tensor[OBSERVATION_KEY], belief, deterministic=deterministic).actions
        actions = self.unscale_action(actions_t.cpu().numpy().reshape((-1, *self.action_space.shape)))  # type: ignore[misc]
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        numpy_state = None if new_state is None else tuple(part.cpu().numpy() for part in new_state)
        return actions, numpy_state
