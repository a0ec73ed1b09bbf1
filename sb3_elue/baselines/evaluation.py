"""The meta-test protocol of ``evaluate_meta`` for baselines that see a ``Box`` observation (RL2, the Oracle)."""

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_elue.common.evaluation import MetaEvaluation, meta_test_trials, trial_seed


def evaluate_trials(
    model: Any,
    env: gym.Env | VecEnv,
    n_tasks: int | None = None,
    episodes_per_task: int = 3,
    deterministic: bool = True,
    seed: int | None = None,
) -> MetaEvaluation:
    """
    One trial of ``episodes_per_task`` episodes on each of the first ``n_tasks`` tasks of ``env``'s split, in order,
    scored as :func:`~sb3_elue.common.evaluation.evaluate_meta` scores ELUE: return and success (any step) per
    [task, episode index], the episode index being the MetaTaskEnv's ``info["episode_in_task"]``.

    Works for a :class:`~sb3_elue.baselines.rl2.TrialEnv` (a trial is one SB3 episode: a recurrent policy's state
    is carried over the trial and reset at its start) and for a :class:`~sb3_elue.baselines.oracle.TaskObservedEnv`
    (an episode per inner episode; the state, unused by an MLP policy, is reset at each).

    :param model: an SB3 model (``predict(obs, state, episode_start, deterministic)``)
    :param env: a wrapped MetaTaskEnv of held-out tasks (``split="test"``) or a DummyVecEnv of one; its first env is used
    :param n_tasks: tasks to evaluate (default: every task of the split)
    :param episodes_per_task: episodes per trial
    :param deterministic: deterministic actions
    :param seed: task ``i``'s trial starts with ``reset(seed=seed + i)``, as in ``evaluate_meta``
    """
    with meta_test_trials(env, n_tasks, episodes_per_task) as (gym_env, meta, n_tasks):
        returns = np.zeros((n_tasks, episodes_per_task))
        successes = np.zeros((n_tasks, episodes_per_task))
        for task in range(n_tasks):
            obs, _ = gym_env.reset(seed=trial_seed(seed, task), options={"task": task})
            state, episode_start = None, np.ones(1, dtype=bool)
            while True:
                action, state = model.predict(obs[None], state=state, episode_start=episode_start, deterministic=deterministic)
                obs, reward, terminated, truncated, info = gym_env.step(action[0])
                episode = int(info["episode_in_task"])
                returns[task, episode] += float(reward)
                successes[task, episode] = max(successes[task, episode], float(info.get("is_success", False)))
                episode_start = np.array([terminated or truncated])
                if episode_start[0]:
                    if episode + 1 >= episodes_per_task:
                        break
                    obs, _ = gym_env.reset()
    return MetaEvaluation(returns, successes, [meta.task_ids[t] for t in range(n_tasks)])
