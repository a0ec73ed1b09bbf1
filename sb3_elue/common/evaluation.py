"""
Meta-test protocol: per-task, per-episode-index returns with the policy's state (ELUE's belief, PEARL's posterior)
carried across a trial, and the trial runner that it, the baselines' protocol and meta-test adaptation share.
"""

import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_elue.envs.meta_env import MetaTaskEnv, prior_observation
from sb3_elue.envs.vec_env import unwrap_meta_env

BeliefMode = Literal["online", "prior"]
Observation = np.ndarray | dict[str, np.ndarray]  # one env's (or a batch's): a MetaTaskEnv's Dict, a baseline's Box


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


def batch_observation(obs: Observation) -> Observation:
    """One env's observation as a batch of one (each entry of a Dict observation)."""
    if isinstance(obs, dict):
        return {key: value[None] for key, value in obs.items()}
    return obs[None]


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


def train_task_draw(env: VecEnv | None) -> dict[str, int] | None:
    """
    The task draw of ``env``'s train split (``MetaTaskEnv.task_draw``), which a model records at construction; None
    for a test env, a family whose task lists are given, or an env that is not a MetaTaskEnv.
    """
    if env is None:
        return None
    try:
        metadata, draw = env.get_attr("metadata", [0])[0], env.get_attr("task_draw", [0])[0]
    except AttributeError:
        return None
    return dict(draw) if draw is not None and metadata.get("split") == "train" else None


def warn_if_other_task_draw(model: Any, meta: MetaTaskEnv, caller: str) -> None:
    """
    Warn when ``meta`` is the test split of another task draw than the one ``model`` meta-trained on. A family that
    draws its tasks draws the test split after the train split: a test env made with another ``num_train_tasks``
    (or ``num_test_tasks``, ``task_seed``) holds other tasks, with the same ``task_seed`` and fewer train tasks some of
    the model's training tasks.

    :param model: the model being meta-tested (its ``train_task_draw``, if any)
    :param meta: the test env's MetaTaskEnv
    :param caller: who is warning, for the message
    """
    trained, drawn = getattr(model, "train_task_draw", None), getattr(meta, "task_draw", None)
    if trained is None or drawn is None or meta.metadata.get("split") != "test" or drawn == trained:
        return
    overlap = drawn["task_seed"] == trained["task_seed"] and drawn["num_train_tasks"] < trained["num_train_tasks"]
    consequence = "may include the model's training tasks" if overlap else "are not the held-out tasks of its draw"
    arguments = ", ".join(f"{key}={value}" for key, value in trained.items())
    warnings.warn(
        f"{caller}: the model meta-trained on the train split of the task draw {trained}, this test env is the test "
        f"split of {drawn}: its tasks {consequence}. Make the test env with the training env's {arguments}."
    )


def trial_seed(seed: int | None, task: int) -> int | None:
    """The reset seed of the trial on task index ``task`` (None keeps the env's own stream)."""
    return None if seed is None else seed + task


@contextmanager
def trial_length(meta: MetaTaskEnv, episodes_per_task: int) -> Iterator[None]:
    """
    ``meta`` holds each task for ``episodes_per_task`` episodes until the block ends, then goes back to its own
    trial length.

    :param meta: the MetaTaskEnv
    :param episodes_per_task: episodes per trial within the block
    """
    saved = meta.episodes_per_task
    meta.episodes_per_task = episodes_per_task
    try:
        yield
    finally:
        meta.episodes_per_task = saved


class TrialStep(NamedTuple):
    """One step of a :class:`TrialRunner`: the observation acted on (a batch of one), the action and the outcome."""

    obs: Observation
    action: np.ndarray
    next_obs: Observation
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]


