"""
The networks ELUE and PEARL share: belief-conditional (or z-conditional) actor, twin Q and V, each an MLP with an
optional stochastic bottleneck (paper section 3.2), and the twin Q as one batched ensemble.
"""

import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn
from torch.nn import functional as F

from sb3_elue.envs.meta_env import CONTRACT_KEYS, OBSERVATION_KEY

# pi, Q and V: the keys of a dict net_arch, of the bottleneck coefficients and of the adapted belief copies
NETWORK_KEYS = ("pi", "qf", "vf")

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as SB3's SAC actor
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
# Layers with at most this many outputs stay fp32 under autocast (mlp_forward)
NARROW_OUTPUT = 16
BottleneckReduction = Literal["sum", "mean"]
BOTTLENECK_REDUCTIONS = ("sum", "mean")
# What the Q target bootstraps from: SAC v1's V network (with a Polyak target V, the paper) or SAC v2's Polyak target
# copy of the Q networks at an action of pi at s' (SB3's SAC)
CriticLayout = Literal["v1", "v2"]
CRITIC_LAYOUTS = ("v1", "v2")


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


def squashed_gaussian(mean: th.Tensor, log_std: th.Tensor, noise: th.Tensor | None) -> tuple[th.Tensor, th.Tensor]:
    """
    tanh(u), u = mean + exp(log_std) * noise (reparameterised; u = mean for ``noise`` None), and the log-density of
    the returned value, tanh's change of variables included. The noise is an argument so that an update can draw all
    of its noise at once (one kernel) and so that two formulations of one update can be fed the same numbers.

    The networks' outputs reach it in fp32 also under a bf16 autocast: in bf16, tanh(u) would round to 1 once
    |u| > 3.5, and log(1 - tanh(u)^2 + 1e-6) drop to log(1e-6).
    """
    log_det = log_std.sum(dim=-1, keepdim=True) + mean.shape[-1] * HALF_LOG_2PI
    if noise is None:
        squashed = th.tanh(mean)
        log_prob = -log_det
    else:
        squashed = th.tanh(th.addcmul(mean, log_std.exp(), noise))
        log_prob = -0.5 * noise.square().sum(dim=-1, keepdim=True) - log_det
    return squashed, log_prob - th.log(1.0 - squashed.square() + 1e-6).sum(dim=-1, keepdim=True)


def compute_dtype(x: th.Tensor) -> th.dtype:
    """The dtype a matmul on ``x`` runs in: the autocast dtype where autocast is on for its device, else its own."""
    if th.is_autocast_enabled(x.device.type):
        return th.get_autocast_dtype(x.device.type)
    return x.dtype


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

    def forward(self, x: th.Tensor, members: int | None = None, frozen: bool = False) -> th.Tensor:
        """
        :param members: evaluate only the first ``members`` members (None: all)
        :param frozen: the weights detached: gradients reach the input only
        """
        weight: th.Tensor = self.weight
        bias: th.Tensor = self.bias
        if members is not None and members != weight.shape[0]:
            weight, bias = weight[:members], bias[:members]
        if frozen:
            weight, bias = weight.detach(), bias.detach()
        if x.dim() == 2:
            # cast before the expand (autocast would cast the expanded view: one copy per member), then a view
            x = x.to(compute_dtype(x)).expand(weight.shape[0], *x.shape)
        return th.baddbmm(bias, x, weight)


