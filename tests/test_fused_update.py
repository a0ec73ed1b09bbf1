"""
The fast paths of the update compute what the plain formulation computes, on fixed data, to float tolerance:

- the fused update (twin Q as one batched ensemble, one fused Adam kernel for all of pi's, Q's and V's parameters)
  against separate Q networks and Adam's per-parameter loop: same losses, gradients and updated parameters. An
  update draws all of its noise in one call (``ELUE._update_noise``) in a layout both formulations read, so seeding
  torch gives both the same numbers;
- the actor's one readout of (sampled w; mean of w) against its two readouts;
- the contexts gathered as flat rows (and padded) against the padded contexts masked.
"""

import numpy as np
import pytest
import torch as th
from tiny import ENV_ID, TINY
from torch import nn

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.fused_adam import fused_adam_step
from sb3_elue.common.networks import EnsembleLinear
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.common.train_logs import new_train_logs
from sb3_elue.elue.embedding import embedding_loss, embedding_loss_of_rows
from sb3_elue.elue.policies import NetworkBeliefs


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


def fixed_batch(model: ELUE) -> tuple[TaskBatch, NetworkBeliefs]:
    """32 transitions of two tasks and beliefs that differ per network (as the adapted copies of meta-test)."""
    np.random.seed(0)
    batch = model.replay_buffer.sample_tasks(model.replay_buffer.task_ids()[:2], 16).merge_tasks()
    generator = th.Generator().manual_seed(0)
    pi, qf, vf = (
        model.policy.empty_belief(32) + 0.1 * th.randn(32, model.policy.belief_dim, generator=generator) for _ in range(3)
    )
    return batch, NetworkBeliefs(pi, qf, vf, vf.flip(0))


@pytest.mark.parametrize("ent_coef", [None, 0.1], ids=["bottleneck", "sac-entropy"])
def test_fused_update_equals_plain_update(ent_coef):
    """Two updates: the first creates Adam's state, the second runs both networks' steps as one fused kernel."""
    plain, fused = model(False, ent_coef), model(True, ent_coef)
    with pytest.warns(UserWarning, match="no gradient step"):
        plain.learn(TINY["learning_starts"])  # data only: no gradient step before learning_starts
    copy_plain_into_fused(plain, fused)
    flat, beliefs = fixed_batch(plain)

    results = []
    for algo in (plain, fused):
        logs = new_train_logs()
        for seed in (0, 1):
            th.manual_seed(seed)
            algo.update_networks(flat, beliefs, logs)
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
    # after the Adam steps: the fused kernel and the per-parameter loop give the same update, the ensemble's included
    for name in (n for n in plain_params if not n.startswith("critic.q_nets.")):
        th.testing.assert_close(fused_params[name], plain_params[name], atol=1e-6, rtol=1e-5, msg=name)
    assert len(plain_q_params) == len(fused_q_params) > 0
    for plain_param, fused_param in zip(plain_q_params, fused_q_params, strict=True):
        th.testing.assert_close(fused_param, plain_param, atol=1e-6, rtol=1e-5)


def test_one_fused_adam_step_for_several_optimizers_is_each_ones_step():
    generator = th.Generator().manual_seed(0)
    shapes = [(3, 5), (5,), (2, 4, 4), (7,)]
    params = [nn.Parameter(th.randn(shape, generator=generator)) for shape in shapes]
    copies = [nn.Parameter(p.detach().clone()) for p in params]
    optimizers = [th.optim.Adam(group, lr=1e-2, fused=True) for group in (params[:2], params[2:])]
    references = [th.optim.Adam(group, lr=1e-2, fused=True) for group in (copies[:2], copies[2:])]
    for step in range(3):
        grads = [th.randn(shape, generator=generator) for shape in shapes]
        for p, q, grad in zip(params, copies, grads, strict=True):
            p.grad, q.grad = grad.clone(), grad.clone()
        # the first step creates the state: fused_adam_step leaves it to Optimizer.step
        assert fused_adam_step(optimizers) == (step > 0)
        if step == 0:
            for optimizer in optimizers:
                optimizer.step()
        for reference in references:
            reference.step()
        for p, q in zip(params, copies, strict=True):
            assert th.equal(p, q)
    assert not fused_adam_step([th.optim.Adam(copies, lr=1e-2, foreach=True)]), "only fused Adams are merged"
    assert not fused_adam_step([optimizers[0], th.optim.Adam(copies[2:], lr=1e-3, fused=True)]), "one lr for all"


