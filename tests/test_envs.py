"""
The task families: the MetaTaskEnv contract, seeding, splits, vectorisation, the MuJoCo and Meta-World specifics and
argument checks (the ids: test_env_ids.py; rendering: test_rendering.py).
"""

import pickle
import subprocess
import sys
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import metaworld
import numpy as np
import pytest
from gymnasium import spaces
from metaworld.types import Task
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import SubprocVecEnv

import sb3_elue  # noqa: F401  (registers the ids)
from sb3_elue.envs import (
    CONTRACT_KEYS,
    NEW_TASK_KEY,
    OBSERVATION_KEY,
    TRANSITION_KEY,
    MetaTaskEnv,
    make_meta_vec_env,
)
from sb3_elue.envs.meta_env import split_transition
from sb3_elue.envs.metaworld import ML1_ENV_NAMES, make_ml1, make_ml10
from sb3_elue.envs.mujoco import ANT_DIRECTIONS, make_ant_fwd_back, make_half_cheetah_vel, make_humanoid_dir
from sb3_elue.envs.point import PointGoalEnv, make_point_goal, make_point_rotation

EPISODE_STEPS = 15  # short episodes keep the contract checks fast

FAMILIES: dict[str, Callable[..., MetaTaskEnv]] = {
    "PointGoal": make_point_goal,
    "ML1-reach": lambda **kwargs: make_ml1("reach-v3", **kwargs),
    "HalfCheetahVel": make_half_cheetah_vel,
    "AntFwdBack": make_ant_fwd_back,
    "HumanoidDir": make_humanoid_dir,
}
FIXED_TASKS = {"AntFwdBack"}  # the benchmark's two tasks, the same in both splits and for every task_seed


def task_key(task: Any) -> tuple:
    """A hashable view of a task: Meta-World's goal/object vector, or the task's values."""
    values = pickle.loads(task.data)["rand_vec"] if isinstance(task, Task) else task
    return tuple(np.round(np.atleast_1d(np.asarray(values, dtype=np.float64)), 6))


def task_sequence(env: MetaTaskEnv, n_resets: int = 12) -> list[int]:
    return [env.reset()[1]["task_id"] for _ in range(n_resets)]


def make_family(family: str, **kwargs: Any) -> MetaTaskEnv:
    return FAMILIES[family](episodes_per_task=2, seed=0, max_episode_steps=EPISODE_STEPS, task_sampling="cycle", **kwargs)


@pytest.fixture(scope="module")
def envs() -> dict[str, MetaTaskEnv]:
    """One train env per family, shared by the tests that do not depend on its state."""
    envs = {family: make_family(family) for family in FAMILIES}
    yield envs
    for env in envs.values():
        env.close()


@pytest.fixture(scope="module")
def ml10() -> MetaTaskEnv:
    env = make_ml10(num_tasks=2, episodes_per_task=1, seed=0, max_episode_steps=5, task_sampling="cycle")
    yield env
    env.close()


def check_obs(env: MetaTaskEnv, obs: dict[str, np.ndarray]) -> None:
    assert set(obs) == set(CONTRACT_KEYS)
    for key, value in obs.items():
        assert value.dtype == np.float32, key
        assert value.shape == env.observation_space[key].shape, key
    assert env.observation_space.contains(obs)


