"""
A task family defined only in this file: the Oracle's TaskObservedEnv, the trajectory CSV and plot, and a factory
with the shared arguments take it through the family protocol of sb3_elue/envs/ (``TaskVectorFamily``,
``TrajectoryFamily``, ``task_family``), with no sb3_elue file edited.
"""

import dataclasses
import inspect
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

from sb3_elue.baselines.oracle import TaskObservedEnv, make_oracle_vec_env
from sb3_elue.envs import FactoryArgs, MetaTaskEnv, family_attribute, task_family
from sb3_elue.envs.factory import SHARED_ARGUMENTS
from sb3_elue.envs.registry import describe, families
from sb3_elue.plots import plot_trajectories, read_csv
from sb3_elue.trajectories import TRAJECTORY_COLUMNS, record_trajectories

GOALS = [0.5, -0.3, 0.8]
STEPS = 4
TOY_ID = "toy_family/LineGoal-v0"  # not the sb3_elue namespace: the built-in family listing stays as it is


class LineGoalEnv(gym.Env):
    """A point on a line, starting at 0, moved by a quarter of its action toward a goal (the task)."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    task_vector_dim = 1

    def __init__(self, goal: float = 0.0, max_episode_steps: int = STEPS):
        self.max_episode_steps = max_episode_steps
        self.set_task(goal)

    def set_task(self, goal: float) -> None:
        self.goal = float(goal)

    def current_task_vector(self) -> np.ndarray:
        return np.array([self.goal])

    def trajectory_positions(self, state: np.ndarray) -> list[float]:
        nan = float("nan")
        return [float(state[0]), 0.0, nan, nan, nan, nan, self.goal, 0.0, nan]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.steps = np.zeros(1, dtype=np.float32), 0
        return self.position.copy(), {}

    def step(self, action):
        self.position = (self.position + 0.25 * np.clip(action, -1.0, 1.0)).astype(np.float32)
        self.steps += 1
        reward = -abs(float(self.position[0]) - self.goal)
        return self.position.copy(), reward, False, self.steps >= self.max_episode_steps, {}


class _Bare(gym.Env):
    """The same point, with set_task only: MetaTaskEnv takes it, the protocol's tools cannot."""

    observation_space = LineGoalEnv.observation_space
    action_space = LineGoalEnv.action_space

    def __init__(self):
        self.inner = LineGoalEnv()

    def set_task(self, goal):
        self.inner.set_task(goal)

    def reset(self, *, seed=None, options=None):
        return self.inner.reset(seed=seed)

    def step(self, action):
        return self.inner.step(action)


class GoalWrapper(gym.Wrapper):
    """The protocol on a wrapper, as the MuJoCo families have it."""

    task_vector_dim = 2

    def current_task_vector(self) -> np.ndarray:
        return np.array([self.get_wrapper_attr("inner").goal, 1.0])


