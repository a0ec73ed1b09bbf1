"""
The Oracle: SB3's SAC with the task observed, the upper reference of the benchmarks.

    from stable_baselines3 import SAC
    from sb3_elue.hyperparams import zoo_entry
    env = make_oracle_vec_env("sb3_elue/PointGoal-v0", seed=0)
    hyperparams = oracle_hyperparams(zoo_entry("elue", "sb3_elue/PointGoal-v0")[0])  # ELUE's RL settings
    model = SAC("MlpPolicy", env, seed=0, **hyperparams).learn(5_000)

Each family says explicitly what its task vector is (``TASK_VECTORS``): the goal for PointGoal, (cos, sin) of the
angle for PointRotation, the target velocity for HalfCheetahVel, the direction for AntFwdBack (+1 / -1) and
HumanoidDir (cos, sin of the angle: continuous across 0 / 2 pi), for HopperRandParams and Walker2dRandParams the
log-scale exponents u of the four randomised model parameters (``RandParamsTask.vector()``: 41 and 65 dims, from
the models' sizes), and for Meta-World the goal position. Meta-World's goal-observable envs show that goal in
``obs[36:39]`` of the 39-dim state (zeros when hidden); here it is appended like every family's task vector, so the
observation is always ``state + task vector`` and the (zero) hidden-goal slots stay as they are.
"""

from collections.abc import Callable
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_elue.baselines.vec_env import make_wrapped_vec_env
from sb3_elue.envs.meta_env import OBSERVATION_KEY, MetaTaskEnv
from sb3_elue.envs.metaworld import MetaWorldEnv
from sb3_elue.envs.mujoco import AntFwdBackEnv, HalfCheetahVelEnv, HumanoidDirEnv
from sb3_elue.envs.point import PointGoalEnv, PointRotationEnv
from sb3_elue.envs.rand_params import HopperRandParamsEnv, Walker2dRandParamsEnv
from sb3_elue.envs.vec_env import unwrap_meta_env

# The arguments of ELUE's that SB3's SAC takes as they are (the Oracle is trained at ELUE's RL settings).
ORACLE_KEYS = ("learning_rate", "learning_starts", "gamma", "tau", "batch_size")


def oracle_hyperparams(elue_hyperparams: dict[str, Any]) -> dict[str, Any]:
    """
    The Oracle's SAC arguments at ELUE's RL settings: its learning rate, learning starts, gamma, tau and batch size,
    and the hidden layers of its pi, Q and V (``net_arch``; the embedding's arguments do not apply).

    :param elue_hyperparams: ELUE's constructor arguments, e.g. ``sb3_elue.hyperparams.zoo_entry("elue", env_id)[0]``
    """
    hyperparams = {key: elue_hyperparams[key] for key in ORACLE_KEYS if key in elue_hyperparams}
    net_arch = elue_hyperparams.get("policy_kwargs", {}).get("net_arch")
    if net_arch is not None:
        hyperparams["policy_kwargs"] = dict(net_arch=net_arch)
    return hyperparams


def current_task(meta: MetaTaskEnv) -> Any:
    """The task the MetaTaskEnv is on (after a reset)."""
    if meta.task_id is None:
        raise RuntimeError("The env has no task before its first reset().")
    return meta.tasks[meta.task_ids.index(meta.task_id)]


def _metaworld_goal(meta: MetaTaskEnv) -> np.ndarray:
    # Meta-World places the goal at reset from the task's rand_vec (its layout differs per env class): read it there.
    return np.asarray(meta.env.unwrapped.sawyer_env._target_pos)  # type: ignore[attr-defined]


class TaskVector(NamedTuple):
    """How a family's current task becomes part of the observation."""

    dim: int
    fn: Callable[[MetaTaskEnv], np.ndarray]  # the MetaTaskEnv (after a reset) -> the current task's parameters


# Family (the inner env's class) -> its task vector.
TASK_VECTORS: dict[type, TaskVector] = {
    PointGoalEnv: TaskVector(2, lambda meta: np.asarray(current_task(meta))),
    PointRotationEnv: TaskVector(2, lambda meta: np.array([np.cos(current_task(meta)), np.sin(current_task(meta))])),
    HalfCheetahVelEnv: TaskVector(1, lambda meta: np.array([current_task(meta)])),
    AntFwdBackEnv: TaskVector(1, lambda meta: np.array([current_task(meta)])),
    HumanoidDirEnv: TaskVector(2, lambda meta: np.array([np.cos(current_task(meta)), np.sin(current_task(meta))])),
    HopperRandParamsEnv: TaskVector(HopperRandParamsEnv.task_dim(), lambda meta: current_task(meta).vector()),
    Walker2dRandParamsEnv: TaskVector(Walker2dRandParamsEnv.task_dim(), lambda meta: current_task(meta).vector()),
    MetaWorldEnv: TaskVector(3, _metaworld_goal),
}


