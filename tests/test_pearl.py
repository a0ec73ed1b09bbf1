"""PEARL, the baseline, beyond the SB3 contract (tests/test_contract.py): it learns PointGoal, PEARL's posterior and
collection rules, the recent-data buffer, PEARLOrg / PEARLGrad meta-test adaptation and its RL Zoo entry."""

import inspect
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from rl_zoo3.utils import ALGOS
from tiny import ENV_ID, PEARL_TINY

from sb3_elue import PEARL, PEARLPolicy, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.demo import PEARL_POINT_GOAL_HYPERPARAMS
from sb3_elue.hyperparams import ZOO_CONFIGS
from sb3_elue.pearl.buffers import PEARLReplayBuffer
from sb3_elue.zoo import convert_pearl_params, register, sample_pearl_params

ZOO_KEYS = {"n_timesteps", "env_kwargs", "monitor_kwargs", "n_envs", "normalize", "env_wrapper", "frame_stack", "callback"}
LEARNING_STEPS = 6000
N_TEST_TASKS = 10


def flat(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()]).clone()


@pytest.fixture(scope="module")
def trained_tiny(tmp_path_factory, tiny_pearl) -> Path:
    model = tiny_pearl()
    model.learn(200)
    path = tmp_path_factory.mktemp("pearl") / "pearl_tiny.zip"
    model.save(path)
    return path


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_learns_point_goal():
    """Trained PEARL beats its untrained self on held-out tasks, in the prior episode and in the posterior one."""
    model = PEARL("PEARLPolicy", make_meta_vec_env(ENV_ID, seed=0), seed=0, **PEARL_POINT_GOAL_HYPERPARAMS)
    test_env = make_meta_vec_env(ENV_ID, split="test", seed=1)
    untrained = evaluate_meta(model, test_env, N_TEST_TASKS, episodes_per_task=2)
    model.learn(LEARNING_STEPS)
    trained = evaluate_meta(model, test_env, N_TEST_TASKS, episodes_per_task=2)
    report = f"returns per episode of a trial: untrained {untrained.mean.round(2)}, trained {trained.mean.round(2)}"
    assert trained.mean[0] > untrained.mean[0] + 3.0, report
    assert trained.mean[1] > untrained.mean[1] + 3.0, report


def test_posterior_online_sums_equal_the_product_of_gaussians(tiny_pearl):
    """Running sums in predict's state give the product of the per-transition factors, the prior when empty."""
    encoder = tiny_pearl().policy.encoder
    transitions = th.randn(1, 7, 2 * 2 + 2 + 1)
    with th.no_grad():
        mu_raw, raw_variance = encoder.net(transitions).chunk(2, dim=-1)
        variances = th.nn.functional.softplus(raw_variance)
        expected_variance = 1.0 / (1.0 / variances).sum(dim=1)
        expected_mean = expected_variance * (mu_raw / variances).sum(dim=1)
        mean, variance = encoder.context_posterior(transitions)
        precision, weighted = encoder.natural_parameters(transitions)
        online = encoder.posterior(precision.sum(1), weighted.sum(1), th.tensor([[7.0]]))
        empty = encoder.posterior(th.zeros(1, 3), th.zeros(1, 3), th.zeros(1, 1))
    th.testing.assert_close(mean, expected_mean)
    th.testing.assert_close(variance, expected_variance)
    th.testing.assert_close(online[0], expected_mean)
    th.testing.assert_close(empty[0], th.zeros(1, 3))
    th.testing.assert_close(empty[1], th.ones(1, 3))


def test_predict_state_is_the_posterior_sums_and_z(tiny_pearl):
    model = tiny_pearl()
    obs, _ = gym.make(ENV_ID, split="test", seed=1).reset()
    _, state = model.predict(obs)
    assert len(state) == 4 and state[2].shape == (1, 1) and state[2][0, 0] == 0.0  # new task: empty context
    vec = make_meta_vec_env(ENV_ID, n_envs=4, seed=0)
    _, states = model.predict(vec.reset(), episode_start=np.ones(4, dtype=bool), deterministic=True)
    assert [s.shape for s in states] == [(4, 3), (4, 3), (4, 1), (4, 3)]
    np.testing.assert_array_equal(states[3], 0.0)  # deterministic z from the prior: its mean


