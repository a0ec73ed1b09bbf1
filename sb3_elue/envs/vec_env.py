"""``make_meta_vec_env``: SB3 VecEnvs of task-sampling envs, each worker with its own seed and share of the tasks."""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_elue.envs.meta_env import MetaTaskEnv
from sb3_elue.envs.registry import check_env_id


def unwrap_meta_env(env: gym.Env) -> MetaTaskEnv:
    meta = env.unwrapped
    if not isinstance(meta, MetaTaskEnv):
        raise TypeError(
            f"Expected a MetaTaskEnv (possibly wrapped), got {type(meta).__name__}. Build task families with "
            "sb3_elue.envs.MetaTaskEnv(env, tasks) or one of the registered sb3_elue/<name> ids."
        )
    return meta


def make_registered_env(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    """
    ``gym.make``, except that ``max_episode_steps`` reaches our factories: gym.make keeps that keyword for an outer
    TimeLimit, which can shorten a MetaTaskEnv's episodes but never lengthen them. ``env_id`` may carry a module
    prefix (``"sb3_elue:sb3_elue/PointGoal-v0"``); an unknown sb3_elue id fails with the list of families.
    """
    env_id = check_env_id(env_id)
    spec = gym.spec(env_id)
    if "max_episode_steps" not in kwargs or spec.max_episode_steps is not None or not isinstance(spec.entry_point, str):
        return gym.make(env_id, **kwargs)
    return load_env_creator(spec.entry_point)(**{**spec.kwargs, **kwargs})  # type: ignore[return-value]


def make_meta_vec_env(
    env_id_or_callable: str | Callable[..., gym.Env],
    n_envs: int = 1,
    split: str = "train",
    seed: int | None = None,
    vec_env_cls: type[VecEnv] = DummyVecEnv,
    vec_env_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    share_tasks: bool = True,
    **env_kwargs: Any,
) -> VecEnv:
    """
    A VecEnv of ``n_envs`` task-sampling envs.

    :param env_id_or_callable: a registered id (``"sb3_elue/PointGoal-v0"``, or with its module prefix,
        ``"sb3_elue:sb3_elue/PointGoal-v0"``) or a callable returning a MetaTaskEnv; it is called with ``split=...``
        and ``seed=...`` plus ``env_kwargs``
    :param n_envs: number of envs
    :param split: "train" or "test"
    :param seed: worker ``i`` gets ``seed + i`` (task sampler and env)
    :param vec_env_cls: ``DummyVecEnv`` or ``SubprocVecEnv``
    :param vec_env_kwargs: passed to ``vec_env_cls``
    :param monitor: wrap each env in SB3's ``Monitor`` (episode returns in ``info["episode"]``)
    :param share_tasks: give each worker a disjoint share of the tasks (all of them when there are fewer tasks
        than workers)
    :param env_kwargs: passed to the env constructor (``num_tasks``, ``episodes_per_task``, ...)
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}.")
    if isinstance(env_id_or_callable, str):
        check_env_id(env_id_or_callable)  # here, not in each worker: a typo fails once, with the list of families

    def make(rank: int) -> Callable[[], gym.Env]:
        def _init() -> gym.Env:
            worker_seed = None if seed is None else seed + rank
            kwargs = dict(split=split, seed=worker_seed, **env_kwargs)
            if isinstance(env_id_or_callable, str):
                env = make_registered_env(env_id_or_callable, kwargs)
            else:
                env = env_id_or_callable(**kwargs)
            meta = unwrap_meta_env(env)
            if share_tasks and n_envs > 1 and len(meta.task_ids) >= n_envs:
                share = np.array_split(np.asarray(meta.task_ids), n_envs)[rank]
                meta.select_tasks([int(t) for t in share])
            return Monitor(env) if monitor else env

        return _init

    vec_env = vec_env_cls([make(i) for i in range(n_envs)], **(vec_env_kwargs or {}))  # type: ignore[arg-type]
    if seed is not None:
        vec_env.seed(seed)
    return vec_env
