"""
The Oracle: SB3's SAC with the task observed, the upper reference of the benchmarks.

    from stable_baselines3 import SAC
    from sb3_elue.hyperparams import zoo_entry
    env = make_oracle_vec_env("sb3_elue/PointGoal-v0", seed=0)
    hyperparams = oracle_hyperparams(zoo_entry("elue", "sb3_elue/PointGoal-v0")[0])  # ELUE's RL settings
    model = SAC("MlpPolicy", env, seed=0, **hyperparams).learn(5_000)

Each family says what its task vector is, next to the family in ``sb3_elue/envs/`` (its ``task_vector_dim`` and
``current_task_vector()``, ``sb3_elue.envs.meta_env.TaskVectorFamily``): the goal for PointGoal, (cos, sin) of the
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
from sb3_elue.envs.meta_env import OBSERVATION_KEY, MetaTaskEnv, family_attribute
from sb3_elue.envs.vec_env import unwrap_meta_env

# The arguments of ELUE's that SB3's SAC takes as they are (the Oracle is trained at ELUE's RL settings).
ORACLE_KEYS = ("learning_rate", "learning_starts", "gamma", "tau", "batch_size", "train_freq", "gradient_steps")


def oracle_hyperparams(elue_hyperparams: dict[str, Any]) -> dict[str, Any]:
    """
    The Oracle's SAC arguments at ELUE's RL settings: its learning rate, learning starts, gamma, tau, batch size and
    update ratio (``train_freq``, ``gradient_steps``), and the hidden layers of its pi, Q and V (``net_arch``; the
    embedding's arguments do not apply).

    :param elue_hyperparams: ELUE's constructor arguments, e.g. ``sb3_elue.hyperparams.zoo_entry("elue", env_id)[0]``
    """
    hyperparams = {key: elue_hyperparams[key] for key in ORACLE_KEYS if key in elue_hyperparams}
    net_arch = elue_hyperparams.get("policy_kwargs", {}).get("net_arch")
    if net_arch is not None:
        hyperparams["policy_kwargs"] = dict(net_arch=net_arch)
    return hyperparams


class TaskVector(NamedTuple):
    """How a family's current task becomes part of the observation."""

    dim: int
    fn: Callable[[MetaTaskEnv], np.ndarray]  # the MetaTaskEnv (after a reset) -> the current task's parameters


def task_vector(meta: MetaTaskEnv) -> TaskVector:
    """
    The task vector of ``meta``'s family, from its ``task_vector_dim`` and ``current_task_vector()`` (on the env
    ``meta`` holds or a wrapper down its chain); a clear error for a family without them.
    """
    dim = family_attribute(meta, "task_vector_dim")
    current = family_attribute(meta, "current_task_vector")
    if dim is None or not callable(current):
        family = type(meta.env).__name__
        raise KeyError(
            f"No task vector for the family {family}: the Oracle does not know what its tasks are. Give {family} "
            "(or a wrapper of it) `task_vector_dim`, the vector's length, and `current_task_vector()`, the current "
            "task as that many numbers (read after a reset): sb3_elue.envs.meta_env.TaskVectorFamily. Or pass "
            "TaskObservedEnv(env, vector=TaskVector(dim, lambda meta: ...))."
        )
    return TaskVector(int(dim), lambda _: current())


class TaskObservedEnv(gym.Wrapper):
    """
    A MetaTaskEnv with its task visible: ``Box`` observations ``state + task vector`` (the family's
    ``current_task_vector()``, see :func:`task_vector`); an episode is an inner episode (the trial structure of the
    MetaTaskEnv, which keeps the task for ``episodes_per_task`` episodes, is unchanged). ``info`` is the inner env's.

    :param env: a MetaTaskEnv of a family with a task vector, possibly wrapped
    :param vector: the task vector to append (default: the family's own, :func:`task_vector`)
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
