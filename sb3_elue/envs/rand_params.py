"""
PEARL's dynamics-only MuJoCo task families (rand_param_envs' ``hopper-rand-params`` and ``walker-rand-params``) on
Gymnasium's v5 envs: ``sb3_elue/HopperRandParams-v0`` (``Hopper-v5``) and ``sb3_elue/Walker2dRandParams-v0``
(``Walker2d-v5``).

Every task has the same reward (the v5 env's own: forward velocity + 1 while healthy - 1e-3 * sum(action ** 2)),
termination and observations; tasks differ in the model's ``body_mass``, ``body_inertia``, ``dof_damping`` and
``geom_friction``, each its default times ``base ** u`` elementwise, u uniform in [-3, 3] per element (PEARL's
``log_scale_limit``). The bases are rand_param_envs' (``base.py``): 1.5, except 1.3 for ``dof_damping``. Elements
whose default is zero (the world body's mass and inertia, the root's damping) stay zero: they are drawn, as PEARL
draws them, but change nothing.

Where v5 differs from rand_param_envs (mujoco-py 1.31): Walker2d-v5 steps 4 frames, rand_param_envs' walker 5
(Hopper: 4 in both); v5 pays no healthy reward on the step that ends the episode; the models are Gymnasium's v5 XML
files. The reward weights, health checks and observations (qpos[1:], qvel clipped to +-10) are the same.

Episodes are PEARL's 200 steps (its default ``max_path_length``, which these families' configs keep), and there are
PEARL's 40 train and 10 test tasks (``configs/{hopper,walker}_rand_params.json``).
"""

from collections.abc import Mapping
from typing import ClassVar, NamedTuple

import gymnasium as gym
import numpy as np

from sb3_elue.envs.factory import FactoryArgs, task_family
from sb3_elue.envs.meta_env import MetaTaskEnv
from sb3_elue.envs.rendering import DEFAULT_SIZE, render_settings

DEFAULT_EPISODE_STEPS = 200  # PEARL's max_path_length for these families
LOG_SCALE_LIMIT = 3.0  # u is uniform in [-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT]
# Multiplier base per parameter: rand_param_envs' RandomEnv.sample_tasks.
LOG_SCALE_BASES: dict[str, float] = {"body_mass": 1.5, "body_inertia": 1.5, "dof_damping": 1.3, "geom_friction": 1.5}


class RandParamsTask(NamedTuple):
    """
    One task: the log-scale exponents u of each randomised model parameter (same shape as the parameter). The
    parameter is ``default * LOG_SCALE_BASES[name] ** u``; all zeros is the default model. The field order is the
    order of :meth:`vector` (the Oracle's task vector).
    """

    body_mass: np.ndarray
    body_inertia: np.ndarray
    dof_damping: np.ndarray
    geom_friction: np.ndarray

    def vector(self) -> np.ndarray:
        """All exponents u, flattened in field order (C order within a parameter)."""
        return np.concatenate([np.ravel(u) for u in self])


RAND_PARAMS: tuple[str, ...] = RandParamsTask._fields


def _param_shapes(nbody: int, nv: int, ngeom: int) -> dict[str, tuple[int, ...]]:
    return {"body_mass": (nbody,), "body_inertia": (nbody, 3), "dof_damping": (nv,), "geom_friction": (ngeom, 3)}


def rand_params_tasks(shapes: Mapping[str, tuple[int, ...]], num_tasks: int, task_seed: int) -> list[RandParamsTask]:
    """``num_tasks`` tasks for parameters of these ``shapes``, one draw per ``task_seed`` (task by task, in field order)."""
    rng = np.random.default_rng(task_seed)
    return [
        RandParamsTask(*(rng.uniform(-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT, size=shapes[name]) for name in RAND_PARAMS))
        for _ in range(num_tasks)
    ]


