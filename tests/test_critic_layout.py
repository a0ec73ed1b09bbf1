"""ELUE's critic_layout: SAC v1's V network and target V (the paper) or SAC v2's target Q networks."""

import pytest
import torch as th
from test_fused_update import fixed_batch
from tiny import ENV_ID, TINY

from sb3_elue import ELUE, make_meta_vec_env


def flat(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()]).clone()


def test_v2_has_target_q_networks_and_no_v(tiny_elue, tmp_path):
    v1, v2 = tiny_elue(), tiny_elue(critic_layout="v2")
    assert v1.critic.v_net is not None and v1.policy.vf_target is not None and v1.policy.critic_target is None
    assert v2.critic.v_net is None and v2.policy.vf_target is None
    assert th.equal(flat(v2.policy.critic_target), flat(v2.critic)), "the target starts as a copy of the Q networks"
    before = flat(v2.policy.critic_target)
    v2.learn(150)
    moved = flat(v2.policy.critic_target)
    assert not th.equal(moved, before) and not th.equal(moved, flat(v2.critic)), "a Polyak average, not a copy"
    assert "train/v_loss" not in v2.logger.name_to_value and "train/q_loss" in v2.logger.name_to_value
    v2.save(tmp_path / "v2")
    loaded = ELUE.load(tmp_path / "v2")
    assert loaded.critic_layout == "v2" and loaded.critic.v_net is None
    assert th.equal(flat(loaded.policy.critic_target), moved)
    with pytest.raises(ValueError, match="critic_layout must be one of"):
        tiny_elue(critic_layout="v3")


@pytest.mark.parametrize("ent_coef", [None, 0.1], ids=["bottleneck", "sac-entropy"])
def test_v2_bootstraps_q_from_the_target_q_at_pis_next_action(tiny_elue, ent_coef):
    """The Q loss recomputed from the networks: r + gamma (min_j Q_target_j(s', b', a') - beta log pi), a' ~ pi(s', b')."""
    model = tiny_elue(critic_layout="v2", ent_coef=ent_coef)
    with pytest.warns(UserWarning, match="no gradient step"):
        model.learn(TINY["learning_starts"])
    with th.no_grad():  # a target unlike the Q networks, so that bootstrapping from the wrong one shows
        for p in model.policy.critic_target.parameters():
            p.add_(0.05 * th.randn_like(p))
    batch, beliefs = fixed_batch(model)
    th.manual_seed(0)
    noise = model._update_noise(batch.rewards.shape[0])
    n = batch.rewards.shape[0]
    actor = model.actor.net
    with th.no_grad():
        if ent_coef is None:  # w at its mean at s'; pi2's action sampled with the second half of the noise
            mu, log_std = actor.w_distribution(batch.next_observations, beliefs.next_vf)
            out, log_prob_w = actor.readout(mu, log_std, batch.next_observations, noise.actor_w[n:])
            regulariser = model.betas["pi"] * log_prob_w
        else:
            out, _ = actor(batch.next_observations, beliefs.next_vf, sample=False)
        mean, pre_log_std = out.chunk(2, dim=-1)
        std = pre_log_std.clamp(model.actor.log_std_min, 2.0).exp()
        u = mean + std * noise.actor_a[n:]
        next_action = th.tanh(u)
        if ent_coef is not None:
            log_prob_a = th.distributions.Normal(mean, std).log_prob(u).sum(-1, keepdim=True)
            log_prob_a -= th.log(1 - next_action.square() + 1e-6).sum(-1, keepdim=True)
            regulariser = ent_coef * log_prob_a
        next_q = model.policy.critic_target.min_q(batch.next_observations, beliefs.next_vf, next_action)
        target = model.reward_scale * batch.rewards + model.gamma * (1 - batch.dones) * (next_q - regulariser)
        q_values, _ = model.critic.q_values(batch.observations, beliefs.qf, batch.actions, sample=True, noise=noise.q_w)
        expected = model.critic.n_critics * (q_values - target).square().mean()
    th.manual_seed(0)
    _, logged = model._update_losses(batch, beliefs, model._update_noise(n))
    q_loss = logged["q_loss"]
    if ent_coef is None:
        q_loss = q_loss - model.critic.n_critics * model.betas["qf"] * logged["bottleneck_q"]
    assert float(q_loss.detach()) == pytest.approx(float(expected), rel=1e-5)


def test_v2_adaptation_trains_q_and_its_target_follows_qs_belief(tmp_path):
    env = make_meta_vec_env(ENV_ID, seed=0)
    model = ELUE("BeliefPolicy", env, seed=0, critic_layout="v2", **TINY)
    model.learn(150)
    test_env = make_meta_vec_env(ENV_ID, split="test", seed=1)
    model.adapt(test_env, total_timesteps=80, learning_starts=40, batch_size=32, seed=0, mode="belgrad")
    policy = model.policy
    fixed = policy.initial_belief
    assert not th.equal(policy.adapted_belief["qf"], fixed), "Q's belief copy is trained"
    assert th.equal(policy.adapted_belief["vf"].detach(), fixed), "no V network: its copy gets no gradient"
    target = policy.adapted_belief_target
    assert not th.equal(target, fixed) and not th.equal(target, policy.adapted_belief["qf"].detach())
