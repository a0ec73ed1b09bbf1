"""PEARL's 2D point robot with goals on a half circle: the cheap task family for tests and demos."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_elue.envs.meta_env import MetaTaskEnv, TaskSampling
from sb3_elue.envs.splits import check_split, take_tasks

GOAL_RADIUS = 0.2  # success (and the sparse reward) within this distance of the goal
MAX_STEP = 0.1  # largest move per axis and step


class PointGoalEnv(gym.Env):
    """
    A point in the plane starts at the origin and moves by a tenth of its action (actions in [-1, 1], so at most
    0.1 per axis and step, as PEARL's point robot).
    Dense reward: minus the distance to the goal; sparse: 1 within ``GOAL_RADIUS`` of it, else 0.

    :param goal: initial goal (x, y); ``set_task`` changes it
    :param sparse: sparse instead of dense reward
    :param max_episode_steps: episode length (truncation)
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, goal: tuple[float, float] = (1.0, 0.0), sparse: bool = False, max_episode_steps: int = 20):
        super().__init__()
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.sparse = sparse
        self.max_episode_steps = max_episode_steps
        self._goal = np.asarray(goal, dtype=np.float32)
        self._position = np.zeros(2, dtype=np.float32)
        self._steps = 0

    def set_task(self, goal: Any) -> None:
        self._goal = np.asarray(goal, dtype=np.float32).reshape(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = np.zeros(2, dtype=np.float32)
        self._steps = 0
        return self._position.copy(), {}

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self._position = (self._position + MAX_STEP * action).astype(np.float32)
        self._steps += 1
        distance = float(np.linalg.norm(self._position - self._goal))
        success = distance <= GOAL_RADIUS
        reward = float(success) if self.sparse else -distance
        truncated = self._steps >= self.max_episode_steps
        return self._position.copy(), reward, False, truncated, {"success": float(success), "distance": distance}


def point_goal_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    """``num_tasks`` goals at random angles on the upper half of the unit circle, one draw per ``task_seed``."""
    angles = np.random.default_rng(task_seed).uniform(0.0, np.pi, size=num_tasks)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)


def make_point_goal(
    split: str = "train",
    num_tasks: int | None = None,
    episodes_per_task: int = 2,
    seed: int | None = None,
    task_seed: int = 0,
    sparse: bool = False,
    max_episode_steps: int = 20,
    task_sampling: TaskSampling = "uniform",
    num_train_tasks: int = 40,
    num_test_tasks: int = 24,
) -> MetaTaskEnv:
    """
    ``sb3_elue/PointGoal-v0``. ``task_seed`` fixes the benchmark's task lists (train and test are drawn together,
    so they never overlap); ``seed`` drives the task sampler.

    :param split: "train" or "test"
    :param num_tasks: how many of the split's tasks to use (default: all of them)
    :param episodes_per_task: episodes per trial
    :param seed: task-sampler seed
    :param task_seed: seed of the benchmark's goal draw
    :param sparse: sparse reward
    :param max_episode_steps: episode length
    :param task_sampling: "uniform" or "cycle"
    :param num_train_tasks: size of the train split
    :param num_test_tasks: size of the test split
    """
    check_split(split)
    goals = point_goal_tasks(num_train_tasks + num_test_tasks, task_seed)
    pool = goals[:num_train_tasks] if split == "train" else goals[num_train_tasks:]
    tasks = take_tasks(list(pool), num_tasks, "PointGoal", split)
    env = PointGoalEnv(goal=tuple(tasks[0]), sparse=sparse, max_episode_steps=max_episode_steps)
    return MetaTaskEnv(env, tasks, episodes_per_task=episodes_per_task, seed=seed, task_sampling=task_sampling, split=split)


class PointRotationEnv(PointGoalEnv):
    """
    The point robot with its actions rotated by an unknown angle (the task) before they move it: every task has the
    same goal and the same reward, only the dynamics differ, so the task can be told from (s, a, s') and not from
    the reward. One transition identifies the angle; without it the best a policy can do is guess a direction.

    :param angle: initial task, radians; ``set_task`` changes it
    :param goal: the goal, the same for every task
    :param max_episode_steps: episode length (truncation)
    """

    def __init__(self, angle: float = 0.0, goal: tuple[float, float] = (1.0, 0.0), max_episode_steps: int = 25):
        super().__init__(goal=goal, sparse=False, max_episode_steps=max_episode_steps)
        self.set_task(angle)

    def set_task(self, angle: Any) -> None:
        self.angle = float(angle)
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        self._rotation = np.array([[cos, -sin], [sin, cos]], dtype=np.float32)

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        return super().step(self._rotation @ action)


def point_rotation_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    """``num_tasks`` rotation angles uniform on the whole circle, one draw per ``task_seed``."""
    return np.random.default_rng(task_seed).uniform(-np.pi, np.pi, size=num_tasks).astype(np.float32)


def make_point_rotation(
    split: str = "train",
    num_tasks: int | None = None,
    episodes_per_task: int = 2,
    seed: int | None = None,
    task_seed: int = 0,
    max_episode_steps: int = 25,
    task_sampling: TaskSampling = "uniform",
    num_train_tasks: int = 40,
    num_test_tasks: int = 24,
) -> MetaTaskEnv:
    """
    ``sb3_elue/PointRotation-v0``: the cheap dynamics-only family (tasks differ in how actions act, not in the reward).
    Arguments as :func:`make_point_goal`'s; 25-step episodes, so that the goal, 1 away, is reached with time to
    spare once the angle is known.
    """
    check_split(split)
    angles = point_rotation_tasks(num_train_tasks + num_test_tasks, task_seed)
    pool = angles[:num_train_tasks] if split == "train" else angles[num_train_tasks:]
    tasks = take_tasks(list(pool), num_tasks, "PointRotation", split)
    env = PointRotationEnv(angle=float(tasks[0]), max_episode_steps=max_episode_steps)
    return MetaTaskEnv(env, tasks, episodes_per_task=episodes_per_task, seed=seed, task_sampling=task_sampling, split=split)
