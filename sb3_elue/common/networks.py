"""
The networks ELUE and PEARL share: belief-conditional (or z-conditional) actor, twin Q and V, each an MLP with an
optional stochastic bottleneck (paper section 3.2), and the twin Q as one batched ensemble.
"""

import math
from typing import Any, Literal, NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_elue.envs.meta_env import CONTRACT_KEYS, OBSERVATION_KEY

# pi, Q and V: the keys of a dict net_arch, of the bottleneck coefficients and of the adapted belief copies
NETWORK_KEYS = ("pi", "qf", "vf")

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as SB3's SAC actor
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
BottleneckReduction = Literal["sum", "mean"]
BOTTLENECK_REDUCTIONS = ("sum", "mean")


def check_meta_observation_space(observation_space: spaces.Space) -> spaces.Box:
    """The state Box of a MetaTaskEnv observation space, or a clear error for anything else."""
    if not isinstance(observation_space, spaces.Dict) or any(k not in observation_space.spaces for k in CONTRACT_KEYS):
        raise ValueError(
            f"This algorithm needs a meta env: a Dict observation with keys {CONTRACT_KEYS}, got {observation_space}. "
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


def network_archs(net_arch: list[int] | dict[str, list[int]]) -> dict[str, list[int]]:
    """
    The hidden layers of pi, Q and V from a policy's ``net_arch``: one list for all three, or a dict keyed by
    ``NETWORK_KEYS``.

    :param net_arch: a list of layer widths, or a dict with exactly the keys ``pi``, ``qf``, ``vf``
    """
    arch = net_arch if isinstance(net_arch, dict) else dict.fromkeys(NETWORK_KEYS, net_arch)
    if set(arch) != set(NETWORK_KEYS):
        raise ValueError(f"net_arch as a dict needs exactly the keys 'pi', 'qf', 'vf', got {sorted(arch)}.")
    return arch