class _RandParamsEnv(gym.Wrapper):
    """
    A Gymnasium v5 MuJoCo env whose model parameters are set per task; the reward, termination and observations are
    the v5 env's. The defaults are copied at construction and ``set_task`` always writes ``default * multiplier``,
    so tasks never compound.

    :param task: initial task (default: the default model); ``set_task`` changes it
    :param max_episode_steps: episode length (truncation)
    :param render_mode: None, ``"rgb_array"`` or ``"human"`` (gymnasium's MujocoEnv rendering)
    :param width: frame width, pixels
    :param height: frame height, pixels
    """

    env_id: ClassVar[str]
    # The model's parameter shapes (checked against the model on construction): they size the task without building
    # an env, e.g. the Oracle's task vector.
    param_shapes: ClassVar[dict[str, tuple[int, ...]]]

    def __init__(
        self,
        task: RandParamsTask | None = None,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
    ):
        frames = render_settings(render_mode, width, height, type(self).__name__)
        super().__init__(gym.make(self.env_id, max_episode_steps=max_episode_steps, disable_env_checker=True, **frames))
        self._model = self.env.unwrapped.model  # type: ignore[attr-defined]
        actual = {name: tuple(getattr(self._model, name).shape) for name in RAND_PARAMS}
        if actual != self.param_shapes:
            raise RuntimeError(
                f"{self.env_id}'s model has parameter shapes {actual}, {type(self).__name__} expects {self.param_shapes}."
            )
        self.default_params = {name: getattr(self._model, name).copy() for name in RAND_PARAMS}
        self.set_task(self.default_task() if task is None else task)

    @classmethod
    def task_dim(cls) -> int:
        """Length of :meth:`RandParamsTask.vector` for this family."""
        return int(sum(np.prod(shape) for shape in cls.param_shapes.values()))

    @property
    def task_vector_dim(self) -> int:
        """:meth:`task_dim` (``sb3_elue.envs.meta_env.TaskVectorFamily``)."""
        return self.task_dim()

    def current_task_vector(self) -> np.ndarray:
        """The exponents u of the current task, :meth:`RandParamsTask.vector`."""
        return self.task.vector()

    @classmethod
    def default_task(cls) -> RandParamsTask:
        """The task u = 0: the v5 env's own model."""
        return RandParamsTask(*(np.zeros(cls.param_shapes[name]) for name in RAND_PARAMS))

    @classmethod
    def sample_tasks(cls, num_tasks: int, task_seed: int) -> list[RandParamsTask]:
        """``num_tasks`` tasks of this family, one draw per ``task_seed``."""
        return rand_params_tasks(cls.param_shapes, num_tasks, task_seed)

    def set_task(self, task: RandParamsTask) -> None:
        """Write ``default * base ** u`` into the model; takes effect from the next step (set it before a reset)."""
        exponents = [np.asarray(u, dtype=np.float64) for u in task]
        for name, u in zip(RAND_PARAMS, exponents, strict=True):  # check all before writing any
            if u.shape != self.param_shapes[name]:
                raise ValueError(f"{name}: the task has shape {u.shape}, {self.env_id}'s model {self.param_shapes[name]}.")
        for name, u in zip(RAND_PARAMS, exponents, strict=True):
            np.multiply(self.default_params[name], LOG_SCALE_BASES[name] ** u, out=getattr(self._model, name))
        self.task = task


class HopperRandParamsEnv(_RandParamsEnv):
    """PEARL's hopper-rand-params on ``Hopper-v5``: 5 bodies, 6 dofs, 5 geoms (41 exponents per task)."""

    env_id = "Hopper-v5"
    param_shapes = _param_shapes(nbody=5, nv=6, ngeom=5)


class Walker2dRandParamsEnv(_RandParamsEnv):
    """PEARL's walker-rand-params on ``Walker2d-v5``: 8 bodies, 9 dofs, 8 geoms (65 exponents per task)."""

    env_id = "Walker2d-v5"
    param_shapes = _param_shapes(nbody=8, nv=9, ngeom=8)


ROBOTS: dict[str, tuple[str, type[_RandParamsEnv]]] = {
    "hopper": ("HopperRandParams", HopperRandParamsEnv),
    "walker2d": ("Walker2dRandParams", Walker2dRandParamsEnv),
}


@task_family(max_episode_steps=DEFAULT_EPISODE_STEPS, split_sizes=(40, 10), first=("robot",))
def make_rand_params(args: FactoryArgs, robot: str = "hopper") -> MetaTaskEnv:
    """
    ``sb3_elue/HopperRandParams-v0`` (``robot="hopper"``) and ``sb3_elue/Walker2dRandParams-v0`` (``"walker2d"``).
    ``task_seed`` fixes the benchmark's parameter draws (train and test drawn together, so they never overlap);
    ``seed`` drives the task sampler.

    :param robot: "hopper" or "walker2d"
    :param task_seed: seed of the benchmark's parameter draw
    :param max_episode_steps: episode length (PEARL's 200 by default)
    :param num_train_tasks: size of the train split (PEARL's 40)
    :param num_test_tasks: size of the test split (PEARL's 10)
    """
    if robot not in ROBOTS:
        raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {robot!r}.")
    family, env_cls = ROBOTS[robot]
    frames = args.render_settings(family)
    tasks = args.drawn_tasks(env_cls.sample_tasks, family)
    return args.meta_env(env_cls(tasks[0], max_episode_steps=args.max_episode_steps, **frames), tasks)