class TrialRunner:
    """
    Drives one env through trials as the meta-test protocol does: reset on a task, ``predict`` with the carried state
    and ``episode_start`` (True on an episode's first step), step, and the episode's return, length and success (any
    step) accumulated. The state is carried across the episodes of a trial and dropped when a trial starts.
    ``evaluate_meta`` (which also scores the baselines) and meta-test adaptation run their trials with it.

    :param env: the env (a MetaTaskEnv, possibly wrapped)
    :param model: anything with ``predict(obs, state, episode_start, deterministic)``, looked up at every step (meta-test
        adaptation swaps the policy mid-trial)
    :param deterministic: deterministic actions
    :param observe: what ``predict`` sees of each observation (default: the observation itself)
    """

    def __init__(
        self,
        env: gym.Env,
        model: Any,
        deterministic: bool,
        observe: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
    ):
        self.env = env
        self.model = model
        self.deterministic = deterministic
        self.observe = observe
        self.obs: Any = None
        self.state: tuple[np.ndarray, ...] | None = None
        self._new_episode()

    def _new_episode(self) -> None:
        self.episode_start = True
        self.episode_return, self.episode_length, self.success, self.done = 0.0, 0, False, False

    def start(self, task: int, seed: int | None = None) -> None:
        """A new trial on the task of index ``task``: ``reset(seed=seed, options={"task": task})``, no state."""
        self.obs, _ = self.env.reset(seed=seed, options={"task": task})
        self.state = None
        self._new_episode()

    def batched_obs(self) -> Observation:
        """The current observation as a batch of one."""
        return batch_observation(self.obs)

    def next_episode(self) -> None:
        """The next episode of the trial (same task, state kept)."""
        self.obs, _ = self.env.reset()
        self._new_episode()

    def step(self) -> TrialStep:
        """Act on the current observation and step the env; ``done`` says whether the episode ended."""
        obs = self.batched_obs()
        seen = obs if self.observe is None else batch_observation(self.observe(self.obs))
        action, self.state = self.model.predict(
            seen, state=self.state, episode_start=np.array([self.episode_start]), deterministic=self.deterministic
        )
        next_obs, reward, terminated, truncated, info = self.env.step(action[0])
        self.episode_start = False
        self.episode_return += float(reward)
        self.episode_length += 1
        self.success = self.success or bool(info.get("is_success", False))
        self.done = bool(terminated or truncated)
        self.obs = next_obs
        return TrialStep(obs, action, next_obs, float(reward), bool(terminated), bool(truncated), info)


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
    with trial_length(meta, episodes_per_task):
        yield gym_env, meta, n_tasks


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
    Run one trial of ``episodes_per_task`` episodes on each of the first ``n_tasks`` tasks of ``env``'s split, in
    order: return and success (any step) per [task, episode index], the episode index being the MetaTaskEnv's
    ``info["episode_in_task"]``. The policy's state (ELUE's belief, PEARL's posterior) is carried across the trial's
    episodes; ``belief="prior"`` keeps ELUE's belief at the prior (NoBelUpdate).

    The same protocol scores the baselines (``sb3_elue.baselines.evaluate_trials``): with RL2's ``TrialEnv`` a trial
    is one SB3 episode (the wrapper hides the inner episode ends), with the Oracle's ``TaskObservedEnv`` an episode is
    an inner episode.

    :param model: an ELUE or PEARL model (anything with ``predict(obs, state, episode_start, deterministic)``)
    :param env: a MetaTaskEnv (possibly wrapped) or a DummyVecEnv of one
    :param n_tasks: tasks to evaluate (default: every task of the split)
    :param episodes_per_task: episodes per trial
    :param deterministic: deterministic actions
    :param belief: "online" (updated from observations) or "prior"
    :param step_callback: called with (task index, episode index, observation) after every reset and every step,
        e.g. to record trajectories (``sb3_elue.trajectories.record_trajectories``)
    :param seed: task ``i``'s trial starts with ``reset(seed=seed + i)``, so every method scored with the same seed
        sees the same start states (None: the env's own random stream)
    """
    if belief not in ("online", "prior"):
        raise ValueError(f"belief must be 'online' or 'prior', got {belief!r}.")
    with meta_test_trials(env, n_tasks, episodes_per_task) as (gym_env, meta, n_tasks):
        warn_if_other_task_draw(model, meta, "evaluate_meta()")
        returns = np.zeros((n_tasks, episodes_per_task))
        successes = np.zeros((n_tasks, episodes_per_task))
        runner = TrialRunner(gym_env, model, deterministic, prior_observation if belief == "prior" else None)
        notify = step_callback or (lambda task, episode, obs: None)
        for task in range(n_tasks):
            runner.start(task, seed=trial_seed(seed, task))
            notify(task, 0, runner.obs)
            while True:
                step = runner.step()
                episode = int(step.info["episode_in_task"])  # a wrapper may hide episode ends (RL2's TrialEnv)
                returns[task, episode] += step.reward
                successes[task, episode] = max(successes[task, episode], float(step.info.get("is_success", False)))
                notify(task, episode, runner.obs)
                if runner.done:
                    if episode + 1 >= episodes_per_task:
                        break
                    runner.next_episode()
                    notify(task, episode + 1, runner.obs)
    return MetaEvaluation(returns, successes, [meta.task_ids[t] for t in range(n_tasks)])
