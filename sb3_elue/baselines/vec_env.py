"""VecEnvs of a registered task family seen through a baseline's wrapper (RL2's trials, the Oracle's task)."""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import VecEnv

from sb3_elue.envs.vec_env import make_meta_vec_env, make_registered_env


def make_wrapped_vec_env(
    env_id: str,
    wrapper: Callable[[gym.Env], gym.Env],
    n_envs: int = 1,
    split: str = "train",
    seed: int | None = None,
    **kwargs: Any,
) -> VecEnv:
    """
    :func:`~sb3_elue.envs.make_meta_vec_env` with ``wrapper`` around each MetaTaskEnv (inside SB3's ``Monitor``, which
    then records the wrapper's episodes); workers get their seed and share of the tasks as there.

    :param env_id: a registered task family, e.g. ``"sb3_elue/PointGoal-v0"``
    :param wrapper: a Gymnasium wrapper class (or any callable env -> env)
    :param n_envs: number of envs
    :param split: "train" or "test"
    :param seed: worker ``i`` gets ``seed + i``
    :param kwargs: ``make_meta_vec_env``'s other arguments and the family's keyword arguments (``num_tasks``,
        ``episodes_per_task``, ...)
    """

    def make(**env_kwargs: Any) -> gym.Env:
        return wrapper(make_registered_env(env_id, env_kwargs))

    return make_meta_vec_env(make, n_envs=n_envs, split=split, seed=seed, **kwargs)
