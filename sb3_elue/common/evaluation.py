"""
Meta-test protocol: per-task, per-episode-index returns with the belief carried across a trial, and an adapter to
Meta-World's own protocol (``metaworld.evaluation.metalearning_evaluation``).
"""

import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_elue.common.belief import update_belief_state
from sb3_elue.envs.meta_env import NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, MetaTaskEnv, prior_observation
from sb3_elue.envs.vec_env import unwrap_meta_env

BeliefMode = Literal["online", "prior"]


@dataclass
class MetaEvaluation:
    """Returns and successes of ``n_tasks`` trials, shaped [task, episode index]."""

    returns: np.ndarray
    successes: np.ndarray
    task_ids: list[int] = field(default_factory=list)

    @property
    def mean(self) -> np.ndarray:
        """Mean return per episode index, over tasks."""
        return self.returns.mean(axis=0)

    @property
    def std(self) -> np.ndarray:
        """Standard deviation of the return per episode index, over tasks."""
        return self.returns.std(axis=0)

    @property
    def success_rate(self) -> np.ndarray:
        """Success rate per episode index, over tasks."""
        return self.successes.mean(axis=0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "task_ids": list(self.task_ids),
            "returns": self.returns.tolist(),
            "successes": self.successes.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "success_rate": self.success_rate.tolist(),
        }


def single_env(env: gym.Env | VecEnv) -> gym.Env:
    """The env to drive task by task: ``env`` itself, or the only env of a DummyVecEnv."""
    one_env = "make it with make_meta_vec_env(env_id, n_envs=1, split='test') or pass the gym env itself"
    if isinstance(env, DummyVecEnv):
        if env.num_envs != 1:
            raise ValueError(
                f"Meta-testing drives one env task by task, but this DummyVecEnv holds {env.num_envs} envs: {one_env}."
            )
        return env.envs[0]
    if isinstance(env, VecEnv):
        raise TypeError(f"Meta-testing needs a gym env or a DummyVecEnv of one env, got {type(env).__name__}: {one_env}.")
    return env


def _batch(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v[None] for k, v in obs.items()}


def warn_if_train_split(env: gym.Env, caller: str) -> None:
    """
    Warn when ``env`` holds training tasks: the built-in factories record their split in ``env.metadata["split"]``
    (an env built otherwise has none, and no warning).

    :param env: a MetaTaskEnv, possibly wrapped
    :param caller: who is warning, for the message
    """
    if env.metadata.get("split") == "train":
        warnings.warn(
            f"{caller} was given a train-split env: meta-testing is meant for held-out tasks (make the env with split='test')."
        )


def trial_seed(seed: int | None, task: int) -> int | None:
    """The reset seed of the trial on task index ``task`` (None keeps the env's own stream)."""
    return None if seed is None else seed + task


@contextmanager
def meta_test_trials(
    env: gym.Env | VecEnv, n_tasks: int | None, episodes_per_task: int
) -> Iterator[tuple[gym.Env, MetaTaskEnv, int]]:
    """
    The protocol's set-up: the env to drive, its MetaTaskEnv and the number of tasks to score (checked against the
    split), with one trial of ``episodes_per_task`` episodes per task until the block ends, however the env was built.

    :param env: a MetaTaskEnv (possibly wrapped) or a DummyVecEnv of one
    :param n_tasks: tasks to evaluate (None: every task of the split)
    :param episodes_per_task: episodes per trial
    """
    gym_env = single_env(env)
    meta = unwrap_meta_env(gym_env)
    n_tasks = len(meta.tasks) if n_tasks is None else n_tasks
    if not 1 <= n_tasks <= len(meta.tasks):
        raise ValueError(f"n_tasks must be in [1, {len(meta.tasks)}] for this split, got {n_tasks}.")
    saved_trial_length = meta.episodes_per_task
    meta.episodes_per_task = episodes_per_task
    try:
        yield gym_env, meta, n_tasks
    finally:
        meta.episodes_per_task = saved_trial_length


