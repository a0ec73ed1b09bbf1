"""PEARL's 2D point robot with goals on a half circle: the cheap task family for tests and demos."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_elue.envs.factory import FactoryArgs, task_family
from sb3_elue.envs.meta_env import MetaTaskEnv
from sb3_elue.envs.rendering import DEFAULT_SIZE, Canvas, check_render_mode, check_size, human_rendering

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
    task_vector_dim = 2  # the goal (x, y): sb3_elue.envs.meta_env.TaskVectorFamily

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

    def current_task_vector(self) -> np.ndarray:
        """The goal (x, y)."""
        return self._goal.copy()

    def trajectory_positions(self, state: np.ndarray) -> list[float]:
        """The point and the goal in the plane (``sb3_elue.envs.meta_env.TrajectoryFamily``): no z, no object."""
        goal = np.asarray(self._goal, dtype=float)
        return [float(state[0]), float(state[1]), np.nan, np.nan, np.nan, np.nan, float(goal[0]), float(goal[1]), np.nan]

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


@task_family(max_episode_steps=20, split_sizes=(40, 24))
def make_point_goal(args: FactoryArgs, sparse: bool = False) -> MetaTaskEnv:
    """
    ``sb3_elue/PointGoal-v0``. ``task_seed`` fixes the benchmark's task lists (train and test are drawn together,
    so they never overlap); ``seed`` drives the task sampler.

    :param task_seed: seed of the benchmark's goal draw
    :param sparse: sparse reward
    :param render_mode: None, ``"rgb_array"`` (``render()`` returns frames) or ``"human"`` (a window, with pygame)
    """
    check_render_mode(args.render_mode, "PointGoal")
    tasks = args.drawn_tasks(point_goal_tasks, "PointGoal")
    env = PointGoalEnv(tuple(tasks[0]), sparse, args.max_episode_steps, **_frame_settings(args))
    return args.meta_env(_shown(env, args), tasks)


def _frame_settings(args: FactoryArgs) -> dict[str, Any]:
    """The point envs draw frames; a window shows them, so "human" draws "rgb_array" frames too."""
    frames = "rgb_array" if args.render_mode == "human" else args.render_mode
    return dict(render_mode=frames, width=args.width, height=args.height)


def _shown(env: gym.Env, args: FactoryArgs) -> gym.Env:
    """``env``, in a window (gymnasium's HumanRendering) for ``render_mode="human"``."""
    return human_rendering(env) if args.render_mode == "human" else env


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

    task_vector_dim = 2  # (cos, sin) of the angle: continuous across +-pi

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
        # As given: its task vector is computed at the task's own precision (float32 for the built-in tasks).
        self.task = angle
        self.angle = float(angle)
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        self._rotation = np.array([[cos, -sin], [sin, cos]], dtype=np.float32)

    def current_task_vector(self) -> np.ndarray:
        """(cos, sin) of the angle."""
        return np.array([np.cos(self.task), np.sin(self.task)])

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        return super().step(self._rotation @ action)


def point_rotation_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    """``num_tasks`` rotation angles uniform on the whole circle, one draw per ``task_seed``."""
    return np.random.default_rng(task_seed).uniform(-np.pi, np.pi, size=num_tasks).astype(np.float32)


@task_family(max_episode_steps=25, split_sizes=(40, 24))
def make_point_rotation(args: FactoryArgs) -> MetaTaskEnv:
    """
    ``sb3_elue/PointRotation-v0``: the cheap dynamics-only family (tasks differ in how actions act, not in the reward).
    25-step episodes, so that the goal, 1 away, is reached with time to spare once the angle is known.

    :param task_seed: seed of the benchmark's angle draw
    :param render_mode: None, ``"rgb_array"`` (``render()`` returns frames) or ``"human"`` (a window, with pygame)
    """
    check_render_mode(args.render_mode, "PointRotation")
    tasks = args.drawn_tasks(point_rotation_tasks, "PointRotation")
    env = PointRotationEnv(angle=float(tasks[0]), max_episode_steps=args.max_episode_steps, **_frame_settings(args))
    return args.meta_env(_shown(env, args), tasks)