class _Forward:
    """Full speed toward +x: a deterministic agent for evaluate_meta."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.ones((1, 1), dtype=np.float32), state


def test_the_oracle_observes_the_toy_task():
    env = TaskObservedEnv(MetaTaskEnv(LineGoalEnv(), GOALS, episodes_per_task=2))
    assert env.observation_space.shape == (2,)
    for task, goal in enumerate(GOALS):
        obs, _ = env.reset(options={"task": task})
        np.testing.assert_allclose(obs, [0.0, goal], rtol=1e-6)
        obs, *_ = env.step(np.ones(1, dtype=np.float32))
        np.testing.assert_allclose(obs, [0.25, goal], rtol=1e-6)
        obs, _ = env.reset()  # the trial's second episode: the same task
        np.testing.assert_allclose(obs, [0.0, goal], rtol=1e-6)


def test_the_protocol_is_found_down_the_wrapper_chain():
    behind = MetaTaskEnv(TimeLimit(LineGoalEnv(), STEPS), GOALS)  # a plain wrapper over the family's env
    assert family_attribute(behind, "task_vector_dim") == 1
    obs, _ = TaskObservedEnv(behind).reset(options={"task": 1})
    np.testing.assert_allclose(obs, [0.0, GOALS[1]], rtol=1e-6)
    on_wrapper = MetaTaskEnv(GoalWrapper(_Bare()), GOALS)  # the protocol on the wrapper itself
    obs, _ = TaskObservedEnv(on_wrapper).reset(options={"task": 2})
    np.testing.assert_allclose(obs, [0.0, GOALS[2], 1.0], rtol=1e-6)


def test_a_family_without_the_protocol_says_what_to_implement(tmp_path):
    meta = MetaTaskEnv(_Bare(), GOALS)
    assert family_attribute(meta, "current_task_vector") is None
    with pytest.raises(KeyError, match=r"_Bare.*`task_vector_dim`.*`current_task_vector\(\)`"):
        TaskObservedEnv(meta)
    with pytest.warns(UserWarning, match=r"_Bare has no trajectory_positions\(state\)"):
        record_trajectories(_Forward(), meta, tmp_path / "traj.csv", n_tasks=1, episodes_per_task=1)
    table = read_csv(tmp_path / "traj.csv")  # drawn from the state's first coordinate, as before the protocol
    np.testing.assert_allclose(table["x"], 0.25 * np.arange(STEPS + 1))
    assert np.isnan(table["y"]).all() and np.isnan(table["goal_x"]).all()


def test_trajectories_of_the_toy_family_are_recorded_and_drawn(tmp_path):
    meta = MetaTaskEnv(LineGoalEnv(), GOALS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the family has its geometry: no fallback warning
        record_trajectories(_Forward(), meta, tmp_path / "traj.csv", n_tasks=2, episodes_per_task=3)
    table = read_csv(tmp_path / "traj.csv")
    assert set(table) == set(TRAJECTORY_COLUMNS) and len(table["step"]) == 2 * 3 * (STEPS + 1)
    for task in (0, 1):
        rows = table["task"] == task
        np.testing.assert_allclose(table["goal_x"][rows], GOALS[task])
        np.testing.assert_allclose(table["x"][rows & (table["episode"] == 1)], 0.25 * np.arange(STEPS + 1))
    assert np.isnan(table["z"]).all() and np.isnan(table["object_x"]).all()
    figure = plot_trajectories(tmp_path / "traj.csv", tmp_path / "traj.png", episodes=(1, 3))
    assert [ax.get_title() for ax in figure.axes] == ["episode 1", "episode 3"]
    path, start, goal = figure.axes[0].get_lines()[:3]  # task 0: its path, its start, its goal
    np.testing.assert_allclose(path.get_xdata(), table["x"][(table["task"] == 0) & (table["episode"] == 1)])
    assert start.get_marker() == "x" and goal.get_marker() == "*" and goal.get_xdata()[0] == pytest.approx(GOALS[0])


def test_wrong_trajectory_positions_are_a_clear_error(tmp_path):
    class Short(LineGoalEnv):
        def trajectory_positions(self, state):
            return [float(state[0])]

    with pytest.raises(ValueError, match=r"Short.trajectory_positions\(state\) must give 9 numbers .*it gave 1"):
        record_trajectories(_Forward(), MetaTaskEnv(Short(), GOALS), tmp_path / "traj.csv", n_tasks=1, episodes_per_task=1)


def line_goal_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    return np.random.default_rng(task_seed).uniform(-1.0, 1.0, size=num_tasks)


@task_family(max_episode_steps=STEPS, split_sizes=(6, 3))
def make_line_goal(args: FactoryArgs, speed: float = 0.25) -> MetaTaskEnv:
    """
    ``toy_family/LineGoal-v0``: the point on a line, goals uniform in [-1, 1].

    :param speed: unused, an argument of the family's own
    :param task_seed: seed of the goal draw
    """
    tasks = args.drawn_tasks(line_goal_tasks, "LineGoal")
    return args.meta_env(LineGoalEnv(tasks[0], args.max_episode_steps), tasks)


def test_a_factory_of_the_toy_family_takes_the_shared_arguments():
    parameters = inspect.signature(make_line_goal).parameters
    shared = [argument.name for argument in SHARED_ARGUMENTS]
    assert list(parameters) == [*shared[:5], "speed", *shared[5:]]
    assert parameters["max_episode_steps"].default == STEPS and parameters["num_test_tasks"].default == 3
    assert ":param speed: unused" in make_line_goal.__doc__ and ":param seed: task-sampler seed" in make_line_goal.__doc__
    train, test = make_line_goal(), make_line_goal("test", 2, seed=0)
    assert len(train.tasks) == 6 and test.tasks == list(line_goal_tasks(9, 0)[6:8]) and test.metadata["split"] == "test"
    with pytest.raises(ValueError, match="split must be one of"):
        make_line_goal(split="validation")
    with pytest.raises(TypeError, match="num_task"):
        make_line_goal(num_task=2)


def test_the_toy_family_registered_outside_sb3_elue():
    if TOY_ID not in gym.registry:
        gym.register(TOY_ID, entry_point=make_line_goal, disable_env_checker=True)
    vec = make_oracle_vec_env(TOY_ID, split="test", seed=0)
    meta = vec.envs[0].unwrapped
    obs = vec.reset()
    np.testing.assert_allclose(obs[0], [0.0, meta.tasks[meta.task_ids.index(meta.task_id)]], rtol=1e-6)
    assert TOY_ID not in {i for family in families() for i in family.ids}
    vec.close()


def test_factories_document_every_argument():
    with pytest.raises(TypeError, match=r"describe its own arguments \['speed'\]"):

        @task_family(max_episode_steps=STEPS)
        def make_undocumented(args: FactoryArgs, speed: float = 1.0) -> MetaTaskEnv:
            """No description of speed."""
            raise NotImplementedError

    with pytest.raises(TypeError, match=r"does not take: \['sped'\]"):

        @task_family(max_episode_steps=STEPS)
        def make_typo(args: FactoryArgs) -> MetaTaskEnv:
            """
            A typo.

            :param sped: no such argument
            """
            raise NotImplementedError


def test_the_shared_arguments_are_the_fields_of_factory_args():
    assert [field.name for field in dataclasses.fields(FactoryArgs)] == [argument.name for argument in SHARED_ARGUMENTS]
    assert all("height=480" in describe(family) for family in families())