def task_vector(meta: MetaTaskEnv) -> TaskVector:
    """
    The entry of ``TASK_VECTORS`` for ``meta``'s family; a clear error for a family without one. The family is the
    first of ``meta.env`` and the envs it wraps that has an entry (the MuJoCo families are wrappers of Gymnasium's
    envs), else the innermost env.
    """
    env = meta.env
    while type(env) not in TASK_VECTORS and isinstance(env, gym.Wrapper):
        env = env.env
    family = type(env)
    if family not in TASK_VECTORS:
        known = ", ".join(sorted(cls.__name__ for cls in TASK_VECTORS))
        raise KeyError(
            f"No task vector for the family {family.__name__}: the Oracle does not know what its tasks are. Add "
            f"TASK_VECTORS[{family.__name__}] = TaskVector(dim, lambda meta: <the current task as a vector>) (known: {known})."
        )
    return TASK_VECTORS[family]


class TaskObservedEnv(gym.Wrapper):
    """
    A MetaTaskEnv with its task visible: ``Box`` observations ``state + task vector`` (``TASK_VECTORS``); an episode
    is an inner episode (the trial structure of the MetaTaskEnv, which keeps the task for ``episodes_per_task``
    episodes, is unchanged). ``info`` is the inner env's.

    :param env: a MetaTaskEnv of a family in ``TASK_VECTORS``, possibly wrapped
    :param vector: the task vector to append (default: the family's entry of ``TASK_VECTORS``)
    """

    def __init__(self, env: gym.Env, vector: TaskVector | None = None):
        super().__init__(env)
        self.meta = unwrap_meta_env(env)
        self._task_vector = vector or task_vector(self.meta)
        state_space = cast(spaces.Box, cast(spaces.Dict, self.meta.observation_space)[OBSERVATION_KEY])
        task_dim = self._task_vector.dim
        low = np.concatenate([state_space.low, np.full(task_dim, -np.inf)]).astype(np.float32)
        high = np.concatenate([state_space.high, np.full(task_dim, np.inf)]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._task = np.zeros(task_dim, dtype=np.float32)

    def _flatten(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs[OBSERVATION_KEY], self._task]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._task = np.asarray(self._task_vector.fn(self.meta), dtype=np.float32).reshape(self._task_vector.dim)
        return self._flatten(obs), info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._flatten(obs), reward, terminated, truncated, info


def make_oracle_vec_env(env_id: str, n_envs: int = 1, split: str = "train", seed: int | None = None, **kwargs: Any) -> VecEnv:
    """
    A VecEnv of :class:`TaskObservedEnv` over a registered task family, for ``SAC("MlpPolicy", ...)``.

    :param env_id: a registered task family, e.g. ``"sb3_elue/PointGoal-v0"``
    :param n_envs: number of envs
    :param split: "train" or "test"
    :param seed: worker ``i`` gets ``seed + i``
    :param kwargs: ``make_meta_vec_env``'s other arguments and the family's
    """
    return make_wrapped_vec_env(env_id, TaskObservedEnv, n_envs=n_envs, split=split, seed=seed, **kwargs)


class StateObservedEnv(TaskObservedEnv):
    """
    A MetaTaskEnv with the state alone as a ``Box`` observation, for any family: SB3's SAC on it is the agent that
    ignores the task (the reference an agent with a belief must beat, and the one NoEmb's RL core is held to).

    :param env: a MetaTaskEnv, possibly wrapped
    """

    def __init__(self, env: gym.Env):
        super().__init__(env, TaskVector(0, lambda meta: np.zeros(0)))


def make_state_vec_env(env_id: str, n_envs: int = 1, split: str = "train", seed: int | None = None, **kwargs: Any) -> VecEnv:
    """A VecEnv of :class:`StateObservedEnv` over a registered task family; arguments as :func:`make_oracle_vec_env`'s."""
    return make_wrapped_vec_env(env_id, StateObservedEnv, n_envs=n_envs, split=split, seed=seed, **kwargs)
