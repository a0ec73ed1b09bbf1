"""
RL2 (Duan et al. 2016) as a configuration of sb3-contrib's ``RecurrentPPO``: a whole trial of a task family is one
recurrent episode, and the policy sees the previous action, the previous reward and an episode-done flag.

    from sb3_contrib import RecurrentPPO
    env = make_rl2_vec_env("sb3_elue/PointGoal-v0", n_envs=8, seed=0)
    model = RecurrentPPO("MlpLstmPolicy", env, seed=0, **RL2_POINT_GOAL_HYPERPARAMS).learn(50_000)
"""

from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_elue.baselines.vec_env import make_wrapped_vec_env
from sb3_elue.envs.meta_env import NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, split_transition
from sb3_elue.envs.vec_env import unwrap_meta_env

# Trials as long as the meta-test protocol's (first to third episode), so that the LSTM is trained on what it is
# scored on; ELUE's own envs keep their default of 2.
RL2_EPISODES_PER_TASK = 3

# PointGoal: 8 envs x 120 steps = 2 trials of 3 x 20 steps per env and rollout. gamma 0.99 (not ELUE's 0.9): the
# value of exploring in episode 1 is collected in episodes 2 and 3, up to 60 steps later.
RL2_POINT_GOAL_HYPERPARAMS: dict[str, Any] = dict(
    n_steps=120,
    batch_size=240,
    n_epochs=10,
    learning_rate=3e-4,  # 1e-3 learns as fast at first, then its returns fall back (tried to 35k steps)
    gamma=0.99,
    gae_lambda=0.95,
    ent_coef=0.0,
    policy_kwargs=dict(net_arch=[64, 64], lstm_hidden_size=64, enable_critic_lstm=True),
)
RL2_POINT_GOAL_N_ENVS = 8

# Other families (150-step episodes, 450-step trials): RecurrentPPO's defaults with rollouts of whole trials.
RL2_DEFAULT_HYPERPARAMS: dict[str, Any] = dict(
    n_steps=450,
    batch_size=450,
    n_epochs=10,
    learning_rate=3e-4,
    gamma=0.99,
    gae_lambda=0.95,
    policy_kwargs=dict(net_arch=[256, 256], lstm_hidden_size=256, enable_critic_lstm=True),
)
RL2_DEFAULT_N_ENVS = 8


class TrialEnv(gym.Wrapper):
    """
    A MetaTaskEnv (``Dict`` observations) as a ``Box``-observation env whose episode is a whole trial, the
    ``episodes_per_task`` episodes of one task: RL2's setting. The inner episodes' ends are hidden (the wrapper
    resets the inner env itself); the trial terminates or truncates as its last episode does, before the task
    switches.

    Observation: ``[s_t, a_{t-1}, r_{t-1}, d]``, with ``a_{t-1}`` normalised to [-1, 1] (bounded action spaces) and
    ``r_{t-1}`` read from the Dict observation's ``transition`` (zeros on a trial's first step, where ``new_task``
    is 1), and ``d`` 1.0 on the first step of an inner episode after the first.

    ``info`` is the inner step's (``task_id``, ``episode_in_task``, ``is_success`` of the step), plus
    ``episode_returns`` and ``episode_successes``: the return and success (any step) of each inner episode of the
    trial completed so far. On the trial's last step, ``is_success`` is the success of its last inner episode.

    :param env: a MetaTaskEnv, possibly wrapped
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.meta = unwrap_meta_env(env)
        state_space = cast(spaces.Box, cast(spaces.Dict, self.meta.observation_space)[OBSERVATION_KEY])
        action_space = cast(spaces.Box, self.meta.action_space)
        obs_dim, action_dim = self.meta.obs_dim, self.meta.action_dim
        bounded = np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))
        action_bound = 1.0 if bounded else np.inf
        low = np.concatenate([state_space.low, np.full(action_dim, -action_bound), [-np.inf, 0.0]])
        high = np.concatenate([state_space.high, np.full(action_dim, action_bound), [np.inf, 1.0]])
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self._dims = (obs_dim, action_dim)
        self._episode_return = 0.0
        self._episode_success = False
        self._returns: list[float] = []
        self._successes: list[bool] = []

    def _flatten(self, obs: dict[str, np.ndarray], episode_done: bool) -> np.ndarray:
        _, action, reward, _ = split_transition(obs[TRANSITION_KEY], *self._dims)
        done = np.array([1.0 if episode_done else 0.0], dtype=np.float32)
        return np.concatenate([obs[OBSERVATION_KEY], action, np.atleast_1d(reward), done]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start a trial: the inner env is reset until it starts a new task (once, unless reset mid-trial)."""
        obs, info = self.env.reset(seed=seed, options=options)
        for _ in range(self.meta.episodes_per_task):
            if obs[NEW_TASK_KEY][0] > 0.5:
                break
            obs, info = self.env.reset()
        self._episode_return, self._episode_success = 0.0, False
        self._returns, self._successes = [], []
        return self._flatten(obs, False), {**info, "episode_returns": [], "episode_successes": []}

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._episode_return += float(reward)
        self._episode_success = self._episode_success or bool(info.get("is_success", False))
        episode_done = bool(terminated or truncated)
        trial_done = False
        if episode_done:
            self._returns.append(self._episode_return)
            self._successes.append(self._episode_success)
            self._episode_return, self._episode_success = 0.0, False
            trial_done = len(self._returns) >= self.meta.episodes_per_task
            if trial_done:
                info = {**info, "is_success": self._successes[-1]}
            else:
                obs, _ = self.env.reset()  # same task: MetaTaskEnv keeps it for the rest of the trial
        info = {**info, "episode_returns": list(self._returns), "episode_successes": list(self._successes)}
        flat = self._flatten(obs, episode_done and not trial_done)
        return flat, float(reward), bool(trial_done and terminated), bool(trial_done and not terminated), info


def make_rl2_vec_env(
    env_id: str,
    n_envs: int = RL2_POINT_GOAL_N_ENVS,
    split: str = "train",
    seed: int | None = None,
    **kwargs: Any,
) -> VecEnv:
    """
    A VecEnv of :class:`TrialEnv` over a registered task family, for ``RecurrentPPO("MlpLstmPolicy", ...)``.

    :param env_id: a registered task family, e.g. ``"sb3_elue/PointGoal-v0"``
    :param n_envs: number of envs
    :param split: "train" or "test"
    :param seed: worker ``i`` gets ``seed + i``
    :param kwargs: ``make_meta_vec_env``'s other arguments and the family's; ``episodes_per_task`` defaults to
        ``RL2_EPISODES_PER_TASK``
    """
    kwargs.setdefault("episodes_per_task", RL2_EPISODES_PER_TASK)
    return make_wrapped_vec_env(env_id, TrialEnv, n_envs=n_envs, split=split, seed=seed, **kwargs)