def check_contract(env: MetaTaskEnv, n_episodes: int = 4) -> None:
    """Run ``n_episodes`` on a fresh env with random actions; check every observation and info against the contract."""
    per_task = env.episodes_per_task
    low, high = env.action_space.low, env.action_space.high
    env.action_space.seed(0)
    last_transition = terminal_obs = None
    for episode in range(n_episodes):
        obs, info = env.reset(seed=0 if episode == 0 else None)
        check_obs(env, obs)
        first_of_task = episode % per_task == 0
        assert obs[NEW_TASK_KEY][0] == float(first_of_task)
        assert info["episode_in_task"] == episode % per_task
        assert info["task_id"] == episode // per_task  # "cycle" sampling: task 0, then task 1
        assert isinstance(info["is_success"], bool)
        if first_of_task:
            assert not obs[TRANSITION_KEY].any()
        else:  # the previous episode's last transition, whose s' is the true terminal observation
            np.testing.assert_array_equal(obs[TRANSITION_KEY], last_transition)
            np.testing.assert_array_equal(split_transition(obs[TRANSITION_KEY], env.obs_dim, env.action_dim)[3], terminal_obs)
        state, steps, terminated, truncated = obs[OBSERVATION_KEY], 0, False, False
        while not (terminated or truncated):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, info = env.step(action)
            check_obs(env, obs)
            assert obs[NEW_TASK_KEY][0] == 0.0
            s, a, r, s_next = split_transition(obs[TRANSITION_KEY], env.obs_dim, env.action_dim)
            np.testing.assert_array_equal(s, state)
            np.testing.assert_allclose(a, 2.0 * (action - low) / (high - low) - 1.0, atol=1e-6)
            assert r == np.float32(reward) and np.isfinite(reward)
            np.testing.assert_array_equal(s_next, obs[OBSERVATION_KEY])
            assert (info["task_id"], info["episode_in_task"]) == (episode // per_task, episode % per_task)
            assert isinstance(info["is_success"], bool)
            state, last_transition, steps = obs[OBSERVATION_KEY], obs[TRANSITION_KEY], steps + 1
            assert steps <= EPISODE_STEPS
        assert truncated == (steps == EPISODE_STEPS)  # the time limit is reported as truncation, not termination
        terminal_obs = state


@pytest.mark.parametrize("family", FAMILIES)
def test_contract(family):
    env = make_family(family)
    check_contract(env)
    env.close()


@pytest.mark.parametrize("family", FAMILIES)
def test_check_env(envs, family):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(envs[family])


@pytest.mark.parametrize("family", FAMILIES)
def test_seeding(family):
    make = FAMILIES[family]
    first, again, other = (make(episodes_per_task=1, seed=s, max_episode_steps=EPISODE_STEPS) for s in (3, 3, 4))
    assert task_sequence(first) == task_sequence(again)
    assert task_sequence(first, 30) != task_sequence(other, 30)


@pytest.mark.parametrize("family", FAMILIES)
def test_task_seed_changes_tasks(family):
    if family in FIXED_TASKS:
        pytest.skip(f"{family} has fixed tasks: task_seed has no effect")
    make = FAMILIES[family]
    tasks = [make(task_seed=s, num_tasks=5, max_episode_steps=EPISODE_STEPS).tasks for s in (0, 1)]
    assert {task_key(t) for t in tasks[0]}.isdisjoint(task_key(t) for t in tasks[1])


@pytest.mark.parametrize("family", FAMILIES)
def test_train_test_disjoint(envs, family):
    if family in FIXED_TASKS:
        pytest.skip(f"{family} trains and tests on the same tasks (the benchmark's definition)")
    train = envs[family]
    test = make_family(family, split="test")
    assert len(test.tasks) > 0
    assert {task_key(t) for t in train.tasks}.isdisjoint(task_key(t) for t in test.tasks)


def test_ant_fwd_back_splits_are_the_two_directions():
    for split in ("train", "test"):
        assert make_ant_fwd_back(split=split, max_episode_steps=EPISODE_STEPS).tasks == list(ANT_DIRECTIONS)


@pytest.mark.parametrize("family", ["PointGoal", "ML1-reach"])
def test_vec_env_shares_tasks_and_seeds(family):
    make = FAMILIES[family]
    vec_env = make_meta_vec_env(make, n_envs=2, seed=5, num_tasks=6, episodes_per_task=1, max_episode_steps=3)
    vec_env.reset()
    assert vec_env.get_attr("np_random_seed") == [5, 6]
    seen: list[set[int]] = [set(), set()]
    for _ in range(60):
        _, _, _, infos = vec_env.step(np.stack([vec_env.action_space.sample() for _ in range(2)]))
        for worker, info in enumerate(infos):
            seen[worker].add(info["task_id"])
    assert seen[0] and seen[1] and seen[0].isdisjoint(seen[1])
    assert seen[0] | seen[1] <= set(range(6))
    vec_env.close()


def test_subproc_vec_env_smoke():
    vec_env = make_meta_vec_env(
        "sb3_elue/PointGoal-v0",
        n_envs=2,
        seed=0,
        vec_env_cls=SubprocVecEnv,
        num_tasks=4,
        vec_env_kwargs={"start_method": "fork"},  # forkserver would re-import torch in each worker (seconds)
    )
    obs = vec_env.reset()
    assert set(obs) == set(CONTRACT_KEYS) and obs[OBSERVATION_KEY].shape == (2, 2)
    for _ in range(5):
        obs, rewards, _, infos = vec_env.step(np.zeros((2, 2), dtype=np.float32))
    assert obs[TRANSITION_KEY].shape == (2, 7) and np.all(np.isfinite(rewards))
    assert all("task_id" in info for info in infos)
    vec_env.close()


# ---------------------------------------------------------------- MuJoCo families
@pytest.mark.parametrize(
    ("family", "expected"),
    [
        ("HalfCheetahVel", lambda task, a, info: -abs(info["x_velocity"] - task) - 0.05 * np.sum(a**2)),
        (
            "AntFwdBack",
            lambda task, a, info: task * info["x_velocity"] + 1.0 - 0.5 * np.sum(a**2) + info["reward_contact"],
        ),
        (
            "HumanoidDir",
            lambda task, a, info: (
                1.25 * (np.cos(task) * info["x_velocity"] + np.sin(task) * info["y_velocity"])
                + 5.0
                - 0.1 * np.sum(a**2)
                + info["reward_contact"]
            ),
        ),
    ],
)
def test_mujoco_task_rewards(envs, family, expected):
    """PEARL's rewards, recomputed from the v5 env's info with PEARL's weights, for two different tasks."""
    meta = envs[family]
    for index in (0, 1):
        meta.reset(options={"task": index})
        action = 0.5 * meta.action_space.high
        _, reward, terminated, _, info = meta.step(action)
        assert not terminated  # healthy after one step, so the alive bonus is paid
        assert reward == pytest.approx(expected(meta.tasks[index], action.astype(np.float64), info), rel=1e-6, abs=1e-9)


# ---------------------------------------------------------------- Meta-World specifics
def test_ml1_ids_cover_metaworld():
    assert set(ML1_ENV_NAMES) == set(metaworld.ML1.ENV_NAMES)
    for name in ML1_ENV_NAMES:
        spec = gym.spec(f"sb3_elue/ML1-{name}")
        assert spec.entry_point == "sb3_elue.envs.metaworld:make_ml1" and spec.kwargs == {"task_name": name}
    assert gym.spec("sb3_elue/ML10").entry_point == "sb3_elue.envs.metaworld:make_ml10"
    assert gym.spec("sb3_elue/ML45").entry_point == "sb3_elue.envs.metaworld:make_ml45"


def test_ml1_gym_make_truncates_at_150():
    env = gym.make("sb3_elue/ML1-reach-v3", split="test", num_tasks=5, seed=1)
    meta = env.unwrapped
    assert isinstance(meta, MetaTaskEnv) and len(meta.tasks) == 5
    env.reset()
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert not terminated and "success" in info and steps <= 150
    assert steps == 150
    env.close()


def test_ml1_new_task_takes_effect_on_reset(envs):
    meta = envs["ML1-reach"]
    for index in (0, 1):
        meta.reset(options={"task": index})
        goal = pickle.loads(meta.tasks[index].data)["rand_vec"][-3:]  # reach's task vector is (object, goal)
        np.testing.assert_allclose(meta.env.sawyer_env._target_pos, goal)


def test_ml10_switches_env_class(ml10):
    obs, info = ml10.reset()
    assert ml10.env.env_name == "reach-v3" and info["task_id"] == 0
    first_env = ml10.env.sawyer_env
    for _ in range(5):
        ml10.step(ml10.action_space.sample())
    obs, info = ml10.reset()
    assert ml10.env.env_name == "push-v3" and info["task_id"] == 1
    assert ml10.env.sawyer_env is not first_env and type(ml10.env.sawyer_env).__name__ == "SawyerPushEnvV3"
    assert obs[NEW_TASK_KEY][0] == 1.0 and not obs[TRANSITION_KEY].any()
    check_obs(ml10, obs)
    obs, *_ = ml10.step(ml10.action_space.sample())
    check_obs(ml10, obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(ml10)


def test_ml10_tasks_round_robin_and_disjoint_classes():
    train_classes = list(metaworld.env_dict.ML10_V3["train"])
    tasks = make_ml10(num_tasks=20, max_episode_steps=EPISODE_STEPS).tasks
    assert [t.env_name for t in tasks[:10]] == train_classes == [t.env_name for t in tasks[10:]]
    test = make_ml10(split="test", max_episode_steps=EPISODE_STEPS)
    assert len(test.tasks) == 250
    assert {t.env_name for t in test.tasks}.isdisjoint(train_classes)


# ---------------------------------------------------------------- argument and env checks
def test_unknown_ml1_task_suggests_close_matches():
    with pytest.raises(ValueError, match="pick-place-v3"):
        make_ml1("pick-plce-v3")


@pytest.mark.parametrize("family", FAMILIES)
def test_bad_split(family):
    with pytest.raises(ValueError, match="split"):
        FAMILIES[family](split="validation")


@pytest.mark.parametrize(
    ("make", "num_tasks", "available"),
    [
        (lambda n: make_ml1("reach-v3", num_tasks=n), 51, 50),
        (lambda n: make_half_cheetah_vel(num_tasks=n), 41, 40),
        (lambda n: make_ant_fwd_back(num_tasks=n), 3, 2),
        (lambda n: make_point_goal(split="test", num_tasks=n), 25, 24),
        (lambda n: make_point_rotation(split="test", num_tasks=n), 25, 24),
    ],
)
def test_too_many_tasks(make, num_tasks, available):
    with pytest.raises(ValueError, match=f"has {available} "):
        make(num_tasks)


def test_metaworld_episode_length_limit():
    with pytest.raises(ValueError, match="500"):
        make_ml1("reach-v3", max_episode_steps=501)


class _DiscreteActionEnv(PointGoalEnv):
    def __init__(self):
        super().__init__()
        self.action_space = spaces.Discrete(4)


class _NaNRewardEnv(PointGoalEnv):
    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float("nan"), terminated, truncated, info


def test_non_box_space_rejected():
    with pytest.raises(TypeError, match="flat Box action"):
        MetaTaskEnv(_DiscreteActionEnv(), tasks=[(1.0, 0.0)])


def test_env_without_set_task_rejected():
    with pytest.raises(TypeError, match="set_task"):
        MetaTaskEnv(gym.make("Pendulum-v1"), tasks=[None])


def test_nan_reward_names_step_and_task():
    env = MetaTaskEnv(_NaNRewardEnv(), tasks=[(1.0, 0.0), (0.0, 1.0)], task_sampling="cycle")
    env.reset()
    with pytest.raises(ValueError, match=r"non-finite reward .* at step 0 of episode 0 of task 0"):
        env.step(np.zeros(2, dtype=np.float32))


def test_import_does_not_load_simulators():
    code = "import sys, sb3_elue; print(sorted({'metaworld', 'mujoco'} & set(sys.modules)))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"


def test_make_meta_vec_env_passes_max_episode_steps_to_the_factory():
    # gym.make would keep max_episode_steps for an outer TimeLimit, unable to lengthen PointGoal's 20 steps.
    vec = make_meta_vec_env("sb3_elue/PointGoal-v0", max_episode_steps=50, seed=0)
    vec.reset()
    lengths = [t + 1 for t in range(60) if vec.step(np.zeros((1, 2)))[2][0]]
    assert lengths[0] == 50


def test_point_rotation_tasks_differ_in_dynamics_only():
    train, test = make_point_rotation(split="train"), make_point_rotation(split="test")
    assert not set(map(float, train.tasks)) & set(map(float, test.tasks))
    action = np.array([1.0, 0.0], dtype=np.float32)
    moves, rewards_at_same_point = [], []
    for task in (0, 1):
        train.reset(options={"task": task})
        obs, reward, *_ = train.step(action)
        angle = float(train.tasks[task])
        np.testing.assert_allclose(obs["observation"], 0.1 * np.array([np.cos(angle), np.sin(angle)]), atol=1e-6)
        moves.append(obs["observation"])
        rewards_at_same_point.append(-float(np.linalg.norm(obs["observation"] - np.array([1.0, 0.0]))))
        assert reward == pytest.approx(rewards_at_same_point[-1], abs=1e-6)  # one reward function for every task
    assert not np.allclose(moves[0], moves[1])