def mlp_forward(mlp: nn.Sequential, x: th.Tensor, members: int | None = None, frozen: bool = False) -> th.Tensor:
    """
    ``mlp(x)``, optionally on the first ``members`` members of an ensemble MLP and with every weight detached
    (``frozen``): the actor loss needs dQ/da only, and detached weights say so without toggling ``requires_grad``
    (a walk over the parameters, twice per update, and a side effect ``torch.compile`` cannot trace).

    Under a bf16 autocast the output is bf16, as every layer but the narrow ones (``NARROW_OUTPUT`` outputs or
    fewer: the heads of Q, V and pi), which run in fp32: a bf16 matmul costs oneDNN a fixed ~60 us whatever its size,
    more than the fp32 one of a [B, 1] output. The callers cast what they need in fp32.
    """
    for layer in mlp:
        if isinstance(layer, EnsembleLinear | nn.Linear):
            x = _linear(layer, x, members, frozen)
        elif type(layer) is nn.ReLU:
            x = th.relu_(x)  # in place on the linear layer's fresh output: one [B, width] buffer less per layer
        else:
            x = layer(x)
    return x


def is_narrow(layer: nn.Module) -> bool:
    """A linear layer with at most ``NARROW_OUTPUT`` outputs (fp32 under autocast, see mlp_forward)."""
    if isinstance(layer, EnsembleLinear):
        return layer.weight.shape[-1] <= NARROW_OUTPUT
    return isinstance(layer, nn.Linear) and layer.out_features <= NARROW_OUTPUT


