"""PEARL's 2D point robot with goals on a half circle: the cheap task family for tests and demos."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_elue.envs.meta_env import MetaTaskEnv, TaskSampling
from sb3_elue.envs.rendering import DEFAULT_SIZE, Canvas, check_render_mode, check_size, human_rendering
from sb3_elue.envs.splits import check_split, take_tasks

GOAL_RADIUS = 0.2  # success (and the sparse reward) within this distance of the goal
MAX_STEP = 0.1  # largest move per axis and step
VIEW_EXTENT = 1.5  # frames show [-1.5, 1.5] on each axis: the unit circle of goals and some room around it


class PointGoalEnv(gym.Env):
    """
    A point in the plane starts at the origin and moves by a tenth of its action (actions in [-1, 1], so at most
    0.1 per axis and step, as PEARL's point robot).
    Dense reward: minus the distance to the goal; sparse: 1 within ``GOAL_RADIUS`` of it, else 0.
    ``render_mode="rgb_array"`` draws the plane (the unit circle the goals lie on, the goal's success disc, the
    episode's path and the point) with numpy; the factories wrap it in gymnasium's ``HumanRendering`` for a window.

    :param goal: initial goal (x, y); ``set_task`` changes it
    :param sparse: sparse instead of dense reward
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None or ``"rgb_array"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    # 10 steps a second: a 20-step episode plays in 2 s
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        goal: tuple[float, float] = (1.0, 0.0),
        sparse: bool = False,
        max_episode_steps: int = 20,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(
                f"{type(self).__name__} draws frames with render_mode='rgb_array', got {render_mode!r}. For a window, "
                "wrap it in sb3_elue.envs.rendering.human_rendering (the sb3_elue/Point* factories do)."
            )
        check_size(width, height)
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.sparse = sparse
        self.max_episode_steps = max_episode_steps
        self._goal = np.asarray(goal, dtype=np.float32)
        self._position = np.zeros(2, dtype=np.float32)
        self._path = [self._position]
        self._steps = 0

    def set_task(self, goal: Any) -> None:
        self._goal = np.asarray(goal, dtype=np.float32).reshape(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = np.zeros(2, dtype=np.float32)
        self._path = [self._position]
        self._steps = 0
        return self._position.copy(), {}

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self._position = (self._position + MAX_STEP * action).astype(np.float32)
        self._path.append(self._position)
        self._steps += 1
        distance = float(np.linalg.norm(self._position - self._goal))
        success = distance <= GOAL_RADIUS
        reward = float(success) if self.sparse else -distance
        truncated = self._steps >= self.max_episode_steps
        return self._position.copy(), reward, False, truncated, {"success": float(success), "distance": distance}

    def render(self) -> np.ndarray | None:
        """The current frame (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        canvas = Canvas(self.width, self.height, VIEW_EXTENT)
        canvas.ring(np.zeros(2), 1.0, (215, 215, 215))
        canvas.disc(self._goal, GOAL_RADIUS, (190, 235, 190))
        canvas.disc(self._goal, 0.03, (30, 140, 30))
        canvas.disc(np.zeros(2), 0.02, (150, 150, 150))
        canvas.polyline(np.clip(self._path, -VIEW_EXTENT, VIEW_EXTENT), (120, 150, 230))
        # Held at the border when it leaves the view, so that it never disappears.
        canvas.disc(np.clip(self._position, -VIEW_EXTENT, VIEW_EXTENT), 0.05, (30, 60, 200))
        return canvas.pixels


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
    render_mode: str | None = None,
    width: int = DEFAULT_SIZE,
    height: int = DEFAULT_SIZE,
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
    :param render_mode: None, ``"rgb_array"`` (``render()`` returns frames) or ``"human"`` (a window, with pygame)
    :param width: frame width, pixels
    :param height: frame height, pixels
    """
    check_split(split)
    check_render_mode(render_mode, "PointGoal")
    goals = point_goal_tasks(num_train_tasks + num_test_tasks, task_seed)
    pool = goals[:num_train_tasks] if split == "train" else goals[num_train_tasks:]
    tasks = take_tasks(list(pool), num_tasks, "PointGoal", split)
    frames = _frame_mode(render_mode)
    env = PointGoalEnv(tuple(tasks[0]), sparse, max_episode_steps, render_mode=frames, width=width, height=height)
    return _meta_env(env, render_mode, tasks, split, episodes_per_task, seed, task_sampling)


def _frame_mode(render_mode: str | None) -> str | None:
    """The point envs draw frames; a window shows them, so "human" draws "rgb_array" frames too."""
    return "rgb_array" if render_mode == "human" else render_mode


def _meta_env(
    env: gym.Env,
    render_mode: str | None,
    tasks: list[Any],
    split: str,
    episodes_per_task: int,
    seed: int | None,
    task_sampling: TaskSampling,
) -> MetaTaskEnv:
    """``env`` as the family's MetaTaskEnv, shown in a window (gymnasium's HumanRendering) for ``"human"``."""
    shown = human_rendering(env) if render_mode == "human" else env
    return MetaTaskEnv(shown, tasks, episodes_per_task=episodes_per_task, seed=seed, task_sampling=task_sampling, split=split)


class PointRotationEnv(PointGoalEnv):
    """
    The point robot with its actions rotated by an unknown angle (the task) before they move it: every task has the
    same goal and the same reward, only the dynamics differ, so the task can be told from (s, a, s') and not from
    the reward. One transition identifies the angle; without it the best a policy can do is guess a direction.

    :param angle: initial task, radians; ``set_task`` changes it
    :param goal: the goal, the same for every task
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None or ``"rgb_array"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    def __init__(
        self,
        angle: float = 0.0,
        goal: tuple[float, float] = (1.0, 0.0),
        max_episode_steps: int = 25,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__(goal, False, max_episode_steps, render_mode=render_mode, width=width, height=height)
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
    render_mode: str | None = None,
    width: int = DEFAULT_SIZE,
    height: int = DEFAULT_SIZE,
) -> MetaTaskEnv:
    """
    ``sb3_elue/PointRotation-v0``: the cheap dynamics-only family (tasks differ in how actions act, not in the reward).
    Arguments as :func:`make_point_goal`'s; 25-step episodes, so that the goal, 1 away, is reached with time to
    spare once the angle is known.
    """
    check_split(split)
    check_render_mode(render_mode, "PointRotation")
    angles = point_rotation_tasks(num_train_tasks + num_test_tasks, task_seed)
    pool = angles[:num_train_tasks] if split == "train" else angles[num_train_tasks:]
    tasks = take_tasks(list(pool), num_tasks, "PointRotation", split)
    frames = _frame_mode(render_mode)
    env = PointRotationEnv(
        angle=float(tasks[0]), max_episode_steps=max_episode_steps, render_mode=frames, width=width, height=height
    )
    return _meta_env(env, render_mode, tasks, split, episodes_per_task, seed, task_sampling)
