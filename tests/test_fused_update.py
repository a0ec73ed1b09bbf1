"""The fused update (twin Q as one batched ensemble, fused Adam) computes what the plain formulation computes: same
losses, gradients and updated parameters (the Q networks' too) on a fixed batch, to float tolerance."""

import numpy as np
import pytest
import torch as th
from tiny import ENV_ID, TINY
from torch import nn

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.networks import EnsembleLinear
from sb3_elue.common.train_logs import new_train_logs
from sb3_elue.elue.policies import NetworkBeliefs


class NoiseStream:
    """``th.randn_like`` replaced by reads from one fixed sequence, so that one [2, B, d] draw (the ensemble) and two
    [B, d] draws (separate networks) get the same numbers, whatever torch's generator does with the shapes."""

    def __init__(self) -> None:
        self.values = th.randn(1_000_000, generator=th.Generator().manual_seed(0))
        self.offset = 0

    def randn_like(self, like: th.Tensor, **_) -> th.Tensor:
        n = like.numel()
        out = self.values[self.offset : self.offset + n].reshape(like.shape).to(like.dtype)
        self.offset += n
        return out


def model(fused: bool, ent_coef: float | None) -> ELUE:
    policy_kwargs = {**TINY["policy_kwargs"], "fused_critics": fused, "optimizer_kwargs": {"fused": fused}}
    env = make_meta_vec_env(ENV_ID, seed=0)
    return ELUE("BeliefPolicy", env, seed=0, ent_coef=ent_coef, **{**TINY, "policy_kwargs": policy_kwargs})


def copy_plain_into_fused(plain: ELUE, fused: ELUE) -> None:
    """Every parameter of ``plain`` into ``fused``; member i of each EnsembleLinear gets Q_i's nn.Linear."""
    fused_state = fused.policy.state_dict()
    for key, value in plain.policy.state_dict().items():
        if not key.startswith("critic.q_nets."):
            fused_state[key] = value.clone()
    fused.policy.load_state_dict(fused_state)
    ensemble_layers = [m for m in fused.critic.q_nets.modules() if isinstance(m, EnsembleLinear)]
    for i, q_net in enumerate(plain.critic.q_nets):
        linears = [m for m in q_net.modules() if isinstance(m, nn.Linear)]
        assert len(linears) == len(ensemble_layers)
        with th.no_grad():
            for linear, layer in zip(linears, ensemble_layers, strict=True):
                layer.weight[i].copy_(linear.weight.T)
                layer.bias[i, 0].copy_(linear.bias)


def q_tensors(model: ELUE, grad: bool) -> list[th.Tensor]:
    """The Q networks' parameters (or gradients) as [member, ...] in nn.Linear's layout (weight [out, in], bias [out])."""

    def of(tensor: th.Tensor) -> th.Tensor:
        return tensor.grad if grad else tensor.detach()

    if isinstance(model.critic.q_nets, nn.ModuleList):
        per_member = [[m for m in q.modules() if isinstance(m, nn.Linear)] for q in model.critic.q_nets]
        return [
            th.stack([of(getattr(layers[k], name)) for layers in per_member])
            for k in range(len(per_member[0]))
            for name in ("weight", "bias")
        ]
    tensors = []
    for layer in (m for m in model.critic.q_nets.modules() if isinstance(m, EnsembleLinear)):
        tensors += [of(layer.weight).transpose(1, 2), of(layer.bias)[:, 0]]
    return tensors


def other_gradients(model: ELUE) -> dict[str, th.Tensor]:
    return {
        name: p.grad
        for name, p in model.policy.named_parameters()
        if not name.startswith("critic.q_nets.") and p.grad is not None
    }


@pytest.mark.parametrize("ent_coef", [None, 0.1], ids=["bottleneck", "sac-entropy"])
def test_fused_update_equals_plain_update(monkeypatch, ent_coef):
    plain, fused = model(False, ent_coef), model(True, ent_coef)
    with pytest.warns(UserWarning, match="no gradient step"):
        plain.learn(TINY["learning_starts"])  # data only: no gradient step before learning_starts
    copy_plain_into_fused(plain, fused)
    np.random.seed(0)
    batch = plain.replay_buffer.sample_tasks(plain.replay_buffer.task_ids()[:2], 16)
    flat = type(batch)(*(x.reshape(32, x.shape[-1]) for x in batch))
    belief = plain.policy.empty_belief(32) + 0.1 * th.randn(32, plain.policy.belief_dim)
    beliefs = NetworkBeliefs(belief, belief, belief, belief.flip(0))

    results = []
    for algo in (plain, fused):
        stream = NoiseStream()
        monkeypatch.setattr(th, "randn_like", stream.randn_like)
        logs = new_train_logs()
        algo.update_networks(flat, beliefs, logs)
        monkeypatch.undo()
        q_grads, q_params = q_tensors(algo, grad=True), q_tensors(algo, grad=False)
        results.append((logs, q_grads, other_gradients(algo), algo.policy.state_dict(), q_params))
    plain_logs, plain_q, plain_other, plain_params, plain_q_params = results[0]
    fused_logs, fused_q, fused_other, fused_params, fused_q_params = results[1]

    assert plain_logs.keys() == fused_logs.keys()
    for key in plain_logs:
        th.testing.assert_close(th.stack(fused_logs[key]), th.stack(plain_logs[key]), msg=key)
    for plain_grad, fused_grad in zip(plain_q, fused_q, strict=True):
        th.testing.assert_close(fused_grad, plain_grad, atol=1e-6, rtol=1e-5)
    assert plain_other.keys() == fused_other.keys()
    for name in plain_other:
        th.testing.assert_close(fused_other[name], plain_other[name], atol=1e-6, rtol=1e-5, msg=name)
    # after the Adam step: the fused kernel and the per-parameter loop give the same update, the ensemble's included
    for name in (n for n in plain_params if not n.startswith("critic.q_nets.")):
        th.testing.assert_close(fused_params[name], plain_params[name], atol=1e-6, rtol=1e-5, msg=name)
    assert len(plain_q_params) == len(fused_q_params) > 0
    for plain_param, fused_param in zip(plain_q_params, fused_q_params, strict=True):
        th.testing.assert_close(fused_param, plain_param, atol=1e-6, rtol=1e-5)
