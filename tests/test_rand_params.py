"""PEARL's rand-params families (sb3_elue.envs.rand_params): ids, task lists, dynamics-only tasks, the Oracle's vector."""

import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import sb3_elue  # noqa: F401  (registers the ids)
from sb3_elue.baselines import make_oracle_vec_env
from sb3_elue.envs import OBSERVATION_KEY, MetaTaskEnv, make_meta_vec_env
from sb3_elue.envs.rand_params import (
    DEFAULT_EPISODE_STEPS,
    LOG_SCALE_BASES,
    LOG_SCALE_LIMIT,
    RAND_PARAMS,
    HopperRandParamsEnv,
    Walker2dRandParamsEnv,
    make_rand_params,
)

FAMILIES = {
    "sb3_elue/HopperRandParams-v0": (HopperRandParamsEnv, functools.partial(make_rand_params, "hopper"), 11, 41),
    "sb3_elue/Walker2dRandParams-v0": (Walker2dRandParamsEnv, functools.partial(make_rand_params, "walker2d"), 17, 65),
}
IDS = list(FAMILIES)


def v5_reward(info, action) -> float:
    """Hopper-v5's and Walker2d-v5's default reward while healthy: x velocity + 1 - 1e-3 * sum(a ** 2)."""
    return info["x_velocity"] + 1.0 - 1e-3 * float(np.sum(np.square(action, dtype=np.float64)))


def rollout(env: gym.Env, actions: np.ndarray, seed: int = 0):
    """Observations and rewards from ``reset(seed)`` under ``actions`` (no termination expected)."""
    obs, _ = env.reset(seed=seed)
    states, rewards = [obs], []
    for action in actions:
        obs, reward, terminated, _, info = env.step(action)
        assert not terminated
        assert reward == pytest.approx(v5_reward(info, action), rel=1e-9, abs=1e-12)
        states.append(obs)
        rewards.append(reward)
    return np.array(states), np.array(rewards)


@pytest.mark.parametrize("env_id", IDS)
def test_ids_make_through_gym_and_make_meta_vec_env(env_id):
    env_cls, _, obs_dim, _ = FAMILIES[env_id]
    assert gym.spec(env_id).entry_point.startswith("sb3_elue.envs.rand_params:")
    env = gym.make(env_id, split="test", num_tasks=3, seed=0)
    meta = env.unwrapped
    assert isinstance(meta, MetaTaskEnv) and isinstance(meta.env, env_cls) and len(meta.tasks) == 3
    assert meta.env.env.spec.max_episode_steps == DEFAULT_EPISODE_STEPS == 200  # PEARL's max_path_length
    env.reset()
    env.close()
    vec = make_meta_vec_env(env_id, n_envs=2, seed=0, num_tasks=4, max_episode_steps=5)
    obs = vec.reset()
    assert obs[OBSERVATION_KEY].shape == (2, obs_dim)
    dones = [vec.step(np.stack([vec.action_space.sample() for _ in range(2)]))[2] for _ in range(5)]
    assert np.stack(dones).any(axis=0).all()  # every worker's episode ended within its 5 steps
    vec.close()


@pytest.mark.parametrize("env_id", IDS)
def test_check_env(env_id):
    env = FAMILIES[env_id][1](num_tasks=2, max_episode_steps=10, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_task_lists_disjoint_and_reproducible(env_id):
    env_cls, make, _, dim = FAMILIES[env_id]
    train, test = make(max_episode_steps=5), make(split="test", max_episode_steps=5)
    assert (len(train.tasks), len(test.tasks)) == (40, 10)  # PEARL's n_train_tasks, n_eval_tasks

    def keys(env):
        return {tuple(np.round(task.vector(), 9)) for task in env.tasks}

    assert keys(train).isdisjoint(keys(test))
    again = make(split="test", max_episode_steps=5)
    for task, same in zip(test.tasks, again.tasks, strict=True):
        np.testing.assert_array_equal(task.vector(), same.vector())
    assert keys(make(split="test", task_seed=1, max_episode_steps=5)).isdisjoint(keys(test))
    vectors = np.stack([task.vector() for task in train.tasks])
    assert vectors.shape == (40, dim) and env_cls.task_dim() == dim
    assert np.all(np.abs(vectors) <= LOG_SCALE_LIMIT) and vectors.min() < -2.5 and vectors.max() > 2.5
    for env in (train, test, again):
        env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_param_shapes_are_the_models(env_id):
    env_cls = FAMILIES[env_id][0]
    model = gym.make(env_cls.env_id).unwrapped.model
    assert env_cls.param_shapes == {name: getattr(model, name).shape for name in RAND_PARAMS}


@pytest.mark.parametrize("env_id", IDS)
def test_tasks_differ_in_dynamics_only(env_id):
    """Same reset state and actions: different next states per task, the v5 reward formula in each, and a plain v5 env
    with the parameters written by hand reproduces the task exactly (set_task changes the model and nothing else)."""
    env_cls = FAMILIES[env_id][0]
    first, second = env_cls.sample_tasks(2, task_seed=0)
    env = env_cls(first)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(5, *env.action_space.shape)).astype(np.float32)
    states_first, rewards_first = rollout(env, actions)
    env.set_task(second)
    states_second, rewards_second = rollout(env, actions)
    np.testing.assert_array_equal(states_first[0], states_second[0])  # the same reset state
    assert np.abs(states_first[1:] - states_second[1:]).max() > 1e-3
    assert not np.allclose(rewards_first, rewards_second)

    reference = gym.make(env_cls.env_id, disable_env_checker=True)
    model = reference.unwrapped.model
    for name, u in zip(RAND_PARAMS, second, strict=True):
        getattr(model, name)[:] = getattr(model, name) * LOG_SCALE_BASES[name] ** u
    states_reference, rewards_reference = rollout(reference, actions)
    np.testing.assert_array_equal(states_reference, states_second)
    np.testing.assert_array_equal(rewards_reference, rewards_second)


@pytest.mark.parametrize("env_id", IDS)
def test_default_task_restores_the_model_exactly(env_id):
    env_cls = FAMILIES[env_id][0]
    default = gym.make(env_cls.env_id).unwrapped.model
    env = env_cls(env_cls.default_task())
    model = env.unwrapped.model
    tasks = env_cls.sample_tasks(50, task_seed=3)
    for task in tasks + tasks:  # each twice: parameters are default * multiplier, never compounded
        env.set_task(task)
    for name, u in zip(RAND_PARAMS, tasks[-1], strict=True):
        np.testing.assert_array_equal(getattr(model, name), getattr(default, name) * LOG_SCALE_BASES[name] ** u)
    env.set_task(env_cls.default_task())
    for name in RAND_PARAMS:
        np.testing.assert_array_equal(getattr(model, name), getattr(default, name))


def test_set_task_checks_shapes():
    env = HopperRandParamsEnv()
    with pytest.raises(ValueError, match="body_mass"):
        env.set_task(Walker2dRandParamsEnv.default_task())


@pytest.mark.parametrize("env_id", IDS)
def test_oracle_observes_the_log_scales(env_id):
    _, _, obs_dim, dim = FAMILIES[env_id]
    vec = make_oracle_vec_env(env_id, seed=0, num_tasks=2, max_episode_steps=5)
    assert vec.observation_space.shape == (obs_dim + dim,)
    obs = vec.reset()
    meta = vec.envs[0].unwrapped
    task = meta.tasks[meta.task_ids.index(meta.task_id)]
    assert obs.shape == (1, obs_dim + dim)
    np.testing.assert_allclose(obs[0, obs_dim:], task.vector(), rtol=1e-6)
    vec.close()