def _linear(layer: "EnsembleLinear | nn.Linear", x: th.Tensor, members: int | None, frozen: bool) -> th.Tensor:
    device = x.device.type
    if is_narrow(layer) and th.is_autocast_enabled(device):
        with th.autocast(device, enabled=False):
            return _linear(layer, x.float(), members, frozen)
    if isinstance(layer, EnsembleLinear):
        return layer(x, members, frozen)
    if frozen:
        return F.linear(x, layer.weight.detach(), layer.bias.detach())
    return layer(x)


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

    def forward(
        self,
        inputs: th.Tensor,
        belief: th.Tensor,
        sample: bool,
        noise: th.Tensor | None = None,
        members: int | None = None,
        frozen: bool = False,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :param sample: draw w (reparameterised); False uses the mean of w, as the paper does for target values
        :param noise: the standard normal noise of w (drawn when None and ``sample``); with it, ``sample`` is unused
        :param members: only the first ``members`` networks of an ensemble
        :param frozen: weights detached (gradients reach the inputs only)
        :return: the output and log p(w | inputs, belief) of the w used (None without a bottleneck)
        """
        if not self.use_bottleneck:
            return mlp_forward(self.trunk, th.cat([inputs, belief], dim=-1), members, frozen).float(), None
        mu, log_std = self.w_distribution(inputs, belief, members, frozen)
        if noise is None and sample:
            noise = th.randn_like(mu)
        return self.readout(mu, log_std, inputs, noise, members, frozen)

    def w_distribution(
        self, inputs: th.Tensor, belief: th.Tensor, members: int | None = None, frozen: bool = False
    ) -> tuple[th.Tensor, th.Tensor]:
        """Mean and log-std of the Gaussian under w's tanh, fp32 (see squashed_gaussian)."""
        out = mlp_forward(self.trunk, th.cat([inputs, belief], dim=-1), members, frozen)
        # one cast of the trunk's output under autocast: ops on mixed dtypes cast their bf16 inputs each time
        mu, log_std = out.float().chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def readout(
        self,
        mu: th.Tensor,
        log_std: th.Tensor,
        inputs: th.Tensor,
        noise: th.Tensor | None,
        members: int | None = None,
        frozen: bool = False,
    ) -> tuple[th.Tensor, th.Tensor]:
        """w = tanh(mu + sigma * noise) (its mean for ``noise`` None) and the output from (w, inputs)."""
        w, log_p = squashed_gaussian(mu, log_std, noise)
        if self.bottleneck_reduction == "mean":
            log_p = log_p / self.width
        # (w, inputs) in the dtype the head's first layer runs in: under autocast the concatenation is then not
        # cast again, and it is half the size (unless that layer is narrow and stays fp32)
        dtype = th.float32 if is_narrow(self.head[0]) else compute_dtype(w)
        w, inputs = w.to(dtype), inputs.to(dtype)
        if self.ensemble_size is not None and inputs.dim() == 2:
            inputs = inputs.expand(mu.shape[0], *inputs.shape)
        return mlp_forward(self.head, th.cat([w, inputs], dim=-1), members, frozen).float(), log_p


class ActorOutput(NamedTuple):
    actions: th.Tensor  # squashed to [-1, 1]
    log_prob_w: th.Tensor | None  # log pi1(w | s, b), the bottleneck term
    log_prob_a: th.Tensor  # log pi(a | w, s), tanh-corrected, for the SAC-entropy ablation
    gaussian: th.Tensor | None = None  # pi2's mean and clamped log-std before tanh [B, 2 * action_dim]


class BeliefActor(nn.Module):
    """pi(a | s, b) = int pi1(w | s, b) pi2(a | w, s) dw with a tanh-Gaussian pi2."""

    def __init__(self, obs_dim: int, belief_dim: int, action_dim: int, log_std_min: float = LOG_STD_MIN, **net_kwargs: Any):
        super().__init__()
        if not LOG_STD_MIN <= log_std_min < LOG_STD_MAX:
            raise ValueError(
                f"action_log_std_min must lie in [{LOG_STD_MIN}, {LOG_STD_MAX}) (pi2's log-std is clamped to "
                f"[action_log_std_min, {LOG_STD_MAX}]), got {log_std_min!r}."
            )
        self.net = BottleneckNet(obs_dim, belief_dim, 2 * action_dim, **net_kwargs)
        self.log_std_min = log_std_min
        self.optimizer: th.optim.Optimizer

    def forward(self, obs: th.Tensor, belief: th.Tensor, sample_w: bool = True, deterministic: bool = False) -> ActorOutput:
        out, log_prob_w = self.net(obs, belief, sample=sample_w and not deterministic)
        mean, _ = out.chunk(2, dim=-1)
        return self._act(out, log_prob_w, None if deterministic else th.randn_like(mean))

    def _act(self, out: th.Tensor, log_prob_w: th.Tensor | None, noise: th.Tensor | None) -> ActorOutput:
        """The tanh-Gaussian action from the head's output; ``noise`` None gives its mean (deterministic)."""
        mean, log_std = out.chunk(2, dim=-1)
        log_std = log_std.clamp(self.log_std_min, LOG_STD_MAX)
        actions, log_prob_a = squashed_gaussian(mean, log_std, noise)
        return ActorOutput(actions, log_prob_w, log_prob_a, th.cat([mean, log_std], dim=-1))

    def sampled_and_target(
        self,
        obs: th.Tensor,
        belief: th.Tensor,
        w_noise: th.Tensor | None,
        action_noise: th.Tensor,
        target_obs: th.Tensor | None = None,
        target_belief: th.Tensor | None = None,
    ) -> tuple[ActorOutput, ActorOutput]:
        """
        The actor's two uses in a training step, in one readout of both rows: w sampled (with gradient, at (s, b):
        the actor loss) and w at its mean (no gradient: inside the soft value of the Q target), each with its own
        action noise. The target rows are at (s, b) (SAC v1's V_hat, from the same pass up to the bottleneck; without
        a bottleneck the target reuses the sampled action) or at ``(target_obs, target_belief)`` (SAC v2's, at s').

        :param w_noise: [2n, w] with the n rows of the sampled w, then n rows of zeros (the mean)
        :param action_noise: [2n, action_dim] for the two readouts ([n, action_dim] without a bottleneck or targets
            elsewhere)
        """
        n = obs.shape[0]
        if not self.net.use_bottleneck:
            out, _ = self.net(obs, belief, sample=False)
            sampled = self._act(out, None, action_noise[:n])
            if target_obs is None:
                return sampled, _detached(sampled)
            assert target_belief is not None
            with th.no_grad():
                target_out, _ = self.net(target_obs, target_belief, sample=False)
                return sampled, self._act(target_out, None, action_noise[n:])
        assert w_noise is not None
        mu, log_std = self.net.w_distribution(obs, belief)
        if target_obs is None:
            target_obs, target_mu, target_log_std = obs, mu.detach(), log_std.detach()
        else:
            assert target_belief is not None
            with th.no_grad():
                target_mu, target_log_std = self.net.w_distribution(target_obs, target_belief)
        # The target rows see mu and sigma detached and feed only detached values: no gradient comes from them.
        both = self._act(
            *self.net.readout(th.cat([mu, target_mu]), th.cat([log_std, target_log_std]), th.cat([obs, target_obs]), w_noise),
            action_noise,
        )
        return _applied(both, lambda x: x[:n]), _applied(both, lambda x: x[n:].detach())


def _detached(output: ActorOutput) -> ActorOutput:
    return _applied(output, th.Tensor.detach)


def _applied(output: ActorOutput, fn: Callable[[th.Tensor], th.Tensor]) -> ActorOutput:
    """``fn`` applied to each tensor of ``output``."""
    log_prob_w, gaussian = output.log_prob_w, output.gaussian
    return ActorOutput(
        fn(output.actions),
        None if log_prob_w is None else fn(log_prob_w),
        fn(output.log_prob_a),
        None if gaussian is None else fn(gaussian),
    )


class BeliefCritic(nn.Module):
    """
    Twin Q(s, b, a) and V(s, b), each with its own bottleneck. One optimizer: their losses share no parameters.

    :param fused: the Q networks as one ensemble (``BottleneckNet(ensemble_size=n_critics)``), evaluated in one
        batched pass; False keeps them as separate networks, the plain reference formulation (same values)
    :param value_network: build V (SAC v1's layout); False leaves the Q networks alone (SAC v2's, ``v_net`` None)
    """

    def __init__(
        self,
        obs_dim: int,
        belief_dim: int,
        action_dim: int,
        n_critics: int = 2,
        fused: bool = True,
        value_network: bool = True,
        **net_kwargs: Any,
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
        self.v_net = BottleneckNet(obs_dim, belief_dim, 1, **net_kwargs) if value_network else None
        self.optimizer: th.optim.Optimizer

    def q_values(
        self,
        obs: th.Tensor,
        belief: th.Tensor,
        actions: th.Tensor,
        sample: bool,
        noise: th.Tensor | None = None,
        frozen: bool = False,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        Every Q_j(s, b, a) [n_critics, B, 1] and log p(w_j) of each one's w (same shape; None without a bottleneck).

        :param sample: draw each w (False: their means)
        :param noise: the noise of each Q's w [n_critics, B, w] (drawn when None and ``sample``)
        :param frozen: Q's weights detached (gradients reach the actions and the belief only)
        """
        inputs = th.cat([obs, actions], dim=-1)
        if isinstance(self.q_nets, nn.ModuleList):
            outputs = [
                q_net(inputs, belief, sample, None if noise is None else noise[j], frozen=frozen)
                for j, q_net in enumerate(self.q_nets)
            ]
            log_probs = [log_p for _, log_p in outputs]
            return th.stack([q for q, _ in outputs]), None if log_probs[0] is None else th.stack(log_probs)  # type: ignore[misc]
        return self.q_nets(inputs, belief, sample, noise, frozen=frozen)

    @property
    def q_width(self) -> int:
        """Size of each Q network's bottleneck variable w."""
        q_net = self.q_nets if isinstance(self.q_nets, BottleneckNet) else next(iter(self.q_nets.children()))
        return q_net.width  # type: ignore[return-value]

    def min_q(self, obs: th.Tensor, belief: th.Tensor, actions: th.Tensor, frozen: bool = False) -> th.Tensor:
        """min_j Q_j at the mean of each bottleneck (the form used inside targets and the actor loss) [B, 1]."""
        q_values, _ = self.q_values(obs, belief, actions, sample=False, frozen=frozen)
        return q_values.min(dim=0).values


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
