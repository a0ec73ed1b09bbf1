"""
PEARL's MuJoCo task families on Gymnasium's v5 envs: ``sb3_elue/HalfCheetahVel-v0``, ``sb3_elue/AntFwdBack-v0`` and
``sb3_elue/HumanoidDir-v0``. Each is a small wrapper that recomputes the reward from the v5 env's ``info`` for its
task; observations are the v5 defaults (which leave out the x/y position). Rendering is gymnasium's MujocoEnv's
(``render_mode`` "rgb_array" offscreen, "human" in MuJoCo's window; its default tracking camera).

``gym.make(id, max_episode_steps=n)`` is taken by Gymnasium itself (a ``TimeLimit`` outside the MetaTaskEnv), not
passed to the factory: it can shorten episodes below the factory's ``max_episode_steps`` but never lengthen them.
Call the factory (or pass a callable to ``make_meta_vec_env``) to change the episode length.
"""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_elue.envs.factory import FactoryArgs, task_family
from sb3_elue.envs.meta_env import MetaTaskEnv
from sb3_elue.envs.rendering import DEFAULT_SIZE, render_settings

DEFAULT_EPISODE_STEPS = 150  # the ELUE paper's episode length
ANT_DIRECTIONS = (1.0, -1.0)
# PEARL's 0.25 * displacement / timestep with Humanoid's frame skip of 5, i.e. Humanoid-v5's forward_reward_weight
HUMANOID_VELOCITY_WEIGHT = 1.25


class _TaskRewardWrapper(gym.Wrapper):
    """
    A Gymnasium MuJoCo env whose reward is :meth:`task_reward` of its ``info`` for the current task. The task is one
    number, and so is its task vector unless a family says otherwise (``sb3_elue.envs.meta_env.TaskVectorFamily``).
    """

    task_vector_dim = 1

    def __init__(
        self,
        env_id: str,
        task: float,
        max_episode_steps: int,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
        **env_kwargs: Any,
    ):
        frames = render_settings(render_mode, width, height, type(self).__name__)
        env = gym.make(env_id, max_episode_steps=max_episode_steps, disable_env_checker=True, **frames, **env_kwargs)
        super().__init__(env)
        self.set_task(task)

    def set_task(self, task: float) -> None:
        self.task = float(task)

    def current_task_vector(self) -> np.ndarray:
        return np.array([self.task])

    def task_reward(self, info: dict[str, Any]) -> float:
        raise NotImplementedError

    def step(self, action: np.ndarray):
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, self.task_reward(info), terminated, truncated, info