def evaluate_meta(
    model: Any,
    env: gym.Env | VecEnv,
    n_tasks: int | None = None,
    episodes_per_task: int = 3,
    deterministic: bool = True,
    belief: BeliefMode = "online",
    step_callback: Callable[[int, int, dict[str, np.ndarray]], None] | None = None,
    seed: int | None = None,
) -> MetaEvaluation:
    """
    Run one trial of ``episodes_per_task`` episodes on each of the first ``n_tasks`` tasks of ``env``'s split.
    The belief is carried across the trial's episodes; ``belief="prior"`` keeps it at the prior (NoBelUpdate).

    :param model: an ELUE or PEARL model (anything with ``predict(obs, state, episode_start, deterministic)``)
    :param env: a MetaTaskEnv (possibly wrapped) or a DummyVecEnv of them; its first env is used
    :param n_tasks: tasks to evaluate (default: every task of the split)
    :param episodes_per_task: episodes per trial
    :param deterministic: deterministic actions
    :param belief: "online" (updated from observations) or "prior"
    :param step_callback: called with (task index, episode index, observation) after every reset and every step,
        e.g. to record trajectories (``sb3_elue.plots.record_trajectories``)
    :param seed: task ``i``'s trial starts with ``reset(seed=seed + i)``, so every method scored with the same seed
        sees the same start states (None: the env's own random stream)
    """
    if belief not in ("online", "prior"):
        raise ValueError(f"belief must be 'online' or 'prior', got {belief!r}.")
    with meta_test_trials(env, n_tasks, episodes_per_task) as (gym_env, meta, n_tasks):
        returns = np.zeros((n_tasks, episodes_per_task))
        successes = np.zeros((n_tasks, episodes_per_task))
        for task in range(n_tasks):
            state = None
            obs, _ = gym_env.reset(seed=trial_seed(seed, task), options={"task": task})
            for episode in range(episodes_per_task):
                if episode > 0:
                    obs, _ = gym_env.reset()
                if step_callback is not None:
                    step_callback(task, episode, obs)
                done, success = False, False
                episode_start = np.array([True])  # PEARL draws z at episode starts; ELUE ignores it
                while not done:
                    seen = prior_observation(obs) if belief == "prior" else obs
                    action, state = model.predict(
                        _batch(seen), state=state, episode_start=episode_start, deterministic=deterministic
                    )
                    episode_start = np.array([False])
                    obs, reward, terminated, truncated, info = gym_env.step(action[0])
                    if step_callback is not None:
                        step_callback(task, episode, obs)
                    returns[task, episode] += float(reward)
                    success = success or bool(info.get("is_success", False))
                    done = terminated or truncated
                successes[task, episode] = float(success)
    return MetaEvaluation(returns, successes, [meta.task_ids[t] for t in range(n_tasks)])


