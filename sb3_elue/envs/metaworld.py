"""
Meta-World's ML1, ML10 and ML45 benchmarks as task-sampling envs (``sb3_elue/ML1-<task>-v3``, ``sb3_elue/ML10``,
``sb3_elue/ML45``).

The task lists come from ``metaworld.ML1/ML10/ML45(seed=task_seed)`` directly, not from Meta-World's registered gym
envs (their ML1-train silently uses the test tasks). ``metaworld`` is imported on first use only, so importing
``sb3_elue`` stays fast.

``gym.make(id, max_episode_steps=n)`` is taken by Gymnasium itself (a ``TimeLimit`` outside the MetaTaskEnv), not
passed to the factory: it can shorten episodes below the factory's ``max_episode_steps`` but never lengthen them.
Call the factory (or pass a callable to ``make_meta_vec_env``) to change the episode length.
"""

import difflib
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_elue.envs.factory import FactoryArgs, task_family
from sb3_elue.envs.meta_env import MetaTaskEnv, _finite_box
from sb3_elue.envs.rendering import DEFAULT_SIZE, check_render_mode, check_size

# Copy of ``metaworld.ML1.ENV_NAMES`` (metaworld 3.1.1, tests check they agree): the ids are registered from it without
# importing metaworld.
ML1_ENV_NAMES = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)
ML_BENCHMARKS = ("ML10", "ML45")
MAX_PATH_LENGTH = 500  # Meta-World's own episode length: its step() raises beyond it
DEFAULT_EPISODE_STEPS = 150  # the ELUE paper's episode length
DEFAULT_CAMERA = "corner2"  # the whole table, the arm and the goal in view
# Meta-World's corner cameras are defined upside down for gymnasium's renderer (which flips MuJoCo's bottom-up
# pixel rows already): their frames are flipped back. Checked by eye on metaworld 3.1 (tests/test_envs.py checks
# the flip is applied).
UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})


def _import_metaworld():
    try:
        import metaworld
    except ImportError as error:
        raise ImportError("The Meta-World task families need the `metaworld` package: pip install metaworld") from error
    return metaworld


@functools.lru_cache(maxsize=8)
def _benchmark(name: str, task_seed: int):
    """The Meta-World benchmark object, cached: building ML10 takes seconds, ML45 tens of seconds."""
    metaworld = _import_metaworld()
    if name in ML_BENCHMARKS:
        return getattr(metaworld, name)(seed=task_seed)
    return metaworld.ML1(name, seed=task_seed)