class HalfCheetahVelEnv(_TaskRewardWrapper):
    """
    PEARL's half_cheetah_vel: run at a target forward velocity (the task).
    Reward: ``-|x_velocity - target| - 0.05 * sum(action ** 2)``.

    :param target_velocity: initial task; ``set_task`` changes it
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    def __init__(
        self,
        target_velocity: float = 1.0,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__(
            "HalfCheetah-v5", target_velocity, max_episode_steps, render_mode, width, height, ctrl_cost_weight=0.05
        )

    def task_reward(self, info: dict[str, Any]) -> float:
        return -abs(info["x_velocity"] - self.task) + info["reward_ctrl"]


class AntFwdBackEnv(_TaskRewardWrapper):
    """
    PEARL's ant_dir with forward_backward: run along +x (task 1.0) or -x (task -1.0).
    Reward: ``direction * x_velocity + 1 (while healthy) - 0.5 * sum(action ** 2) - contact cost``, Ant-v5's terms
    (PEARL's weights); the episode ends when the torso leaves z in [0.2, 1.0] (Ant-v5's ``terminate_when_unhealthy``).

    :param direction: initial task, 1.0 or -1.0; ``set_task`` changes it
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    def __init__(
        self,
        direction: float = 1.0,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__("Ant-v5", direction, max_episode_steps, render_mode, width, height)

    def task_reward(self, info: dict[str, Any]) -> float:
        return self.task * info["x_velocity"] + info["reward_survive"] + info["reward_ctrl"] + info["reward_contact"]


class HumanoidDirEnv(_TaskRewardWrapper):
    """
    PEARL's humanoid_dir: walk in the direction of the angle (the task, radians).
    Reward: ``1.25 * (velocity of the centre of mass along the direction) + 5 (while healthy) - 0.1 * sum(action ** 2)
    - contact cost``, Humanoid-v5's terms and weights (PEARL's); the episode ends when the torso leaves z in [1, 2].

    :param direction: initial task (angle in radians); ``set_task`` changes it
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    task_vector_dim = 2  # (cos, sin) of the angle: continuous across 0 / 2 pi

    def __init__(
        self,
        direction: float = 0.0,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__("Humanoid-v5", direction, max_episode_steps, render_mode, width, height)

    def set_task(self, task: float) -> None:
        super().set_task(task)
        self._direction = np.array([np.cos(self.task), np.sin(self.task)])

    def current_task_vector(self) -> np.ndarray:
        return self._direction.copy()

    def task_reward(self, info: dict[str, Any]) -> float:
        velocity = self._direction[0] * info["x_velocity"] + self._direction[1] * info["y_velocity"]
        return HUMANOID_VELOCITY_WEIGHT * velocity + info["reward_survive"] + info["reward_ctrl"] + info["reward_contact"]


def half_cheetah_vel_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    """``num_tasks`` target velocities uniform in [0, 3] (PEARL's range), one draw per ``task_seed``."""
    return np.random.default_rng(task_seed).uniform(0.0, 3.0, size=num_tasks)


def humanoid_dir_tasks(num_tasks: int, task_seed: int) -> np.ndarray:
    """``num_tasks`` direction angles uniform in [0, 2 pi), one draw per ``task_seed``."""
    return np.random.default_rng(task_seed).uniform(0.0, 2.0 * np.pi, size=num_tasks)


def _drawn_family(
    args: FactoryArgs, family: str, env_cls: Callable[..., gym.Env], draw: Callable[[int, int], np.ndarray]
) -> MetaTaskEnv:
    render = args.render_settings(family)
    tasks = [float(v) for v in args.drawn_tasks(draw, family)]
    return args.meta_env(env_cls(tasks[0], max_episode_steps=args.max_episode_steps, **render), tasks)


@task_family(max_episode_steps=DEFAULT_EPISODE_STEPS, split_sizes=(40, 10))
def make_half_cheetah_vel(args: FactoryArgs) -> MetaTaskEnv:
    """
    ``sb3_elue/HalfCheetahVel-v0``. ``task_seed`` fixes the benchmark's target velocities; ``seed`` drives the task
    sampler.

    :param task_seed: seed of the benchmark's velocity draw
    """
    return _drawn_family(args, "HalfCheetahVel", HalfCheetahVelEnv, half_cheetah_vel_tasks)


@task_family(max_episode_steps=DEFAULT_EPISODE_STEPS, split_sizes=(40, 10))
def make_humanoid_dir(args: FactoryArgs) -> MetaTaskEnv:
    """
    ``sb3_elue/HumanoidDir-v0``. ``task_seed`` fixes the benchmark's directions; ``seed`` drives the task sampler.

    :param task_seed: seed of the benchmark's direction draw
    """
    return _drawn_family(args, "HumanoidDir", HumanoidDirEnv, humanoid_dir_tasks)


@task_family(max_episode_steps=DEFAULT_EPISODE_STEPS)
def make_ant_fwd_back(args: FactoryArgs) -> MetaTaskEnv:
    """
    ``sb3_elue/AntFwdBack-v0``: two tasks, forward (1.0, task id 0) and backward (-1.0, task id 1). The benchmark
    trains and tests on the same two, so its splits cannot be disjoint: ``split`` is checked but selects the same
    tasks, and ``task_seed`` has no effect (it is accepted so that all families take the same arguments).

    :param num_tasks: 1 (forward only) or 2 (default: both)
    :param task_seed: unused (the tasks are fixed)
    """
    render = args.render_settings("AntFwdBack")
    tasks = args.take(list(ANT_DIRECTIONS), "AntFwdBack")
    return args.meta_env(AntFwdBackEnv(tasks[0], max_episode_steps=args.max_episode_steps, **render), tasks)