class MetaWorldAgent:
    """
    An ELUE model as a ``metaworld.evaluation.MetaLearningAgent``, so that
    ``metaworld.evaluation.metalearning_evaluation(MetaWorldAgent(model), envs)`` runs Meta-World's own protocol on
    its vector envs (e.g. ``gym.make_vec("Meta-World/ML1-test", env_name="reach-v3", max_episode_steps=150)``, the
    paper's episode length; Meta-World's default is 500). Each sub-env holds a task and its own belief. The model must
    be meta-trained on the same Meta-World family (39-dim states, 4-dim actions).

    How the protocol maps to Algorithm 2 (its ``"inference"`` mode, every sub-env a meta-test task):

    - ``init()``: every sub-env has a new task: the beliefs restart from the prior.
    - ``adapt_action(obs)``: the adaptation episodes are the initial sampling. The last transition
      c = (s, a, r, s') of each sub-env is folded into its belief (``update_belief_state``, up to the policy's
      ``online_belief_limit`` transitions, as in ``predict``), then a ~ pi(a | s, b) (sampled unless
      ``deterministic_adaptation``).
    - ``step(timestep)``: (s, a, r) is held until the next observation brings s'. The transition that ends an
      episode is dropped: with autoreset the next observation is the next episode's first state, and the protocol
      does not pass the final one.
    - ``adapt()``: the belief is fixed, from every adaptation transition since ``init()`` (several adaptation rounds
      keep accumulating into it). There is no gradient step: one model serves all the sub-envs' tasks at once, so
      fine-tuning (``"nobelgrad"``, ``"belgrad"``) is ``ELUE.adapt``'s job, one task at a time.
    - ``eval_action(obs)``: pi(a | s, b) with the fixed belief (deterministic unless ``deterministic=False``); the
      evaluation episodes do not change it.
    - ``reset(env_mask)``: episode ends. A belief spans the task's whole trial, so it is kept; only a held
      transition of those sub-envs is dropped.

    :param model: a meta-trained ELUE model (anything with a ``BeliefPolicy`` as ``policy``)
    :param deterministic: deterministic actions in the evaluation episodes
    :param deterministic_adaptation: deterministic actions in the adaptation episodes
    """

    def __init__(self, model: Any, deterministic: bool = True, deterministic_adaptation: bool = False):
        self.policy = model.policy
        self.deterministic = deterministic
        self.deterministic_adaptation = deterministic_adaptation
        self._state: tuple[th.Tensor, ...] | None = None  # running belief state per sub-env (sum of f(c), count, ...)
        self._held: tuple[np.ndarray, ...] | None = None  # (s, a, r, done) of the last step, waiting for s'
        self._fixed_belief: th.Tensor | None = None

    def _states(self, observations: np.ndarray) -> th.Tensor:
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.policy.obs_dim:
            raise ValueError(
                f"MetaWorldAgent: the model was trained on {self.policy.obs_dim}-dim states, the vector env gives "
                f"observations of shape {obs.shape}. Evaluate on the Meta-World family the model was trained on."
            )
        return th.as_tensor(obs, device=self.policy.device)

    def _belief(self, n_envs: int) -> th.Tensor:
        encoder = self.policy.encoder
        if encoder is None or self._state is None:
            return self.policy.empty_belief(n_envs)
        return encoder.belief(self._state[0], self._state[1])

    def _act(self, states: th.Tensor, belief: th.Tensor, deterministic: bool) -> np.ndarray:
        self.policy.set_training_mode(False)
        actions = self.policy.actor(states, belief, deterministic=deterministic).actions
        return self.policy.unscale_action(actions.cpu().numpy())

    def init(self) -> None:
        self._state, self._held, self._fixed_belief = None, None, None

    @th.no_grad()
    def adapt_action(self, observations: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        states = self._states(observations)
        n_envs = states.shape[0]
        encoder = self.policy.encoder
        if encoder is not None:
            transition_dim = 2 * self.policy.obs_dim + self.policy.action_dim + 1
            transitions = th.zeros(n_envs, transition_dim, device=states.device)
            valid = th.zeros(n_envs, 1, dtype=th.bool, device=states.device)
            if self._held is not None:
                s, a, r, done = self._held
                scaled = np.clip(self.policy.scale_action(a), -1.0, 1.0)  # as MetaTaskEnv stores actions
                held = np.concatenate([s, scaled, r[:, None], np.asarray(observations)], axis=1)
                transitions = th.as_tensor(held, dtype=th.float32, device=states.device)
                valid = th.as_tensor(~done, device=states.device).reshape(n_envs, 1)
            new_task = th.full((n_envs, 1), float(self._state is None), device=states.device)
            obs = {OBSERVATION_KEY: states, TRANSITION_KEY: transitions, NEW_TASK_KEY: new_task}
            limit, window = self.policy.online_belief_limit, self.policy.online_belief_window
            new_state = update_belief_state(encoder, obs, self._state, limit, window=window)
            if self._state is not None:  # sub-envs without a complete transition keep their belief
                new_state = tuple(
                    th.where(valid.reshape(n_envs, *[1] * (new.dim() - 1)), new, old)
                    for new, old in zip(new_state, self._state, strict=True)
                )
            self._state = new_state
        self._held = None
        return self._act(states, self._belief(n_envs), self.deterministic_adaptation), {}

    def step(self, timestep: Any) -> None:
        done = np.logical_or(timestep.terminated, timestep.truncated)
        self._held = (
            np.asarray(timestep.observation, dtype=np.float32),
            np.asarray(timestep.action, dtype=np.float32),
            np.asarray(timestep.reward, dtype=np.float32),
            np.asarray(done, dtype=bool),
        )

    def adapt(self) -> None:
        self._held = None  # the protocol resets the envs after each adaptation round
        if self._state is not None:
            self._fixed_belief = self._belief(self._state[0].shape[0])

    @th.no_grad()
    def eval_action(self, observations: np.ndarray) -> np.ndarray:
        states = self._states(observations)
        belief = self._fixed_belief if self._fixed_belief is not None else self._belief(states.shape[0])
        return self._act(states, belief, self.deterministic)

    def reset(self, env_mask: np.ndarray) -> None:
        if self._held is not None:
            self._held = (*self._held[:3], self._held[3] | np.asarray(env_mask, dtype=bool))