class MetaWorldEnv(gym.Env):
    """
    Meta-World's Sawyer envs behind one Gymnasium env whose ``set_task`` may switch env class (ML10 / ML45 tasks span
    several). One Sawyer env per class, made the first time one of its tasks is set.

    The Sawyer env is held, not subclassed: it defines ``compute_reward``, which makes SB3's ``check_env`` take it for
    a GoalEnv. Observations are float32, bounds that Meta-World gives as low == high (the hidden goal) are unbounded,
    and episodes are truncated (``truncated=True``, never ``terminated``) after ``max_episode_steps``.
    A new task takes effect at the next ``reset()`` (Meta-World places goal and objects there).

    Rendering is Meta-World's own (``render_mode`` "rgb_array" offscreen, "human" in MuJoCo's window), through
    ``camera_name``; frames of the corner cameras are turned upright.

    :param env_classes: Meta-World env classes by env name (a benchmark's ``train_classes`` / ``test_classes``)
    :param task: the first task (a ``metaworld.types.Task``); it also fixes the spaces
    :param max_episode_steps: episode length, at most Meta-World's 500
    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param camera_name: Meta-World camera: ``"corner"`` to ``"corner4"``, ``"topview"``, ``"behindGripper"``,
        ``"gripperPOV"``, or None for MuJoCo's free camera
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    # Meta-World's frame rate (80: 5 MuJoCo steps of 2.5 ms per env step)
    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 80}  # noqa: RUF012
    task_vector_dim = 3  # the goal position: sb3_elue.envs.meta_env.TaskVectorFamily

    def __init__(
        self,
        env_classes: Mapping[str, type],
        task: Any,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        render_mode: str | None = None,
        camera_name: str | None = DEFAULT_CAMERA,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        super().__init__()
        if not 1 <= max_episode_steps <= MAX_PATH_LENGTH:
            raise ValueError(
                f"max_episode_steps must be in [1, {MAX_PATH_LENGTH}] (Meta-World's own limit), got {max_episode_steps}."
            )
        check_size(width, height)
        self.env_classes = dict(env_classes)
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = check_render_mode(render_mode, "Meta-World", mujoco=True)
        # Each Sawyer env, made when its class is first needed, renders with these.
        self._render_kwargs = dict(render_mode=render_mode, camera_name=camera_name, width=width, height=height)
        self._flip = camera_name in UPSIDE_DOWN_CAMERAS
        self._envs: dict[str, Any] = {}
        self.set_task(task)
        self.observation_space = _finite_box(self.sawyer_env.observation_space)
        self.action_space = self.sawyer_env.action_space
        self._steps = 0

    @property
    def sawyer_env(self) -> Any:
        """The Sawyer env of the current task."""
        return self._envs[self.env_name]

    def _get_env(self, env_name: str) -> Any:
        if env_name not in self._envs:
            if env_name not in self.env_classes:
                raise ValueError(f"Task of env {env_name!r}, but this env only holds {sorted(self.env_classes)}.")
            env = self.env_classes[env_name](**self._render_kwargs)
            if self._envs:  # all v3 envs share 39-dim observations and 4-dim actions; fail loudly if one does not
                reference = next(iter(self._envs.values()))
                for space in ("observation_space", "action_space"):
                    if getattr(env, space).shape != getattr(reference, space).shape:
                        raise ValueError(f"{env_name} has a different {space} than {next(iter(self._envs))}.")
            self._envs[env_name] = env
        return self._envs[env_name]

    def set_task(self, task: Any) -> None:
        """Switch to ``task`` (and to its env class); it takes effect at the next ``reset()``."""
        env = self._get_env(task.env_name)
        env.set_task(task)
        self.env_name = task.env_name

    def _goal(self) -> np.ndarray:
        # Meta-World places the goal at reset from the task's rand_vec, whose layout differs per env class: read it there.
        return np.array(self.sawyer_env._target_pos, dtype=float)

    def current_task_vector(self) -> np.ndarray:
        """The goal position (after the reset that placed it), hidden from the agent."""
        return self._goal()

    def trajectory_positions(self, state: np.ndarray) -> list[float]:
        """The end effector, the first object and the goal (``sb3_elue.envs.meta_env.TrajectoryFamily``)."""
        # Meta-World's state: end-effector position [0:3], gripper opening [3], first object's position [4:7].
        return [*map(float, state[0:3]), *map(float, state[4:7]), *map(float, self._goal())]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # Meta-World ignores reset's seed: the goal and object positions come from the task.
        obs, info = self.sawyer_env.reset()
        self._steps = 0
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.sawyer_env.step(action)
        self._steps += 1
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        return obs.astype(np.float32), float(reward), bool(terminated), truncated, info

    def render(self) -> np.ndarray | None:
        """The current task's frame (``render_mode="rgb_array"``, upright); None otherwise."""
        if self.render_mode is None:
            return None
        frame = self.sawyer_env.render()
        if frame is None or not self._flip:
            return frame
        return np.ascontiguousarray(frame[::-1])

    def close(self):
        for env in self._envs.values():
            env.close()


def _check_ml1_name(task_name: str) -> None:
    if task_name not in ML1_ENV_NAMES:
        close = difflib.get_close_matches(task_name, ML1_ENV_NAMES, n=5, cutoff=0.5)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"Unknown Meta-World task {task_name!r}.{hint} Known tasks: sb3_elue.envs.metaworld.ML1_ENV_NAMES.")


def _round_robin(tasks: Sequence[Any], env_names: Sequence[str]) -> list[Any]:
    """Tasks ordered class by class in turn, so that any prefix (and any worker's share) covers the classes evenly."""
    by_class = [[t for t in tasks if t.env_name == name] for name in env_names]
    return [group[i] for i in range(max(len(g) for g in by_class)) for group in by_class if i < len(group)]