def test_z_is_drawn_at_episode_starts_and_held_within_episodes(tiny_pearl):
    """Context accumulates over the trial and resets on a new task; z changes only where an episode starts."""
    model = tiny_pearl()
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0, episodes_per_task=2)
    obs, state, episode_start = vec.reset(), None, np.array([True])
    counts, zs = [], []
    for _ in range(45):  # two 20-step episodes make a trial, then a new task
        action, state = model.predict(obs, state=state, episode_start=episode_start)
        counts.append(int(state[2][0, 0]))
        zs.append(state[3][0].copy())
        obs, _, episode_start, _ = vec.step(action)
    assert counts[:3] == [0, 1, 2] and counts[20] == 20 and counts[40] == 0
    changes = [t for t in range(1, 45) if not np.array_equal(zs[t], zs[t - 1])]
    assert changes == [20, 40], "z is drawn at each episode start (the second episode's from the posterior)"


def test_learn_passes_episode_starts_and_fills_both_buffers(tiny_pearl):
    model = tiny_pearl(context_buffer_size=15)
    calls = []
    predict = model.policy.predict

    def spy(observation, state=None, episode_start=None, deterministic=False):
        calls.append(bool(episode_start[0]))
        return predict(observation, state, episode_start, deterministic)

    model.policy.predict = spy  # type: ignore[method-assign]
    before = flat(model.policy)
    model.learn(100)
    assert [t for t, start in enumerate(calls) if start] == [0, 20, 40, 60, 80]
    assert not th.equal(before, flat(model.policy)), "training must change the parameters"
    buffer = model.replay_buffer
    assert isinstance(buffer, PEARLReplayBuffer) and buffer.size() == 100
    assert all(buffer.context_buffer.task_size(t) == min(15, buffer.task_size(t)) for t in buffer.task_ids())


def test_save_load_keeps_the_context_settings(trained_tiny):
    loaded = PEARL.load(trained_tiny, env=make_meta_vec_env(ENV_ID, n_envs=2, seed=0))
    assert loaded.context_size == PEARL_TINY["context_size"]
    assert loaded.replay_buffer_kwargs["context_buffer_size"] == PEARL_TINY["context_buffer_size"]


@pytest.mark.parametrize("mode", list(PEARL.adaptation_modes))
def test_adapt_modes(trained_tiny, mode):
    test_env = make_meta_vec_env(ENV_ID, split="test", seed=1)
    model = PEARL.load(trained_tiny, env=test_env)
    encoder, actor, critic = flat(model.encoder), flat(model.actor), flat(model.critic)
    result = model.adapt(test_env, total_timesteps=80, mode=mode.upper(), learning_starts=40, batch_size=16, seed=0)
    np.testing.assert_array_equal(result.timesteps, [20, 40, 60, 80])
    assert result.mode == mode and result.returns.shape == (4,) and np.all(result.returns < 0)
    assert th.equal(flat(model.encoder), encoder), "the encoder is frozen in meta-testing"
    if mode == "pearlorg":  # the posterior only
        assert th.equal(flat(model.actor), actor) and th.equal(flat(model.critic), critic)
    else:
        assert not th.equal(flat(model.actor), actor) and not th.equal(flat(model.critic), critic)


def test_unknown_adapt_mode_lists_the_valid_ones(trained_tiny):
    model = PEARL.load(trained_tiny)
    with pytest.raises(ValueError, match=r"pearlorg.*pearlgrad"):
        model.adapt(make_meta_vec_env(ENV_ID, split="test", seed=1), total_timesteps=10, mode="belgrad")


def test_zoo_config_and_search_space():
    register()
    assert ALGOS["pearl"] is PEARL
    with open(ZOO_CONFIGS / "pearl.yml") as file:
        config = yaml.safe_load(file)  # as the zoo reads it
    assert {"default", ENV_ID, "sb3_elue/ML1-pick-place-v3"} <= set(config)
    for env_id, hyperparams in config.items():
        assert hyperparams["policy"] == "PEARLPolicy", env_id
        assert not set(hyperparams) - ZOO_KEYS - set(inspect.signature(PEARL).parameters), env_id
        assert not set(eval(hyperparams["policy_kwargs"])) - set(inspect.signature(PEARLPolicy).parameters), env_id
        assert hyperparams["batch_size"] % hyperparams["meta_batch_size"] == 0, env_id

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(10):
        trial = study.ask()
        hyperparams = sample_pearl_params(trial, n_actions=2, n_envs=1, additional_args={})
        assert hyperparams["batch_size"] % hyperparams["meta_batch_size"] == 0
        assert convert_pearl_params(trial.params) == hyperparams
        study.tell(trial, 0.0)