def test_one_readout_of_the_actor_equals_its_two_readouts():
    """sampled_and_target's single head pass over (sampled w; mean of w): the values and gradients of two passes."""
    algo = model(True, None)
    generator = th.Generator().manual_seed(0)
    obs, belief = (
        th.randn(8, algo.policy.obs_dim, generator=generator),
        th.randn(8, algo.policy.belief_dim, generator=generator),
    )
    w_noise = th.cat([th.randn(8, algo.actor.net.width, generator=generator), th.zeros(8, algo.actor.net.width)])
    action_noise = th.randn(16, algo.policy.action_dim, generator=generator)
    actor, net = algo.actor, algo.actor.net

    sampled, target = actor.sampled_and_target(obs, belief, w_noise, action_noise)
    (sampled.log_prob_w.mean() + sampled.actions.square().mean()).backward()
    one_pass = {name: p.grad.clone() for name, p in actor.named_parameters()}
    actor.zero_grad()
    mu, log_std = net.w_distribution(obs, belief)
    reference = actor._act(*net.readout(mu, log_std, obs, w_noise[:8]), action_noise[:8])
    with th.no_grad():
        reference_target = actor._act(*net.readout(mu, log_std, obs, None), action_noise[8:])
    (reference.log_prob_w.mean() + reference.actions.square().mean()).backward()

    for ours, theirs in ((sampled, reference), (target, reference_target)):
        for a, b in zip(ours, theirs, strict=True):
            th.testing.assert_close(a, b)
    assert not any(x.requires_grad for x in target)
    for name, p in actor.named_parameters():
        th.testing.assert_close(one_pass[name], p.grad, msg=name)


@pytest.mark.parametrize("target", ["context", "held_out"])
def test_flat_context_rows_are_the_masked_padded_contexts(target):
    """
    The embedding step and the beliefs gather only the k_i rows of each context (sample_task_prefixes): the same
    rows, hence the same loss, as the padded contexts masked (embedding_loss).
    """
    algo = model(True, None)
    with pytest.warns(UserWarning, match="no gradient step"):
        algo.learn(TINY["learning_starts"])
    buffer, tasks = algo.replay_buffer, algo.replay_buffer.task_ids()
    lengths = np.array([3, 0, 8, 1][: len(tasks)])
    np.random.seed(1)
    padded = buffer.sample_tasks(tasks, 8)
    np.random.seed(1)
    rows = buffer.sample_task_prefixes(tasks, 8, lengths)
    mask = th.as_tensor(np.arange(8) < lengths[:, None], dtype=th.float32).unsqueeze(-1)
    for field, flat in zip(padded, rows, strict=True):
        assert th.equal(flat, field[mask.squeeze(-1) > 0])

    lengths = np.maximum(lengths, 1)  # a context of the embedding step holds at least one transition
    mask = th.as_tensor(np.arange(8) < lengths[:, None], dtype=th.float32).unsqueeze(-1)
    context, targets = padded.transitions(), None if target == "context" else padded.transitions().flip(1)
    task_of_row = th.as_tensor(np.repeat(np.arange(len(tasks)), lengths))
    flat_context = context[mask.squeeze(-1) > 0]
    flat_targets = None if targets is None else targets[mask.squeeze(-1) > 0]
    th.manual_seed(0)
    expected = embedding_loss(algo.embedding, context, mask, algo.kl_weight, "mean", targets)
    th.manual_seed(0)
    ours = embedding_loss_of_rows(
        algo.embedding, flat_context, task_of_row, mask.sum(dim=1), algo.kl_weight, "mean", flat_targets
    )
    for a, b in zip(ours, expected, strict=True):
        th.testing.assert_close(a, b)