def _render_settings(args: FactoryArgs, camera_name: str | None) -> dict[str, Any]:
    """The rendering arguments of :class:`MetaWorldEnv`, checked before the (slow) benchmark is built."""
    return dict(args.render_settings("Meta-World"), camera_name=camera_name)


def _meta_world_env(args: FactoryArgs, classes: Mapping[str, type], tasks: list[Any], render: dict[str, Any]) -> MetaTaskEnv:
    return args.meta_env(MetaWorldEnv(classes, tasks[0], max_episode_steps=args.max_episode_steps, **render), tasks)


# What the Meta-World factories take alike: the episode length and the camera.
_meta_world_family = functools.partial(
    task_family,
    max_episode_steps=DEFAULT_EPISODE_STEPS,
    after="render_mode",
    docs={
        "max_episode_steps": "episode length (at most Meta-World's 500)",
        "camera_name": "the Meta-World camera frames are rendered from (see :class:`MetaWorldEnv`)",
    },
)


@_meta_world_family(num_tasks=20, first=("task_name",))
def make_ml1(args: FactoryArgs, task_name: str, camera_name: str | None = DEFAULT_CAMERA) -> MetaTaskEnv:
    """
    ``sb3_elue/ML1-<task_name>``: one Meta-World task with goal (and object) positions varying across tasks, goal
    hidden. Each split holds 50 tasks; the first ``num_tasks`` are used.

    Meta-World draws the train tasks with ``seed=task_seed`` and the test tasks with ``seed=task_seed + 1``, so the
    test tasks of ``task_seed=k`` are the train tasks of ``task_seed=k + 1``: keep ``task_seed`` fixed across the runs
    of an experiment (vary ``seed``).

    :param task_name: a Meta-World v3 task, e.g. ``"reach-v3"`` (see ``ML1_ENV_NAMES``)
    :param num_tasks: how many of the split's 50 tasks to use (None: all)
    :param task_seed: seed of ``metaworld.ML1``, which fixes the task lists
    """
    _check_ml1_name(task_name)
    render = _render_settings(args, camera_name)
    benchmark = _benchmark(task_name, args.task_seed)
    pool = benchmark.train_tasks if args.split == "train" else benchmark.test_tasks
    tasks = args.take(pool, f"ML1-{task_name}")
    return _meta_world_env(args, benchmark.train_classes, tasks, render)


def _make_ml(name: str, args: FactoryArgs, camera_name: str | None) -> MetaTaskEnv:
    render = _render_settings(args, camera_name)
    benchmark = _benchmark(name, args.task_seed)
    classes = benchmark.train_classes if args.split == "train" else benchmark.test_classes
    pool = benchmark.train_tasks if args.split == "train" else benchmark.test_tasks
    tasks = args.take(_round_robin(pool, list(classes)), name)
    return _meta_world_env(args, classes, tasks, render)


@_meta_world_family()
def make_ml10(args: FactoryArgs, camera_name: str | None = DEFAULT_CAMERA) -> MetaTaskEnv:
    """
    ``sb3_elue/ML10``: Meta-World's ML10, 10 env classes for training and 5 others for testing, 50 goal positions
    each, goal hidden. Tasks are ordered class by class in turn, so the first ``num_tasks`` (and each worker's share
    in ``make_meta_vec_env``) cover the classes evenly. Building ML10 takes about 8 s per process (cached after).

    :param num_tasks: how many tasks to use (None: all, 500 train / 250 test)
    :param task_seed: seed of ``metaworld.ML10``, which fixes the task lists
    """
    return _make_ml("ML10", args, camera_name)


@_meta_world_family()
def make_ml45(args: FactoryArgs, camera_name: str | None = DEFAULT_CAMERA) -> MetaTaskEnv:
    """
    ``sb3_elue/ML45``: Meta-World's ML45, 45 env classes for training and 5 others for testing; as
    :func:`make_ml10` otherwise. Building ML45 takes about 30 s per process (cached after).

    :param num_tasks: how many tasks to use (None: all, 2250 train / 250 test)
    :param task_seed: seed of ``metaworld.ML45``, which fixes the task lists
    """
    return _make_ml("ML45", args, camera_name)
